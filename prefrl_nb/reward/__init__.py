"""The reward layer: r̂ fitted to the labels with the Bradley–Terry model.

The loss, the bootstrap splits, the L2 controller, how segments are encoded, the nets, their
normalization, the ensemble and how it is trained and saved, the features it reads, the one
Config → ensemble mapping, which pairs to ask about next, and a session's r̂ loaded on its
own for any agent (``load_reward``).
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, (
    "ensemble", "training", "loss", "splits", "l2", "encoding", "nets", "normalization",
    "serialization", "features", "query_selection", "settings", "stats", "portable",
))
