"""The errors the preference database raises, one class per thing that can be wrong.

Every one is a :class:`DatabaseError`; those that are also a built-in kind of error
(a lookup, a bad value) subclass that too, so ``except LookupError`` still catches a
missing row.
"""

from __future__ import annotations


class DatabaseError(Exception):
    """Base class of every error the preference database raises about a database file."""


class NotADatabaseError(DatabaseError):
    """The file is not a preference database (a text file, or another program's SQLite file)."""


class SchemaTooNewError(DatabaseError):
    """The file was written by a newer version of prefrl-nb than the one running."""


class SchemaTooOldError(DatabaseError):
    """The session on a server was made by an older prefrl-nb, and only its runner (the
    owner of its tables) may upgrade it: a labeller's role is told to wait for that."""


class CorruptDatabaseError(DatabaseError):
    """The file is a preference database but parts of it are damaged."""


class AlreadyAnsweredError(DatabaseError):
    """The query already has an answer; undo that comparison before answering again."""


class PermissionDeniedError(DatabaseError, PermissionError):
    """The database server refused: a labeller's role may read the session and add (or
    undo) answers under its own name, nothing else."""


class ServerAwayError(DatabaseError):
    """The session's database server cannot be reached now (restarting, or the network is
    down); nothing is wrong with the request: try again once it is back."""


class NotFoundError(DatabaseError, LookupError):
    """No row with the requested id."""


class ExportFormatError(DatabaseError, ValueError):
    """An export (a directory, or a Parquet labels file) is incomplete, inconsistent, not
    one, or of a newer version."""
