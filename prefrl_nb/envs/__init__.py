"""The task's env: making it, the session's wrappers and the keys they add to ``info``."""

from prefrl_nb._lazy import namespace

__getattr__, __dir__ = namespace(__name__, ("info", "make", "session_env"))
