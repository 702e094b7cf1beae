"""The preference database: one SQLite file per session.

The file holds everything a session needs to be resumed or shared: the segments shown to
labellers (their arrays as compact blobs), the queries made about pairs of them, every
answer (comparison), the run configuration, free-form metadata and references to saved
checkpoints.

Three promises shape the implementation:

* **An answer is durable before** :meth:`PreferenceDB.answer` **returns.** Every write is
  its own transaction, committed with ``synchronous=FULL`` in WAL mode, so the WAL is
  fsynced on every commit: a crashed process, a killed kernel or a power cut loses at
  most the answer whose call had not returned yet.
* **A file that is not ours, or that we cannot read, is never touched.** Before anything
  is written (not even the switch to WAL mode) the file is checked through a read-only
  connection; a text file, a foreign or damaged SQLite file, or one written by a newer
  version raises a :class:`DatabaseError` subclass that says what is wrong.
* **Readers never wait for writers.** The labelling UI writes answers while the reward
  fitter reads the whole training set; WAL gives each reader a consistent snapshot.

Example:
    >>> import tempfile, numpy as np
    >>> from prefrl_nb.data.segments import Segment
    >>> seg = Segment(obs=np.zeros((2, 3)), actions=np.zeros((2, 1)), next_obs=np.zeros((2, 3)))
    >>> with tempfile.TemporaryDirectory() as tmp, PreferenceDB(f"{tmp}/s.db") as db:
    ...     a, b = db.add_segments([seg, seg])
    ...     q = db.add_query(a, b, disagreement=None, timestep=0)
    ...     db.answer(q.id, "left", "human:ana").mu
    1.0
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import operator
import os
import sqlite3
import struct
import threading
import time
import zlib
from collections import OrderedDict
from collections.abc import Container, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

import numpy as np

from prefrl_nb.data.segments import (
    LABELS,
    Comparison,
    Label,
    Query,
    Segment,
    check_labeller,
    label_to_mu,
)

SCHEMA_VERSION = 1
"""Version of the file layout, stored as ``PRAGMA user_version``. Bump it (and add a
migration) whenever a table changes."""

APPLICATION_ID = 0x50524546
"""``PRAGMA application_id`` of our files ("PREF"): tells our files from other SQLite files."""

EXPORT_FORMAT = "prefrl-nb-preferences"
EXPORT_VERSION = 1

_SQLITE_MAGIC = b"SQLite format 3\x00"
_TABLES = ("segments", "queries", "comparisons", "config", "meta", "checkpoints")
_CANT_TELL: list[str] = [lab for lab in LABELS if label_to_mu(lab) is None]
# μ computed by SQLite from the same table as label_to_mu, so training_ids needs no loop.
_MU_SQL = "CASE label " + " ".join(
    f"WHEN '{lab}' THEN {label_to_mu(lab)!r}" for lab in LABELS if label_to_mu(lab) is not None
) + " END"
_BUSY_TIMEOUT_S = 10.0
_MAX_IDLE_READERS = 4
_IN_CHUNK = 500  # ids per "IN (...)" query, well under SQLite's bound-parameter limit

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS segments (
    id         INTEGER PRIMARY KEY,
    env_id     TEXT    NOT NULL,
    timestep   INTEGER NOT NULL,
    episode    INTEGER NOT NULL,
    start      INTEGER NOT NULL,
    length     INTEGER NOT NULL,
    created_at REAL    NOT NULL,
    checksum   INTEGER NOT NULL,  -- CRC-32 of data: SQLite checks pages, not blob bytes
    data       BLOB    NOT NULL   -- last, so reading the other columns skips its pages
);
-- AUTOINCREMENT: an id is never handed out twice, even after the newest row is deleted
-- (undo), so a stale id held by a UI can never hit a newer answer.
CREATE TABLE IF NOT EXISTS queries (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    left_id      INTEGER NOT NULL REFERENCES segments(id),
    right_id     INTEGER NOT NULL REFERENCES segments(id),
    disagreement REAL,
    timestep     INTEGER NOT NULL,
    created_at   REAL    NOT NULL
);
CREATE TABLE IF NOT EXISTS comparisons (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id      INTEGER UNIQUE REFERENCES queries(id),  -- at most one answer per query
    left_id       INTEGER NOT NULL REFERENCES segments(id),
    right_id      INTEGER NOT NULL REFERENCES segments(id),
    label         TEXT    NOT NULL CHECK (label IN ({", ".join(f"'{lab}'" for lab in LABELS)})),
    labeller      TEXT    NOT NULL,
    created_at    REAL    NOT NULL,
    response_time REAL,
    disagreement  REAL,
    timestep      INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS config (
    id         INTEGER PRIMARY KEY CHECK (id = 1),
    value      TEXT NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS checkpoints (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    kind       TEXT    NOT NULL,
    path       TEXT    NOT NULL,
    timestep   INTEGER NOT NULL,
    created_at REAL    NOT NULL,
    extra      TEXT    NOT NULL
);
CREATE INDEX IF NOT EXISTS checkpoints_by_kind ON checkpoints(kind, id);
"""

_COMPARISON_COLUMNS = (
    "id, query_id, left_id, right_id, label, labeller, created_at, response_time, "
    "disagreement, timestep"
)
_QUERY_COLUMNS = "id, left_id, right_id, disagreement, timestep, created_at"
_SEGMENT_COLUMNS = "id, env_id, timestep, episode, start, checksum, data"


# ---------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------


class DatabaseError(Exception):
    """Base class of every error this module raises about a database file."""


class NotADatabaseError(DatabaseError):
    """The file is not a preference database (a text file, or another program's SQLite file)."""


class SchemaTooNewError(DatabaseError):
    """The file was written by a newer version of prefrl-nb than the one running."""


class CorruptDatabaseError(DatabaseError):
    """The file is a preference database but parts of it are damaged."""


class AlreadyAnsweredError(DatabaseError):
    """The query already has an answer; undo that comparison before answering again."""


class NotFoundError(DatabaseError, LookupError):
    """No row with the requested id."""


class ExportFormatError(DatabaseError, ValueError):
    """An export directory is incomplete or inconsistent."""


@dataclasses.dataclass(frozen=True)
class ImportResult:
    """What :meth:`PreferenceDB.import_from` added, as maps from exported to new ids."""

    segment_ids: dict[int, int]
    """Exported segment id → id in this database."""
    comparison_ids: dict[int, int]
    """Exported comparison id → id in this database."""
    query_ids: dict[int, int]
    """Exported query id → id of the query recreated in this database."""
    already_here: dict[int, int] = dataclasses.field(default_factory=dict)
    """Exported comparison id → id of the same comparison found here, not imported again
    (same labeller, answer and time, on segments of the same content)."""


