"""Export and import: a session's labels as a portable directory, and back into a database.

An export holds every comparison and the segments it uses, readable with numpy and a JSON
parser alone (the layout: :meth:`prefrl_nb.data.store.PreferenceDB.export`). Importing one
gives its rows new ids and skips comparisons that are already there, so exports can be
merged. :class:`~prefrl_nb.data.store.PreferenceDB` offers both as methods, ``export`` and
``import_from``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from prefrl_nb.data.codec import _INFO_PREFIX, _named_arrays, encode_segment
from prefrl_nb.data.errors import ExportFormatError
from prefrl_nb.data.schema import _COMPARISON_COLUMNS, _comparison_from_row, _insert_comparison
from prefrl_nb.data.segments import Comparison, Segment

if TYPE_CHECKING:
    from prefrl_nb.data.connections import Connection
    from prefrl_nb.data.store import PreferenceDB

EXPORT_FORMAT = "prefrl-nb-preferences"
EXPORT_VERSION = 1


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


@dataclasses.dataclass(frozen=True)
class Exported:
    """What an export holds, whatever its file format: the answers, the segments they
    use and the run config. Also what an import adds (:func:`add_exported`)."""

    comparisons: list[tuple[Comparison, float | None]]
    """Each comparison (with its ids as exported) and the time its query was made, or
    ``None`` where it answered no query; ordered by id."""
    segments: dict[int, Segment]
    """The segments the comparisons use, by exported id, in id order."""
    config: dict[str, Any] | None
    """The run configuration, or ``None`` where none was stored."""


def snapshot(db: PreferenceDB) -> Exported:
    """Every comparison of ``db`` and the segments it uses, read from one snapshot.

    Pending queries, and the segments only they use, are left out."""
    with db._connections.read(snapshot=True) as con:
        rows = con.execute(
            f"SELECT {', '.join('c.' + c for c in _COMPARISON_COLUMNS.split(', '))}, "
            "q.created_at FROM comparisons c LEFT JOIN queries q ON q.id = c.query_id "
            "ORDER BY c.id"
        ).fetchall()
        config_row = con.execute("SELECT value FROM config WHERE id = 1").fetchone()
    seg_ids = sorted({r[2] for r in rows} | {r[3] for r in rows})
    return Exported(
        comparisons=[(_comparison_from_row(r[:10]), r[10]) for r in rows],
        segments=dict(zip(seg_ids, db.get_segments(seg_ids), strict=True)),
        config=None if config_row is None else json.loads(config_row[0]),
    )


def export_db(db: PreferenceDB, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``db``'s comparisons and their segments to ``out_dir``: see
    :meth:`PreferenceDB.export <prefrl_nb.data.store.PreferenceDB.export>`."""
    out = Path(out_dir)
    exported = snapshot(db)
    seg_ids, segs = list(exported.segments), list(exported.segments.values())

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
    for comp, query_created_at in exported.comparisons:
        record = dataclasses.asdict(comp)
        del record["query_id"]
        record["query"] = None if comp.query_id is None else {
            "id": comp.query_id, "created_at": query_created_at
        }
        lines.append(json.dumps(record) + "\n")
    manifest = {
        "format": EXPORT_FORMAT, "version": EXPORT_VERSION, "exported_at": time.time(),
        # The database's file name only: an export is made to be shared, and the folder
        # it came from says where on someone's disk it lived.
        "source": db.name, "num_comparisons": len(lines),
        "num_segments": len(seg_ids),
        "config": exported.config,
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


def import_into(db: PreferenceDB, export_dir: str | os.PathLike[str]) -> ImportResult:
    """Add an export's contents to ``db``: see
    :meth:`PreferenceDB.import_from <prefrl_nb.data.store.PreferenceDB.import_from>`."""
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
            comp = Comparison(**rec)
            if query is not None:
                comp = dataclasses.replace(comp, query_id=int(query["id"]))
            comps.append((comp, None if query is None else float(query["created_at"])))
    except (KeyError, TypeError, ValueError) as e:
        raise ExportFormatError(f"{src} is inconsistent: {type(e).__name__}: {e}") from None
    return add_exported(db, Exported(comps, segs, manifest.get("config")),
                        f"{src}: comparisons refer to segments {{}} missing from segments.npz")


def add_exported(db: PreferenceDB, exported: Exported, missing: str) -> ImportResult:
    """Add ``exported`` to ``db`` in one transaction, with new ids, leaving out the
    comparisons already here (same labeller, answer and time, on segments of the same
    content). The config is not imported.

    Args:
        db: The database to add to.
        exported: What an export file held, its ids as exported.
        missing: The error message, with ``{}`` for the ids, for comparisons that refer to
            segments ``exported`` lacks.

    Raises:
        ExportFormatError: a comparison refers to a segment that is missing.
    """
    comps, segs = exported.comparisons, exported.segments
    unknown = sorted(
        ({c.left_id for c, _ in comps} | {c.right_id for c, _ in comps}) - segs.keys()
    )
    if unknown:
        raise ExportFormatError(missing.format(unknown[:10]))

    blobs = {sid: encode_segment(seg) for sid, seg in segs.items()}
    now = time.time()
    seg_map: dict[int, int] = {}
    comp_map: dict[int, int] = {}
    query_map: dict[int, int] = {}
    here: dict[int, int] = {}
    with db._connections.write() as con:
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
                if _blob(con, left_) == blobs[comp.left_id]
                and _blob(con, right_) == blobs[comp.right_id]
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
            if comp.query_id is not None:
                qid = con.execute(
                    "INSERT INTO queries (left_id, right_id, disagreement, timestep, "
                    "created_at) VALUES (?, ?, ?, ?, ?)",
                    (left, right, comp.disagreement, comp.timestep, query),
                ).lastrowid
                query_map[comp.query_id] = cast(int, qid)
            new = _insert_comparison(con, dataclasses.replace(
                comp, left_id=left, right_id=right, query_id=qid, id=None,
            ))
            if comp.id is not None:
                comp_map[comp.id] = cast(int, new.id)
    return ImportResult(segment_ids=seg_map, comparison_ids=comp_map, query_ids=query_map,
                        already_here=here)


def _blob(con: Connection, segment_id: int) -> bytes | None:
    row = con.execute("SELECT data FROM segments WHERE id = ?", (segment_id,)).fetchone()
    return None if row is None else bytes(row[0])
