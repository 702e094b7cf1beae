"""The preference database: one SQLite file per session, or one session on a PostgreSQL server.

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
  version raises a :class:`~prefrl_nb.data.errors.DatabaseError` subclass that says
  what is wrong.
* **Readers never wait for writers.** The labelling UI writes answers while the reward
  fitter reads the whole training set; WAL gives each reader a consistent snapshot.

:class:`PreferenceDB` is the interface: its methods check their arguments, keep the cache
of decoded segments and open the transactions (a write is always one); the statements they
run are in the modules of their tables. The parts of the database each have their module:

* the segment blob in :mod:`prefrl_nb.data.codec`, the cache of decoded segments in
  :mod:`prefrl_nb.data.cache`;
* the tables and the checks of an existing file in :mod:`prefrl_nb.data.schema`;
* segments as rows (written, read back, checked) in :mod:`prefrl_nb.data.segment_rows`,
  the queries and which of them are pending in :mod:`prefrl_nb.data.queries`, answers
  (recorded once, undone, read as training data) in :mod:`prefrl_nb.data.answers`, the run
  configuration, metadata and checkpoint records in :mod:`prefrl_nb.data.run_records`;
* the writer and the pool of readers in :mod:`prefrl_nb.data.connections`, the PostgreSQL
  engine (a URL where a path goes: several labellers on one session) in
  :mod:`prefrl_nb.data.postgres`, handing pairs out to them in :mod:`prefrl_nb.data.handout`;
* export and import in :mod:`prefrl_nb.data.transfer` (as one Parquet file in
  :mod:`prefrl_nb.data.parquet`), the errors in :mod:`prefrl_nb.data.errors`.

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

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from prefrl_nb.data.answers import (
    _answer_query,
    _count_comparisons,
    _delete_comparison,
    _select_comparison,
    _select_comparisons,
    _training_labellers,
)
from prefrl_nb.data.cache import SegmentCache
from prefrl_nb.data.connections import Connections
from prefrl_nb.data.errors import NotFoundError
from prefrl_nb.data.parquet import export_parquet, import_parquet
from prefrl_nb.data.postgres import PgConnections, is_url
from prefrl_nb.data.queries import (
    _count_queries,
    _insert_queries,
    _notify_new_pairs,
    _pending_queries,
    _select_query,
)
from prefrl_nb.data.run_records import (
    _get_config,
    _get_meta,
    _insert_checkpoint,
    _put_config,
    _put_meta,
    _select_checkpoints,
)
from prefrl_nb.data.schema import (
    _index,
    _insert_comparison,
    _meta_text,
    _opt_float,
    _to_json,
)
from prefrl_nb.data.segment_rows import (
    _count_segments,
    _decode_row,
    _insert_segments,
    _require_segments,
    _segment_rows,
    _select_segments,
)
from prefrl_nb.data.segments import Comparison, Label, Query, Segment, check_labeller, label_to_mu
from prefrl_nb.data.transfer import ImportResult, export_db, import_into


class PreferenceDB:
    """Segments, queries and answers of one session, in one SQLite file.

    Safe to share between threads. Writes go through a single connection behind a lock:
    SQLite allows one writer at a time anyway, and a Python lock hands over in
    microseconds where competing connections would back off on the file lock for
    milliseconds. Reads use a small pool of separate connections, so a reward fit reading
    thousands of segments never delays an answer being recorded, and each read sees a
    consistent snapshot (WAL mode).

    On a PostgreSQL server (``path`` a URL, :mod:`prefrl_nb.data.postgres`) the same
    tables live in the session's schema and every connection comes from a pool: the
    server, not a lock here, keeps writers apart, so several processes on several machines
    (the runner, labellers who joined) share the session.

    Args:
        path: The database file, created (with its parent directories) if missing; or a
            session on a PostgreSQL server, ``postgresql://…/dbname?session=NAME``, created
            if missing unless ``create`` is false.
        cache_bytes: Memory budget of the cache of decoded segments (0 disables it). A
            reward fit that reads more segments than fit re-decodes them.
        verify: Run SQLite's quick integrity check when opening an existing file (reads
            the whole file once). The server checks its own pages.
        create: On a server, create the session if it does not exist (a file is always
            created).

    Raises:
        NotADatabaseError: the file (or the schema) is not a preference database.
        SchemaTooNewError: the file was written by a newer prefrl-nb.
        SchemaTooOldError: a labeller's role opened a session on a server made by an
            older prefrl-nb, which its runner upgrades when it opens it.
        CorruptDatabaseError: the file is damaged.
        DatabaseError: the server cannot be reached or refuses the login, or holds no
            such session (``create=False``).
    """

    def __init__(
        self, path: str | os.PathLike[str], *, cache_bytes: int = 256 * 2**20,
        verify: bool = True, create: bool = True,
    ) -> None:
        self._cache = SegmentCache(cache_bytes)
        self._connections: Connections | PgConnections
        if is_url(path):
            pg = PgConnections(str(path), create=create)
            self._connections = pg
            self.path: Path | None = None
            """The database file; None for a session on a server."""
            self.source = pg.url
            """What the database was opened with (a path, or a URL with its password)."""
            self.location = pg.shown
            """Where it is, for messages: the path, or the URL without its password."""
            self.name = pg.session
            """The file's name, or the session's name on a server."""
        else:
            self.path = Path(path)
            self.source = self.location = str(self.path)
            self.name = self.path.name
            self._connections = Connections(self.path, verify=verify)

    @property
    def engine(self) -> str:
        """``"sqlite"`` or ``"postgresql"``."""
        return "postgresql" if isinstance(self._connections, PgConnections) else "sqlite"

    # -- lifecycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Close every connection. Idempotent; later calls to other methods raise."""
        self._connections.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._connections.closed

    def __enter__(self) -> PreferenceDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PreferenceDB({self.location!r}{', closed' if self._connections.closed else ''})"

    # -- segments -------------------------------------------------------------------------

    def add_segment(self, seg: Segment) -> int:
        """Store one segment; returns its id."""
        return self.add_segments([seg])[0]

    def add_segments(self, segs: Sequence[Segment]) -> list[int]:
        """Store segments in one transaction; returns their ids in order."""
        rows = _segment_rows(segs)  # encoded before taking the write lock
        with self._connections.write() as con:
            ids = _insert_segments(con, rows)
        self._cache.put_many(zip(ids, segs, strict=True))
        return ids

    def add_pairs(
        self, pairs: Sequence[tuple[Segment, Segment, float | None, int]],
        meta: Mapping[str, Any] | None = None, *, second_opinions: Sequence[bool] = (),
    ) -> list[Query]:
        """Store each pair's two segments and its query, ``(left, right, disagreement,
        timestep)``, and the ``meta`` values, all in one transaction: the chosen pairs and
        the state of what chose them (e.g. its random generator) are saved together or
        not at all. Returns the queries in order.

        Args:
            second_opinions: For each pair, whether to ask it twice: a second query on the
                same two segments, returned right after the first (``Config.overlap``; on
                a shared session two labellers answer them)."""
        segs = [seg for left, right, _, _ in pairs for seg in (left, right)]
        rows = _segment_rows(segs)
        texts = {key: _meta_text(key, value) for key, value in (meta or {}).items()}
        now = time.time()
        with self._connections.write() as con:
            ids = _insert_segments(con, rows)
            twice = list(second_opinions) + [False] * (len(pairs) - len(second_opinions))
            queries = _insert_queries(con, [
                row
                for i, (_, _, dis, ts) in enumerate(pairs)
                for row in [(ids[2 * i], ids[2 * i + 1], _opt_float(dis, "disagreement"),
                             _index(ts, "timestep"), now)] * (2 if twice[i] else 1)
            ])
            for key, text in texts.items():
                _put_meta(con, key, text)
            _notify_new_pairs(con, self._connections, queries)
        self._cache.put_many(zip(ids, segs, strict=True))
        return queries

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
            with self._connections.read() as con:
                rows = _select_segments(con, missing)
            decoded = [(row[0], _decode_row(row, self.location)) for row in rows]
            found.update(decoded)
            self._cache.put_many(decoded, protect=found.keys())
            absent = [i for i in missing if i not in found]
            if absent:
                raise NotFoundError(
                    f"no segment with id {', '.join(map(str, absent[:10]))}"
                    f"{' …' if len(absent) > 10 else ''} in {self.location}"
                )
        return [found[i] for i in wanted]

    def num_segments(self) -> int:
        with self._connections.read() as con:
            return _count_segments(con)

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
        with self._connections.write() as con:
            if rows:
                _require_segments(con, [r[0] for r in rows] + [r[1] for r in rows],
                                  self.location)
            queries = _insert_queries(con, rows)
            _notify_new_pairs(con, self._connections, queries)
            return queries

    def get_query(self, query_id: int) -> Query:
        qid = _index(query_id, "query id")
        with self._connections.read() as con:
            query = _select_query(con, qid)
        if query is None:
            raise NotFoundError(f"no query with id {qid} in {self.location}")
        return query

    def pending_queries(self) -> list[Query]:
        """Queries without an answer yet, oldest first."""
        with self._connections.read() as con:
            return _pending_queries(con, self.engine)

    def num_queries(self, *, pending_only: bool = False) -> int:
        with self._connections.read() as con:
            return _count_queries(con, self.engine, pending_only=pending_only)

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
        with self._connections.write() as con:
            return _answer_query(con, qid, label, labeller, rt, now, engine=self.engine,
                                 location=self.location)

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
        with self._connections.write() as con:
            if comps:
                _require_segments(
                    con, [c.left_id for c in comps] + [c.right_id for c in comps], self.location
                )
            return [_insert_comparison(con, c) for c in comps]

    def get_comparison(self, comparison_id: int) -> Comparison:
        cid = _index(comparison_id, "comparison id")
        with self._connections.read() as con:
            comp = _select_comparison(con, cid)
        if comp is None:
            raise NotFoundError(f"no comparison with id {cid} in {self.location}")
        return comp

    def undo(self, comparison_id: int) -> Query | None:
        """Delete exactly this comparison; returns its query, pending again, if it had one.

        Raises:
            NotFoundError: no such comparison (already undone?).
        """
        cid = _index(comparison_id, "comparison id")
        with self._connections.write() as con:
            qid = _delete_comparison(con, cid, engine=self.engine, location=self.location)
            if qid is None:
                return None
            return _select_query(con, qid)

    def comparisons(self, *, include_cant_tell: bool = True) -> list[Comparison]:
        """All comparisons ordered by id."""
        with self._connections.read() as con:
            return _select_comparisons(con, include_cant_tell=include_cant_tell)

    def num_comparisons(
        self, *, trainable_only: bool = False, labeller: str | None = None,
    ) -> int:
        """Number of comparisons; ``trainable_only``: leave out "can't tell" answers;
        ``labeller``: only this labeller's."""
        who = None if labeller is None else check_labeller(labeller)
        with self._connections.read() as con:
            return _count_comparisons(con, trainable_only=trainable_only, labeller=who)

    def training_ids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The training data as ids: left ids (P,) int64, right ids (P,) int64, μ (P,) float64.

        "Can't tell" answers are left out; ``equal`` gives μ = 0.5. Ordered by comparison id.
        """
        left, right, mu, _ = self.training_labellers()
        return left, right, mu

    def training_labellers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """:meth:`training_ids` and who gave each answer, read in one query: left ids,
        right ids, μ (all ``(P,)``) and the labeller ids, in the same order."""
        with self._connections.read() as con:
            return _training_labellers(con)

    def training_set(self) -> tuple[list[Segment], list[Segment], np.ndarray]:
        """Left segments, right segments and μ (P,) float64 of every trainable comparison."""
        left, right, mu = self.training_ids()
        segs = self.get_segments(np.concatenate([left, right]).tolist())
        return segs[: len(left)], segs[len(left) :], mu

    def training_set_with_labellers(
        self,
    ) -> tuple[list[Segment], list[Segment], np.ndarray, list[str]]:
        """:meth:`training_set` and who gave each answer (P labeller ids), read in one
        query: what a fit with ``labeller_reliability`` takes, even while answers arrive."""
        left, right, mu, who = self.training_labellers()
        segs = self.get_segments(np.concatenate([left, right]).tolist())
        return segs[: len(left)], segs[len(left) :], mu, who

    # -- config, meta, checkpoints -------------------------------------------------------

    def set_config(self, config: Mapping[str, Any]) -> None:
        """Store the run configuration (JSON), replacing any earlier one."""
        if not isinstance(config, Mapping):
            raise TypeError(
                f"config must be a mapping, got {type(config).__name__}; "
                "for a dataclass pass dataclasses.asdict(config)"
            )
        value = _to_json(dict(config), "config")
        with self._connections.write() as con:
            _put_config(con, value)

    def get_config(self) -> dict[str, Any] | None:
        """The stored run configuration, or ``None`` if none was set."""
        with self._connections.read() as con:
            return _get_config(con)

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON value under ``key`` (counters, UI state)."""
        text = _meta_text(key, value)
        with self._connections.write() as con:
            _put_meta(con, key, text)

    def get_meta(self, key: str, default: Any = None) -> Any:
        with self._connections.read() as con:
            return _get_meta(con, key, default)

    def add_checkpoint(
        self, kind: str, path: str, timestep: int, extra: Mapping[str, Any] | None = None
    ) -> int:
        """Record that a checkpoint (``kind`` e.g. ``"policy"``, ``"reward"``) was saved."""
        row = (str(kind), os.fspath(path), _index(timestep, "timestep"), time.time(),
               _to_json(dict(extra or {}), "checkpoint extra"))
        with self._connections.write() as con:
            return _insert_checkpoint(con, row)

    def checkpoints(self, kind: str | None = None) -> list[dict[str, Any]]:
        """Checkpoint records, oldest first, optionally of one kind."""
        with self._connections.read() as con:
            return _select_checkpoints(con, kind)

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
        return export_db(self, out_dir)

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
        return import_into(self, export_dir)

    def export_parquet(self, path: str | os.PathLike[str]) -> Path:
        """Write every comparison, with both its segments, to one Parquet file.

        One row per comparison: the answer (``label``, ``mu``), ``labeller``, times, query
        id, and each segment's arrays as list columns (``left_obs``, ``right_actions``, …);
        the run config is in the file's metadata. The layout is ``docs/labels_format.md``;
        pandas, Hugging Face ``datasets`` and imitation (through
        :func:`prefrl_nb.data.labels_format.to_preference_dataset`) read it. Pending
        queries are not exported. Needs pyarrow (``pip install 'prefrl-nb[parquet]'``).

        Returns:
            ``path`` as a :class:`Path`.
        """
        return export_parquet(self, path)

    def import_parquet(self, path: str | os.PathLike[str]) -> ImportResult:
        """Add the comparisons of an :meth:`export_parquet` file to this database, as
        :meth:`import_from` adds an export's: new ids, one transaction, and comparisons
        already here not added again.

        Raises:
            ExportFormatError: the file is not a labels file, is of a newer version, or is
                inconsistent.
        """
        return import_parquet(self, path)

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