# ---------------------------------------------------------------------------------------
# Segment blobs
# ---------------------------------------------------------------------------------------

# A blob is: magic, header length (uint32 LE), a JSON header listing each array as
# [name, dtype, shape, offset] (or [name, dtype, shape, offset, stored bytes] for an array
# stored deflated), then the C-order bytes of the arrays, each starting at a multiple of 8
# so np.frombuffer gives aligned, read-only views without copying. Only pictures are
# deflated (byte arrays of at least _DEFLATE_MIN bytes: stacked Atari frames repeat three
# of their four frames from one step to the next, and a game's screen is mostly flat
# colour); vector segments stay raw views.
_BLOB_MAGIC = b"PSG1"
_DEFLATE_MIN = 16 * 1024
_DEFLATE_LEVEL = 1  # fast: ~10x smaller on Pong's stacked frames already
_BLOB_PREFIX = struct.Struct("<4sI")
_ARRAY_FIELDS = ("obs", "actions", "next_obs", "true_rewards", "qpos", "qvel", "state", "failed")
_INFO_PREFIX = "info:"
_NUMERIC_KINDS = "biufc"


def _align8(n: int) -> int:
    return (n + 7) & ~7


def _check_numeric(name: str, value: np.ndarray) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise TypeError(f"segment field {name!r} must be a numpy array, got {type(value).__name__}")
    if value.dtype.kind not in _NUMERIC_KINDS:
        raise ValueError(
            f"segment field {name!r} has dtype {value.dtype}; only bool, integer, float and "
            "complex arrays can be stored"
        )
    return value


def _named_arrays(seg: Segment) -> list[tuple[str, np.ndarray]]:
    """The segment's arrays that are set: fields by name, infos as ``info:<key>``."""
    out = [(name, getattr(seg, name)) for name in _ARRAY_FIELDS if getattr(seg, name) is not None]
    for key, value in seg.infos.items():
        if not isinstance(key, str):
            raise TypeError(f"segment info keys must be strings, got {key!r}")
        out.append((_INFO_PREFIX + key, np.asarray(value)))
    return out


def encode_segment(seg: Segment) -> bytes:
    """Pack a segment's arrays into one blob (field metadata lives in table columns).

    ``next_obs`` usually repeats ``obs`` shifted by one step; then only its last row is
    stored (compared bit for bit, so ``-0.0`` and ``0.0`` stay distinct), which saves a
    third of a MuJoCo segment.
    """
    next_obs_tail = (
        seg.next_obs.dtype == seg.obs.dtype
        and seg.next_obs[:-1].tobytes() == seg.obs[1:].tobytes()
    )
    arrays = [
        (name, _check_numeric(name, value[-1:] if name == "next_obs" and next_obs_tail
                              else value))
        for name, value in _named_arrays(seg)
    ]

    entries: list[list[Any]] = []
    payloads = []
    offset = 0
    for name, value in arrays:
        raw = np.ascontiguousarray(value).tobytes()
        entry: list[Any] = [name, value.dtype.str, list(value.shape), offset]
        if value.dtype.itemsize == 1 and len(raw) >= _DEFLATE_MIN:
            raw = zlib.compress(raw, _DEFLATE_LEVEL)
            entry.append(len(raw))
        entries.append(entry)
        payloads.append(raw)
        offset = _align8(offset + len(raw))
    header = json.dumps({"arrays": entries, "next_obs_tail": next_obs_tail}).encode()
    start = _align8(_BLOB_PREFIX.size + len(header))
    out = bytearray(start + offset)
    _BLOB_PREFIX.pack_into(out, 0, _BLOB_MAGIC, len(header))
    out[_BLOB_PREFIX.size : _BLOB_PREFIX.size + len(header)] = header
    for entry, raw in zip(entries, payloads, strict=True):
        off = entry[3]
        out[start + off : start + off + len(raw)] = raw
    return bytes(out)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@functools.lru_cache(maxsize=256)
def _parse_header(
    header: bytes,
) -> tuple[tuple[tuple[str, bool, np.dtype[Any], tuple[int, ...], int, int, int], ...], bool]:
    """Parsed blob header: (name, is_info, dtype, shape, offset, count, deflated bytes or 0)
    per array, and whether next_obs is stored as its last row. Cached: segments of one
    environment all share the same header (deflated ones rarely), and parsing it anew took
    longer than the rest of decoding."""
    parsed = json.loads(header)
    entries = tuple(
        (
            name[len(_INFO_PREFIX) :] if name.startswith(_INFO_PREFIX) else name,
            name.startswith(_INFO_PREFIX), np.dtype(dtype_str), tuple(shape), offset,
            math.prod(shape), int(rest[0]) if rest else 0,
        )
        for name, dtype_str, shape, offset, *rest in parsed["arrays"]
    )
    return entries, bool(parsed["next_obs_tail"])


def decode_segment(
    blob: bytes, *, env_id: str = "", timestep: int = 0, episode: int = -1, start: int = 0,
) -> Segment:
    """Inverse of :func:`encode_segment`. The arrays are read-only views into ``blob``.

    Raises:
        ValueError: if the blob is not a segment blob.
    """
    magic, header_len = _BLOB_PREFIX.unpack_from(blob)
    if magic != _BLOB_MAGIC:
        raise ValueError(f"not a segment blob (starts with {magic!r})")
    entries, next_obs_tail = _parse_header(
        blob[_BLOB_PREFIX.size : _BLOB_PREFIX.size + header_len]
    )
    base = _align8(_BLOB_PREFIX.size + header_len)
    fields: dict[str, Any] = {}
    infos: dict[str, np.ndarray] = {}
    for name, is_info, dtype, shape, offset, count, deflated in entries:
        if count == 0:
            value = _readonly(np.empty(shape, dtype))
        elif deflated:
            raw = zlib.decompress(blob[base + offset : base + offset + deflated])
            value = np.frombuffer(raw, dtype, count).reshape(shape)
        else:
            value = np.frombuffer(blob, dtype, count, base + offset).reshape(shape)
        (infos if is_info else fields)[name] = value
    if next_obs_tail:
        fields["next_obs"] = _readonly(np.concatenate([fields["obs"][1:], fields["next_obs"]]))
    return Segment(
        **fields, infos=infos, env_id=env_id, timestep=timestep, episode=episode, start=start
    )


def _segment_nbytes(seg: Segment) -> int:
    """Approximate memory a decoded segment holds, for the cache's budget."""
    total = sum(v.nbytes for v in seg.infos.values())
    for name in _ARRAY_FIELDS:
        value = getattr(seg, name)
        if value is not None:
            total += value.nbytes
    return total + 1024  # Python objects around the arrays


