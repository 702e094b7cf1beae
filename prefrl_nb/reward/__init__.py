"""The reward layer: r̂ fitted to the labels with the Bradley–Terry model.

The loss, the ensemble of nets and how it is trained, the features it reads, and which pairs
to ask about next.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("ensemble", "features", "query_selection", "stats"))
