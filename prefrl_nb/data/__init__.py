"""The data layer: segments and answers (values), and the session's SQLite store.

Nothing here imports torch, SB3 or gymnasium.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(
    __name__,
    ("segments", "errors", "codec", "cache", "schema", "connections", "store", "transfer",
     "parquet"),
)
