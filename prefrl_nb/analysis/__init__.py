"""What a researcher asks of finished labels: a label table, agreement and copies compared
(``labels``), calibration and predicted returns (``calibration``), offline refits and
cross-validation (``refits``), and whether r̂ ranks behaviours as the true reward does
(``behaviours``).
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("labels", "calibration", "refits", "behaviours"))