class _SegmentCache:
    """Thread-safe LRU of decoded segments, bounded by their bytes.

    Segments never change once stored, so entries never go stale. Bounded by bytes rather
    than count because a segment of image observations is a thousand times a MuJoCo one.
    A plain LRU gets no hits at all when every reward fit reads more segments than fit, in
    the same order each time; so a read never evicts segments it used itself, and once the
    cache holds only those it stops adding. Then each fit finds as many as fit.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[int, tuple[Segment, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get_many(self, ids: Iterable[int]) -> dict[int, Segment]:
        """The cached ones among ``ids``, marked as recently used."""
        out: dict[int, Segment] = {}
        with self._lock:
            for i in ids:
                item = self._items.get(i)
                if item is not None:
                    self._items.move_to_end(i)
                    out[i] = item[0]
        return out

    def put_many(self, items: Iterable[tuple[int, Segment]], protect: Container[int] = ()) -> None:
        """Add segments, evicting the least recently used ones except those in ``protect``."""
        with self._lock:
            for segment_id, seg in items:
                size = _segment_nbytes(seg)
                if segment_id in self._items or size > self.max_bytes:
                    continue
                while self._bytes + size > self.max_bytes:
                    oldest = next(iter(self._items))
                    if oldest in protect:
                        return  # recently used ones sit at the end: all are protected
                    self._bytes -= self._items.pop(oldest)[1]
                self._items[segment_id] = (seg, size)
                self._bytes += size


# ---------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON data")


def _to_json(value: Any, what: str) -> str:
    try:
        return json.dumps(value, default=_json_default)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"{what} must be JSON data (numbers, strings, booleans, None, lists and dicts "
            f"with string keys; numpy scalars and arrays are converted): {e}"
        ) from None


def _meta_text(key: Any, value: Any) -> str:
    """The stored text of a meta value; its key must be a string."""
    if not isinstance(key, str):
        raise TypeError(f"meta keys are strings, got {key!r}")
    return _to_json(value, f"meta value for {key!r}")


def _opt_float(value: float | None, what: str) -> float | None:
    if value is None:
        return None
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{what} must be a finite number or None, got {value!r}")
    return out


def _index(value: Any, what: str) -> int:
    """An integer id or timestep; numpy integers welcome (sqlite3 cannot bind them)."""
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{what} must be an integer, got {value!r}") from None


def _comparison_from_row(row: Sequence[Any]) -> Comparison:
    cid, qid, left, right, label, labeller, created, rt, dis, ts = row
    return Comparison(
        left_id=left, right_id=right, label=label, labeller=labeller, created_at=created,
        response_time=rt, disagreement=dis, timestep=ts, query_id=qid, id=cid,
    )


def _query_from_row(row: Sequence[Any]) -> Query:
    qid, left, right, dis, ts, created = row
    return Query(id=qid, left_id=left, right_id=right, disagreement=dis, timestep=ts,
                 created_at=created)


def _translate(path: Path, e: sqlite3.Error) -> DatabaseError:
    msg = str(e)
    if isinstance(e, sqlite3.DatabaseError) and (
        "malformed" in msg or "not a database" in msg
    ):
        return CorruptDatabaseError(
            f"{path} is damaged ({msg}); restore it from a backup or an export"
        )
    if "locked" in msg or "busy" in msg:
        return DatabaseError(
            f"{path} stayed locked by another process for {_BUSY_TIMEOUT_S:.0f} s ({msg}); "
            "close other programs writing to it"
        )
    return DatabaseError(f"{path}: {msg}")


def _check_magic(path: Path) -> None:
    """Raise :class:`NotADatabaseError` if ``path`` does not start as SQLite files do (read
    only where SQLite could not read it: see :func:`_validate_existing`)."""
    with open(path, "rb") as f:
        head = f.read(100)
    if not head.startswith(_SQLITE_MAGIC):
        raise NotADatabaseError(
            f"{path} is not an SQLite database (it starts with {head[:16]!r}); "
            "choose a new file name for the session database"
        )


def _validate_existing(path: Path, verify: bool) -> bool:
    """Check an existing file without writing to it. Returns True if it needs initializing.

    Raises:
        NotADatabaseError, SchemaTooNewError, CorruptDatabaseError: see the classes.
    """
    if path.is_dir():
        raise NotADatabaseError(f"{path} is a directory; give the path of a database file")
    if path.stat().st_size == 0:
        return True  # SQLite treats an empty file as an empty database
    # The file is read through SQLite only: it may be open in this process already (a
    # session running while a cell opens it again), and POSIX drops every lock a process
    # holds on a file when the process closes any descriptor of it, which SQLite avoids for
    # its own. Without its lock, another process's closing connection would take itself for
    # the last one and remove the WAL under the running session.
    # Without a WAL or rollback journal beside it the file itself is the whole state, so it
    # is opened immutable: no locks and no -wal/-shm side files are created.
    side_files = any(Path(f"{path}{s}").exists() for s in ("-wal", "-journal"))
    uri = path.resolve().as_uri() + ("?mode=ro" if side_files else "?mode=ro&immutable=1")
    try:
        con = sqlite3.connect(uri, uri=True, isolation_level=None)
        try:
            app_id = con.execute("PRAGMA application_id").fetchone()[0]
            version = con.execute("PRAGMA user_version").fetchone()[0]
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
            }
            check = (
                [r[0] for r in con.execute("PRAGMA quick_check(5)")]
                if verify and app_id == APPLICATION_ID and version <= SCHEMA_VERSION
                else ["ok"]
            )
        finally:
            con.close()
    except sqlite3.Error as e:
        if isinstance(e, sqlite3.DatabaseError) and "not a database" in str(e):
            _check_magic(path)
        raise CorruptDatabaseError(
            f"{path} has an SQLite header but cannot be read ({e}); "
            "it is damaged: restore it from a backup or an export"
        ) from e
    if app_id != APPLICATION_ID:
        if app_id == 0 and not tables:
            return True  # an empty SQLite file: ours to fill
        raise NotADatabaseError(
            f"{path} is an SQLite database of another program (application id {app_id:#x}, "
            f"tables {sorted(tables)}), not a prefrl-nb preference database; "
            "choose a new file name"
        )
    if version > SCHEMA_VERSION:
        raise SchemaTooNewError(
            f"{path} has schema version {version} but this prefrl-nb reads versions up to "
            f"{SCHEMA_VERSION}; upgrade prefrl-nb to open it (the file was left unchanged)"
        )
    if version < 1:
        raise CorruptDatabaseError(f"{path} has no schema version; it is damaged")
    missing = [t for t in _TABLES if t not in tables]
    if missing:
        raise CorruptDatabaseError(f"{path} lacks the tables {missing}; it is damaged")
    if check != ["ok"]:
        raise CorruptDatabaseError(
            f"{path} is damaged: SQLite's integrity check reports {'; '.join(check)}. "
            "Restore it from a backup or an export (the file was left unchanged)"
        )
    return False


# ---------------------------------------------------------------------------------------
# The database
# ---------------------------------------------------------------------------------------


class PreferenceDB:
    """Segments, queries and answers of one session, in one SQLite file.

    Safe to share between threads. Writes go through a single connection behind a lock:
    SQLite allows one writer at a time anyway, and a Python lock hands over in
    microseconds where competing connections would back off on the file lock for
    milliseconds. Reads use a small pool of separate connections, so a reward fit reading
    thousands of segments never delays an answer being recorded, and each read sees a
    consistent snapshot (WAL mode).

    Args:
        path: The database file; created (with its parent directories) if missing.
        cache_bytes: Memory budget of the cache of decoded segments (0 disables it). A
            reward fit that reads more segments than fit re-decodes them.
        verify: Run SQLite's quick integrity check when opening an existing file (reads
            the whole file once).

    Raises:
        NotADatabaseError: the file is not a preference database.
        SchemaTooNewError: the file was written by a newer prefrl-nb.
        CorruptDatabaseError: the file is damaged.
    """

    def __init__(
        self, path: str | os.PathLike[str], *, cache_bytes: int = 256 * 2**20,
        verify: bool = True,
    ) -> None:
        self.path = Path(path)
        self._closed = True
        self._cache = _SegmentCache(cache_bytes)
        self._write_lock = threading.Lock()
        self._pool_lock = threading.Lock()
        self._idle: list[sqlite3.Connection] = []
        fresh = not self.path.exists() or _validate_existing(self.path, verify)
        if fresh:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._writer = self._connect()
            try:
                self._writer.execute("PRAGMA journal_mode = WAL")
                # FULL: the WAL is fsynced at every commit, so an answer survives a power cut
                # too, not only a crash of this process (NORMAL would only promise the latter).
                self._writer.execute("PRAGMA synchronous = FULL")
                self._writer.execute("PRAGMA foreign_keys = ON")
                # The WAL is reused after checkpoints; cap what it keeps after a bulk import.
                self._writer.execute("PRAGMA journal_size_limit = 67108864")
                if fresh:
                    self._initialize()
            except BaseException:
                self._writer.close()
                raise
        except sqlite3.Error as e:
            raise _translate(self.path, e) from e
        self._closed = False

    def _connect(self) -> sqlite3.Connection:
        # check_same_thread=False: the writer is used from any thread under _write_lock, a
        # reader by one thread at a time through the pool.
        return sqlite3.connect(
            self.path, timeout=_BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
        )

    def _initialize(self) -> None:
        con = self._writer
        con.execute("BEGIN IMMEDIATE")
        try:
            # Checked again under the write lock: another process may have created it meanwhile.
            if con.execute("PRAGMA application_id").fetchone()[0] != APPLICATION_ID:
                for statement in _SCHEMA.split(";"):
                    if statement.strip():
                        con.execute(statement)
                con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            con.execute("COMMIT")
        except BaseException:
            if con.in_transaction:
                con.execute("ROLLBACK")
            raise

    # -- lifecycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Close every connection. Idempotent; later calls to other methods raise."""
        with self._pool_lock:
            if self._closed:
                return
            self._closed = True
            idle, self._idle = self._idle, []
        for con in idle:
            con.close()
        with self._write_lock:
            # Closed last: the last connection checkpoints the WAL and removes -wal/-shm.
            self._writer.close()

    def __enter__(self) -> PreferenceDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PreferenceDB({str(self.path)!r}{', closed' if self._closed else ''})"

    def _check_open(self) -> None:
        if self._closed:
            raise DatabaseError(f"the database {self.path} is closed; open it again")

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; committed (durably) when the block exits."""
        with self._write_lock:
            self._check_open()
            con = self._writer
            try:
                # IMMEDIATE takes the write lock now, so another process can't make this
                # transaction fail half way with "database is locked".
                con.execute("BEGIN IMMEDIATE")
                try:
                    yield con
                    con.execute("COMMIT")
                finally:
                    if con.in_transaction:
                        con.execute("ROLLBACK")
            except sqlite3.Error as e:
                raise _translate(self.path, e) from e

    @contextmanager
    def _read(self, snapshot: bool = False) -> Iterator[sqlite3.Connection]:
        """A pooled read connection; ``snapshot``: several statements see one state."""
        with self._pool_lock:
            self._check_open()
            con = self._idle.pop() if self._idle else None
        try:
            if con is None:
                con = self._connect()
                con.execute("PRAGMA query_only = ON")
            if snapshot:
                con.execute("BEGIN")
            try:
                yield con
            finally:
                if con.in_transaction:
                    con.execute("COMMIT")  # ends the read transaction, nothing to write
        except sqlite3.Error as e:
            raise _translate(self.path, e) from e
        finally:
            if con is not None:
                with self._pool_lock:
                    keep = not self._closed and len(self._idle) < _MAX_IDLE_READERS
                    if keep:
                        self._idle.append(con)
                if not keep:
                    con.close()

    # -- segments -------------------------------------------------------------------------

    def add_segment(self, seg: Segment) -> int:
        """Store one segment; returns its id."""
        return self.add_segments([seg])[0]

    def add_segments(self, segs: Sequence[Segment]) -> list[int]:
        """Store segments in one transaction; returns their ids in order."""
        rows = self._segment_rows(segs)  # encoded before taking the write lock
        with self._write() as con:
            ids = self._insert_segments(con, rows)
        self._cache.put_many(zip(ids, segs, strict=True))
        return ids

    def add_pairs(
        self, pairs: Sequence[tuple[Segment, Segment, float | None, int]],
        meta: Mapping[str, Any] | None = None,
    ) -> list[Query]:
        """Store each pair's two segments and its query, ``(left, right, disagreement,
        timestep)``, and the ``meta`` values, all in one transaction: the chosen pairs and
        the state of what chose them (e.g. its random generator) are saved together or
        not at all. Returns the queries in order."""
        segs = [seg for left, right, _, _ in pairs for seg in (left, right)]
        rows = self._segment_rows(segs)
        texts = {key: _meta_text(key, value) for key, value in (meta or {}).items()}
        now = time.time()
        with self._write() as con:
            ids = self._insert_segments(con, rows)
            queries = self._insert_queries(con, [
                (ids[2 * i], ids[2 * i + 1], _opt_float(dis, "disagreement"),
                 _index(ts, "timestep"), now)
                for i, (_, _, dis, ts) in enumerate(pairs)
            ])
            for key, text in texts.items():
                self._put_meta(con, key, text)
        self._cache.put_many(zip(ids, segs, strict=True))
        return queries

    def _segment_rows(self, segs: Sequence[Segment]) -> list[tuple[Any, ...]]:
        now = time.time()
        rows = []
        for seg in segs:
            if not isinstance(seg, Segment):
                raise TypeError(f"add_segments takes Segment objects, got {type(seg).__name__}")
            blob = encode_segment(seg)
            rows.append((
                str(seg.env_id), _index(seg.timestep, "segment timestep"),
                _index(seg.episode, "segment episode"), _index(seg.start, "segment start"),
                len(seg), now, zlib.crc32(blob), blob,
            ))
        return rows

    @staticmethod
    def _insert_segments(con: sqlite3.Connection, rows: Sequence[tuple[Any, ...]]) -> list[int]:
        return [
            cast(int, con.execute(
                "INSERT INTO segments (env_id, timestep, episode, start, length, "
                "created_at, checksum, data) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", row,
            ).lastrowid)
            for row in rows
        ]

    def get_segment(self, segment_id: int) -> Segment:
        """One stored segment (read-only arrays; the same object while it stays cached).

        Raises:
            NotFoundError: no segment has this id.
            CorruptDatabaseError: its stored bytes are damaged.
        """
        return self.get_segments([segment_id])[0]

    def get_segments(self, ids: Sequence[int]) -> list[Segment]:
        """Stored segments in the order of ``ids`` (repeats allowed)."""
        wanted = [_index(i, "segment id") for i in ids]
        found = self._cache.get_many(wanted)
        missing = sorted(set(wanted) - found.keys())
        if missing:
            rows = []
            with self._read() as con:
                for k in range(0, len(missing), _IN_CHUNK):
                    chunk = missing[k : k + _IN_CHUNK]
                    rows += con.execute(
                        f"SELECT {_SEGMENT_COLUMNS} FROM segments "
                        f"WHERE id IN ({', '.join('?' * len(chunk))})", chunk,
                    ).fetchall()
            decoded = [(row[0], self._decode_row(row)) for row in rows]
            found.update(decoded)
            self._cache.put_many(decoded, protect=found.keys())
            absent = [i for i in missing if i not in found]
            if absent:
                raise NotFoundError(
                    f"no segment with id {', '.join(map(str, absent[:10]))}"
                    f"{' …' if len(absent) > 10 else ''} in {self.path}"
                )
        return [found[i] for i in wanted]

    def _decode_row(self, row: Sequence[Any]) -> Segment:
        sid, env_id, timestep, episode, start, checksum, blob = row
        if zlib.crc32(blob) != checksum:
            raise CorruptDatabaseError(
                f"segment {sid} in {self.path} is damaged (checksum mismatch); "
                "restore the file from a backup or an export"
            )
        try:
            return decode_segment(
                blob, env_id=env_id, timestep=timestep, episode=episode, start=start
            )
        except (ValueError, KeyError, TypeError, struct.error) as e:
            raise CorruptDatabaseError(
                f"segment {sid} in {self.path} cannot be decoded: {e}"
            ) from e

    def num_segments(self) -> int:
        with self._read() as con:
            return int(con.execute("SELECT count(*) FROM segments").fetchone()[0])

    def _require_segments(self, con: sqlite3.Connection, ids: Iterable[int]) -> None:
        need = sorted(set(ids))
        have = {
            r[0] for r in con.execute(
                f"SELECT id FROM segments WHERE id IN ({', '.join('?' * len(need))})", need
            )
        }
        absent = [i for i in need if i not in have]
        if absent:
            raise NotFoundError(
                f"no segment with id {', '.join(map(str, absent))} in {self.path}; "
                "store segments with add_segment before referring to them"
            )

    # -- queries --------------------------------------------------------------------------

    def add_query(
        self, left_id: int, right_id: int, disagreement: float | None, timestep: int
    ) -> Query:
        """Record that the pair (left, right) should be judged."""
        return self.add_queries([(left_id, right_id, disagreement)], timestep)[0]

    def add_queries(
        self, pairs: Sequence[tuple[int, int, float | None]], timestep: int
    ) -> list[Query]:
        """Record several ``(left_id, right_id, disagreement)`` queries in one transaction."""
        now = time.time()
        ts = _index(timestep, "timestep")
        rows = [
            (_index(left, "left_id"), _index(right, "right_id"),
             _opt_float(dis, "disagreement"), ts, now)
            for left, right, dis in pairs
        ]
        with self._write() as con:
            if rows:
                self._require_segments(con, [r[0] for r in rows] + [r[1] for r in rows])
            return self._insert_queries(con, rows)

    @staticmethod
    def _insert_queries(con: sqlite3.Connection, rows: Sequence[tuple[Any, ...]]) -> list[Query]:
        out = []
        for row in rows:
            qid = con.execute(
                "INSERT INTO queries (left_id, right_id, disagreement, timestep, created_at) "
                "VALUES (?, ?, ?, ?, ?)", row,
            ).lastrowid
            out.append(_query_from_row((qid, *row)))
        return out

    def get_query(self, query_id: int) -> Query:
        qid = _index(query_id, "query id")
        with self._read() as con:
            row = con.execute(
                f"SELECT {_QUERY_COLUMNS} FROM queries WHERE id = ?", (qid,)
            ).fetchone()
        if row is None:
            raise NotFoundError(f"no query with id {qid} in {self.path}")
        return _query_from_row(row)

    def pending_queries(self) -> list[Query]:
        """Queries without an answer yet, oldest first."""
        with self._read() as con:
            rows = con.execute(
                f"SELECT {_QUERY_COLUMNS} FROM queries q WHERE NOT EXISTS "
                "(SELECT 1 FROM comparisons c WHERE c.query_id = q.id) ORDER BY id"
            ).fetchall()
        return [_query_from_row(r) for r in rows]

    def num_queries(self, *, pending_only: bool = False) -> int:
        sql = "SELECT count(*) FROM queries q"
        if pending_only:
            sql += " WHERE NOT EXISTS (SELECT 1 FROM comparisons c WHERE c.query_id = q.id)"
        with self._read() as con:
            return int(con.execute(sql).fetchone()[0])

    # -- comparisons ------------------------------------------------------------------------

    def answer(
        self, query_id: int, label: str, labeller: str, response_time: float | None = None
    ) -> Comparison:
        """Record a labeller's answer to a query; committed durably before this returns.

        The one call every labeller uses (a person through the UI, a synthetic teacher).
        The comparison copies the query's pair, disagreement and timestep.

        Args:
            query_id: The query answered.
            label: ``"left"``, ``"right"``, ``"equal"`` or ``"cant_tell"``.
            labeller: Who answered, ``kind:name`` (``"human:ana"``, ``"teacher:perfect"``).
            response_time: Seconds from showing the pair to the answer, if known.

        Raises:
            ValueError: bad label, labeller id or response time.
            NotFoundError: no such query.
            AlreadyAnsweredError: the query already has an answer (a double click).
        """
        qid = _index(query_id, "query id")
        label_to_mu(label)
        check_labeller(labeller)
        rt = _opt_float(response_time, "response time")
        now = time.time()
        with self._write() as con:
            row = con.execute(
                f"SELECT {_QUERY_COLUMNS} FROM queries WHERE id = ?", (qid,)
            ).fetchone()
            if row is None:
                raise NotFoundError(f"no query with id {qid} in {self.path}")
            query = _query_from_row(row)
            prior = con.execute(
                "SELECT id, label, labeller FROM comparisons WHERE query_id = ?", (qid,)
            ).fetchone()
            if prior is not None:
                raise AlreadyAnsweredError(
                    f"query {qid} already has an answer ({prior[1]!r} by {prior[2]}, "
                    f"comparison {prior[0]}); undo that comparison first to change it"
                )
            comp = Comparison(
                left_id=query.left_id, right_id=query.right_id, label=cast(Label, label),
                labeller=labeller, created_at=now, response_time=rt,
                disagreement=query.disagreement, timestep=query.timestep, query_id=qid,
            )
            return self._insert_comparison(con, comp)

    def add_comparison(
        self, left_id: int, right_id: int, label: str, labeller: str, *,
        response_time: float | None = None, disagreement: float | None = None,
        timestep: int = 0, created_at: float | None = None,
    ) -> Comparison:
        """Record an answer that belongs to no query (imports, scripted data sets)."""
        comp = Comparison(
            left_id=_index(left_id, "left_id"), right_id=_index(right_id, "right_id"),
            label=cast(Label, label), labeller=labeller,
            created_at=time.time() if created_at is None else float(created_at),
            response_time=_opt_float(response_time, "response time"),
            disagreement=_opt_float(disagreement, "disagreement"),
            timestep=_index(timestep, "timestep"),
        )
        return self.add_comparisons([comp])[0]

    def add_comparisons(self, comps: Sequence[Comparison]) -> list[Comparison]:
        """Record several query-less comparisons in one transaction; returns them with ids."""
        for comp in comps:
            if comp.query_id is not None:
                raise ValueError(
                    f"comparison answers query {comp.query_id}: record it with answer()"
                )
        with self._write() as con:
            if comps:
                self._require_segments(
                    con, [c.left_id for c in comps] + [c.right_id for c in comps]
                )
            return [self._insert_comparison(con, c) for c in comps]

    @staticmethod
    def _insert_comparison(con: sqlite3.Connection, comp: Comparison) -> Comparison:
        cid = con.execute(
            "INSERT INTO comparisons (query_id, left_id, right_id, label, labeller, created_at, "
            "response_time, disagreement, timestep) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (comp.query_id, comp.left_id, comp.right_id, comp.label, comp.labeller,
             comp.created_at, comp.response_time, comp.disagreement, comp.timestep),
        ).lastrowid
        return dataclasses.replace(comp, id=cid)

    def get_comparison(self, comparison_id: int) -> Comparison:
        cid = _index(comparison_id, "comparison id")
        with self._read() as con:
            row = con.execute(
                f"SELECT {_COMPARISON_COLUMNS} FROM comparisons WHERE id = ?", (cid,)
            ).fetchone()
        if row is None:
            raise NotFoundError(f"no comparison with id {cid} in {self.path}")
        return _comparison_from_row(row)

    def undo(self, comparison_id: int) -> Query | None:
        """Delete exactly this comparison; returns its query, pending again, if it had one.

        Raises:
            NotFoundError: no such comparison (already undone?).
        """
        cid = _index(comparison_id, "comparison id")
        with self._write() as con:
            row = con.execute(
                "SELECT query_id FROM comparisons WHERE id = ?", (cid,)
            ).fetchone()
            if row is None:
                raise NotFoundError(f"no comparison with id {cid} in {self.path} to undo")
            con.execute("DELETE FROM comparisons WHERE id = ?", (cid,))
            if row[0] is None:
                return None
            qrow = con.execute(
                f"SELECT {_QUERY_COLUMNS} FROM queries WHERE id = ?", (row[0],)
            ).fetchone()
        return _query_from_row(qrow)

    def comparisons(self, *, include_cant_tell: bool = True) -> list[Comparison]:
        """All comparisons ordered by id."""
        sql = f"SELECT {_COMPARISON_COLUMNS} FROM comparisons"
        params: list[str] = []
        if not include_cant_tell:
            sql += f" WHERE label NOT IN ({', '.join('?' * len(_CANT_TELL))})"
            params = _CANT_TELL
        with self._read() as con:
            rows = con.execute(sql + " ORDER BY id", params).fetchall()
        return [_comparison_from_row(r) for r in rows]

    def num_comparisons(self, *, trainable_only: bool = False) -> int:
        """Number of comparisons; ``trainable_only``: leave out "can't tell" answers."""
        sql = "SELECT count(*) FROM comparisons"
        params: list[str] = []
        if trainable_only:
            sql += f" WHERE label NOT IN ({', '.join('?' * len(_CANT_TELL))})"
            params = _CANT_TELL
        with self._read() as con:
            return int(con.execute(sql, params).fetchone()[0])

    def training_ids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The training data as ids: left ids (P,) int64, right ids (P,) int64, μ (P,) float64.

        "Can't tell" answers are left out; ``equal`` gives μ = 0.5. Ordered by comparison id.
        """
        with self._read() as con:
            rows = con.execute(
                f"SELECT left_id, right_id, {_MU_SQL} FROM comparisons "
                f"WHERE label NOT IN ({', '.join('?' * len(_CANT_TELL))}) ORDER BY id",
                _CANT_TELL,
            ).fetchall()
        table = np.array(rows, dtype=np.float64).reshape(-1, 3)  # ids < 2**53: exact
        return table[:, 0].astype(np.int64), table[:, 1].astype(np.int64), table[:, 2].copy()

    def training_set(self) -> tuple[list[Segment], list[Segment], np.ndarray]:
        """Left segments, right segments and μ (P,) float64 of every trainable comparison."""
        left, right, mu = self.training_ids()
        segs = self.get_segments(np.concatenate([left, right]).tolist())
        return segs[: len(left)], segs[len(left) :], mu

    # -- config, meta, checkpoints -------------------------------------------------------

    def set_config(self, config: Mapping[str, Any]) -> None:
        """Store the run configuration (JSON), replacing any earlier one."""
        if not isinstance(config, Mapping):
            raise TypeError(
                f"config must be a mapping, got {type(config).__name__}; "
                "for a dataclass pass dataclasses.asdict(config)"
            )
        value = _to_json(dict(config), "config")
        with self._write() as con:
            con.execute(
                "INSERT INTO config (id, value, updated_at) VALUES (1, ?, ?) ON CONFLICT(id) "
                "DO UPDATE SET value = excluded.value, updated_at = excluded.updated_at",
                (value, time.time()),
            )

    def get_config(self) -> dict[str, Any] | None:
        """The stored run configuration, or ``None`` if none was set."""
        with self._read() as con:
            row = con.execute("SELECT value FROM config WHERE id = 1").fetchone()
        return None if row is None else cast(dict[str, Any], json.loads(row[0]))

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON value under ``key`` (counters, UI state)."""
        text = _meta_text(key, value)
        with self._write() as con:
            self._put_meta(con, key, text)

    @staticmethod
    def _put_meta(con: sqlite3.Connection, key: str, text: str) -> None:
        con.execute(
            "INSERT INTO meta (key, value) VALUES (?, ?) "
            "ON CONFLICT(key) DO UPDATE SET value = excluded.value", (key, text),
        )

    def get_meta(self, key: str, default: Any = None) -> Any:
        with self._read() as con:
            row = con.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    def add_checkpoint(
        self, kind: str, path: str, timestep: int, extra: Mapping[str, Any] | None = None
    ) -> int:
        """Record that a checkpoint (``kind`` e.g. ``"policy"``, ``"reward"``) was saved."""
        row = (str(kind), os.fspath(path), _index(timestep, "timestep"), time.time(),
               _to_json(dict(extra or {}), "checkpoint extra"))
        with self._write() as con:
            return cast(int, con.execute(
                "INSERT INTO checkpoints (kind, path, timestep, created_at, extra) "
                "VALUES (?, ?, ?, ?, ?)", row,
            ).lastrowid)

    def checkpoints(self, kind: str | None = None) -> list[dict[str, Any]]:
        """Checkpoint records, oldest first, optionally of one kind."""
        sql = "SELECT id, kind, path, timestep, created_at, extra FROM checkpoints"
        params: tuple[str, ...] = ()
        if kind is not None:
            sql, params = sql + " WHERE kind = ?", (kind,)
        with self._read() as con:
            rows = con.execute(sql + " ORDER BY id", params).fetchall()
        keys = ("id", "kind", "path", "timestep", "created_at", "extra")
        return [dict(zip(keys, (*r[:5], json.loads(r[5])), strict=True)) for r in rows]

    def latest_checkpoint(self, kind: str) -> dict[str, Any] | None:
        """The most recently recorded checkpoint of ``kind``:
        ``{"id", "kind", "path", "timestep", "created_at", "extra"}``, or ``None``."""
        found = self.checkpoints(kind)
        return found[-1] if found else None

    # -- export and import -----------------------------------------------------------------

    def export(self, out_dir: str | os.PathLike[str]) -> Path:
        """Write every comparison and the segments it uses to a portable directory.

        The directory holds ``comparisons.jsonl`` (one comparison a line, with the query it
        answered, if any), ``manifest.json`` (format version, the run config and segment
        metadata) and ``segments.npz``, readable with numpy alone. Segments whose arrays
        have the same fields, dtypes and per-step shapes form a group ``g``; each field of a
        group is one array ``g{g}/{field}`` (``g{g}/info/{j}`` for the j-th info entry) with
        the group's segments stacked along the first axis, in the order and with the lengths
        the manifest lists. Pending queries are not exported. Existing export files in
        ``out_dir`` are replaced.

        Returns:
            ``out_dir`` as a :class:`Path`.
        """
        out = Path(out_dir)
        with self._read(snapshot=True) as con:
            rows = con.execute(
                f"SELECT {', '.join('c.' + c for c in _COMPARISON_COLUMNS.split(', '))}, "
                "q.created_at FROM comparisons c LEFT JOIN queries q ON q.id = c.query_id "
                "ORDER BY c.id"
            ).fetchall()
            config_row = con.execute("SELECT value FROM config WHERE id = 1").fetchone()
        seg_ids = sorted({r[2] for r in rows} | {r[3] for r in rows})
        segs = self.get_segments(seg_ids)

        # Stacking per group keeps the archive to a few arrays: numpy spends ~0.2 ms on
        # each array it loads, which made one array per segment field take minutes.
        groups: dict[tuple[Any, ...], list[tuple[int, Segment]]] = {}
        for sid, seg in zip(seg_ids, segs, strict=True):
            signature = tuple(
                (name, a.dtype.str, a.shape[1:]) for name, a in _named_arrays(seg)
            )
            groups.setdefault(signature, []).append((sid, seg))
        arrays: dict[str, np.ndarray] = {}
        group_meta = []
        for g, (signature, members) in enumerate(groups.items()):
            names = [name for name, _, _ in signature]
            fields = [n for n in names if not n.startswith(_INFO_PREFIX)]
            infos = [n[len(_INFO_PREFIX) :] for n in names if n.startswith(_INFO_PREFIX)]
            stacked = zip(*(dict(_named_arrays(seg)).values() for _, seg in members),
                          strict=True)
            for name, parts in zip(names, stacked, strict=True):
                key = (f"g{g}/info/{infos.index(name[len(_INFO_PREFIX):])}"
                       if name.startswith(_INFO_PREFIX) else f"g{g}/{name}")
                arrays[key] = np.concatenate(parts)
            group_meta.append({
                "fields": fields, "infos": infos,
                "segments": [{
                    "id": sid, "length": len(seg), "env_id": seg.env_id,
                    "timestep": seg.timestep, "episode": seg.episode, "start": seg.start,
                } for sid, seg in members],
            })
        lines = []
        for r in rows:
            comp = _comparison_from_row(r[:10])
            record = dataclasses.asdict(comp)
            del record["query_id"]
            record["query"] = None if comp.query_id is None else {
                "id": comp.query_id, "created_at": r[10]
            }
            lines.append(json.dumps(record) + "\n")
        manifest = {
            "format": EXPORT_FORMAT, "version": EXPORT_VERSION, "exported_at": time.time(),
            # The database's file name only: an export is made to be shared, and the folder
            # it came from says where on someone's disk it lived.
            "source": self.path.name, "num_comparisons": len(rows),
            "num_segments": len(seg_ids),
            "config": None if config_row is None else json.loads(config_row[0]),
            "groups": group_meta,
        }

        out.mkdir(parents=True, exist_ok=True)
        # Each file is written beside its final name and renamed, so a crash mid-export
        # never leaves a half-written file under the final name.
        tmp = out / "segments.npz.partial"
        savez: Any = np.savez  # numpy's stubs reject **arrays (it could hold allow_pickle)
        with open(tmp, "wb") as fh:
            savez(fh, **arrays)
        os.replace(tmp, out / "segments.npz")
        for name, text in (
            ("comparisons.jsonl", "".join(lines)),
            ("manifest.json", json.dumps(manifest, indent=1) + "\n"),
        ):
            part = out / f"{name}.partial"
            part.write_text(text, encoding="utf-8")
            os.replace(part, out / name)
        return out

    def import_from(self, export_dir: str | os.PathLike[str]) -> ImportResult:
        """Add the contents of an :meth:`export` directory to this database.

        Segments, comparisons and the queries comparisons answered get new ids; everything
        else is kept as exported. All or nothing: one transaction. A comparison already in
        this database (same labeller, answer and time, on segments of the same content) is
        not added again, so importing an export twice, or merging overlapping ones, keeps
        one copy of each label.

        Raises:
            ExportFormatError: the directory is not a complete, consistent export.
        """
        src = Path(export_dir)
        for name in ("manifest.json", "comparisons.jsonl", "segments.npz"):
            if not (src / name).is_file():
                raise ExportFormatError(f"{src} is not an export: {name} is missing")
        try:
            manifest = json.loads((src / "manifest.json").read_text(encoding="utf-8"))
            records = [
                json.loads(line)
                for line in (src / "comparisons.jsonl").read_text(encoding="utf-8").splitlines()
                if line.strip()
            ]
        except json.JSONDecodeError as e:
            raise ExportFormatError(f"{src}: invalid JSON ({e})") from None
        if manifest.get("format") != EXPORT_FORMAT:
            raise ExportFormatError(f"{src}/manifest.json is not a {EXPORT_FORMAT} manifest")
        if manifest.get("version", 0) > EXPORT_VERSION:
            raise ExportFormatError(
                f"{src} has export version {manifest['version']}; this prefrl-nb reads up to "
                f"{EXPORT_VERSION}: upgrade prefrl-nb"
            )

        segs: dict[int, Segment] = {}
        try:
            with np.load(src / "segments.npz", allow_pickle=False) as npz:
                for g, group in enumerate(manifest["groups"]):
                    fields = {f: npz[f"g{g}/{f}"] for f in group["fields"]}
                    infos = {k: npz[f"g{g}/info/{j}"] for j, k in enumerate(group["infos"])}
                    lengths = [int(m["length"]) for m in group["segments"]]
                    ends = np.cumsum(lengths).tolist()
                    for a in (*fields.values(), *infos.values()):
                        if len(a) != (ends[-1] if ends else 0):
                            raise ValueError(
                                f"group {g} has arrays of {len(a)} steps but its segments "
                                f"add up to {ends[-1] if ends else 0}"
                            )
                    for m, end, k in zip(group["segments"], ends, lengths, strict=True):
                        rows = slice(end - k, end)
                        segs[int(m["id"])] = Segment(
                            **{f: a[rows] for f, a in fields.items()},
                            infos={key: a[rows] for key, a in infos.items()},
                            env_id=m["env_id"], timestep=m["timestep"],
                            episode=m["episode"], start=m["start"],
                        )
            comps = []
            for rec in records:
                rec = dict(rec)
                query = rec.pop("query")
                comps.append((Comparison(**rec), query))
        except (KeyError, TypeError, ValueError) as e:
            raise ExportFormatError(f"{src} is inconsistent: {type(e).__name__}: {e}") from None
        unknown = sorted(
            ({c.left_id for c, _ in comps} | {c.right_id for c, _ in comps}) - segs.keys()
        )
        if unknown:
            raise ExportFormatError(
                f"{src}: comparisons refer to segments {unknown[:10]} missing from segments.npz"
            )

        blobs = {sid: encode_segment(seg) for sid, seg in segs.items()}
        now = time.time()
        seg_map: dict[int, int] = {}
        comp_map: dict[int, int] = {}
        query_map: dict[int, int] = {}
        here: dict[int, int] = {}
        with self._write() as con:
            # One pass over what is here; segment contents only for the few that match.
            existing: dict[tuple[str, str, float], list[tuple[int, int, int]]] = {}
            for cid_, left_, right_, label_, labeller_, created_ in con.execute(
                "SELECT id, left_id, right_id, label, labeller, created_at FROM comparisons"
            ):
                existing.setdefault((labeller_, label_, created_), []).append(
                    (cid_, left_, right_))
            fresh = []
            for comp, query in comps:
                match = next((
                    cid_ for cid_, left_, right_ in existing.get(
                        (comp.labeller, comp.label, comp.created_at), [])
                    if self._blob(con, left_) == blobs[comp.left_id]
                    and self._blob(con, right_) == blobs[comp.right_id]
                ), None)
                if match is None:
                    fresh.append((comp, query))
                elif comp.id is not None:
                    here[comp.id] = int(match)
            comps = fresh
            needed = {c.left_id for c, _ in comps} | {c.right_id for c, _ in comps}
            for sid, seg in segs.items():
                if sid not in needed:
                    continue
                blob = blobs[sid]
                seg_map[sid] = cast(int, con.execute(
                    "INSERT INTO segments (env_id, timestep, episode, start, length, "
                    "created_at, checksum, data) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (seg.env_id, seg.timestep, seg.episode, seg.start, len(seg), now,
                     zlib.crc32(blob), blob),
                ).lastrowid)
            for comp, query in comps:
                left, right = seg_map[comp.left_id], seg_map[comp.right_id]
                qid = None
                if query is not None:
                    qid = con.execute(
                        "INSERT INTO queries (left_id, right_id, disagreement, timestep, "
                        "created_at) VALUES (?, ?, ?, ?, ?)",
                        (left, right, comp.disagreement, comp.timestep, query["created_at"]),
                    ).lastrowid
                    query_map[int(query["id"])] = cast(int, qid)
                new = self._insert_comparison(con, dataclasses.replace(
                    comp, left_id=left, right_id=right, query_id=qid, id=None,
                ))
                if comp.id is not None:
                    comp_map[comp.id] = cast(int, new.id)
        return ImportResult(segment_ids=seg_map, comparison_ids=comp_map, query_ids=query_map,
                            already_here=here)

    @staticmethod
    def _blob(con: sqlite3.Connection, segment_id: int) -> bytes | None:
        row = con.execute("SELECT data FROM segments WHERE id = ?", (segment_id,)).fetchone()
        return None if row is None else bytes(row[0])

    @classmethod
    def import_export(
        cls, export_dir: str | os.PathLike[str], db_path: str | os.PathLike[str]
    ) -> PreferenceDB:
        """Open (or create) the database at ``db_path`` and import an export into it.

        Returns the open database; the caller closes it.
        """
        db = cls(db_path)
        try:
            db.import_from(export_dir)
        except BaseException:
            db.close()
            raise
        return db
