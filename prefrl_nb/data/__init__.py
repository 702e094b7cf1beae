"""The data layer: segments and answers (values), and the session's store (an SQLite file,
or a session on a PostgreSQL server).

Nothing here imports torch, SB3 or gymnasium.
"""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(
    __name__,
    ("segments", "errors", "codec", "cache", "schema", "connections", "store", "transfer",
     "parquet", "postgres", "handout", "roles"),
)
