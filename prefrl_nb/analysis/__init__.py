"""What a researcher asks of finished labels: a label table, agreement, calibration,
offline refits and cross-validation, and whether r̂ ranks behaviours as the true reward does.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("labels",))
