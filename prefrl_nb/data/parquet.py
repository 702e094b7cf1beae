"""A session's labels as one Parquet file, for pandas, Hugging Face datasets and imitation,
and back into a database.

One row per comparison: the answer, who gave it and when, and both segments' arrays
(layout: ``docs/labels_format.md``, read by :mod:`prefrl_nb.data.labels_format`, which
needs numpy and pyarrow alone). Importing gives the rows new ids and skips comparisons
already in the database, as importing a portable export does
(:mod:`prefrl_nb.data.transfer`, whose code does both). :class:`PreferenceDB
<prefrl_nb.data.store.PreferenceDB>` offers both as methods, ``export_parquet`` and
``import_parquet``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from prefrl_nb.data.codec import encode_segment
from prefrl_nb.data.errors import ExportFormatError
from prefrl_nb.data.segments import Comparison, Label, Segment
from prefrl_nb.data.transfer import Exported, ImportResult, add_exported, snapshot

if TYPE_CHECKING:
    import pyarrow as pa

    from prefrl_nb.data.store import PreferenceDB


def _labels_format() -> Any:
    # pyarrow is optional: importing this module first gives the error that says which
    # extra brings it, before any ``import pyarrow`` here can fail with a plainer one.
    from prefrl_nb.data import labels_format

    return labels_format


def labels_table(exported: Exported, source: str = "") -> pa.Table:
    """``exported`` as a labels table, one row per comparison, with the file's metadata:
    format, version, config, ``source`` (a name for where it came from), time of export.

    Raises:
        ValueError: segments of one side differ in the dtype or step shape of a field
            (a column holds one of each).
    """
    lf = _labels_format()
    import pyarrow as pa

    comps = exported.comparisons
    records = [(c.id, c.label, c.mu, c.labeller, c.created_at, c.response_time,
                c.disagreement, c.timestep, c.query_id, query_created_at)
               for c, query_created_at in comps]
    columns: dict[str, pa.Array] = {
        name: pa.array([r[j] for r in records], kind)
        for j, (name, kind) in enumerate(lf.COMPARISON_COLUMNS.items())
    }
    for side in lf.SIDES:
        ids = [c.left_id if side == "left" else c.right_id for c, _ in comps]
        segs = [exported.segments[i] for i in ids]
        for name, kind in lf.SEGMENT_COLUMNS.items():
            values = ids if name == "segment_id" else [getattr(s, name) for s in segs]
            columns[f"{side}_{name}"] = pa.array(values, kind)
        for name in lf.ARRAYS:
            arrays = [getattr(s, name) for s in segs]
            if any(a is not None for a in arrays):
                columns[f"{side}_{name}"] = lf.steps_column(arrays, f"{side}_{name}")
        # In the segments' own order (the first segment's first): decoded back, a
        # segment's infos keep it, and so its blob is the one stored.
        for key in dict.fromkeys(key for s in segs for key in s.infos):
            name = f"{side}_{lf.INFO}{key}"
            columns[name] = lf.steps_column([s.infos.get(key) for s in segs], name)
    metadata = {
        lf.META_FORMAT: lf.FORMAT, lf.META_VERSION: str(lf.VERSION),
        lf.META_CONFIG: json.dumps(exported.config), lf.META_SOURCE: source,
        lf.META_EXPORTED_AT: repr(time.time()),
    }
    return pa.table(columns, metadata=metadata)


def export_parquet(db: PreferenceDB, path: str | os.PathLike[str]) -> Path:
    """Write ``db``'s comparisons to a labels file: see :meth:`PreferenceDB.export_parquet
    <prefrl_nb.data.store.PreferenceDB.export_parquet>`."""
    _labels_format()
    import pyarrow.parquet as pq

    out = Path(path)
    # The database's file name only: the file is made to be shared.
    table = labels_table(snapshot(db), source=db.name)
    out.parent.mkdir(parents=True, exist_ok=True)
    part = out.with_name(out.name + ".partial")  # never a half-written file at ``path``
    pq.write_table(table, part)
    os.replace(part, out)
    return out


def exported_from_table(table: pa.Table, source: str = "the labels file") -> Exported:
    """What a labels table holds, its ids as exported (``source`` names it in errors).

    Raises:
        ExportFormatError: a row is inconsistent (an unknown label or a μ that is not the
            label's, a segment without observations, one segment id with two contents).
    """
    lf = _labels_format()
    segs: dict[int, Segment] = {}
    blobs: dict[int, bytes] = {}
    try:
        for side in lf.SIDES:
            meta = table.select([f"{side}_{n}" for n in lf.SEGMENT_COLUMNS]).to_pylist()
            arrays = lf.side_arrays(table, side)
            for i, m in enumerate(meta):
                seg = Segment(
                    **{name: a[i] for name, a in arrays.items() if not name.startswith(lf.INFO)},
                    infos={name[len(lf.INFO):]: a[i] for name, a in arrays.items()
                           if name.startswith(lf.INFO) and a[i] is not None},
                    env_id=m[f"{side}_env_id"], timestep=m[f"{side}_timestep"],
                    episode=m[f"{side}_episode"], start=m[f"{side}_start"],
                )
                sid, blob = m[f"{side}_segment_id"], encode_segment(seg)
                if blobs.setdefault(sid, blob) != blob:
                    raise ValueError(f"segment {sid} appears with two different contents")
                segs.setdefault(sid, seg)
        rows = table.select([*lf.COMPARISON_COLUMNS, "left_segment_id",
                             "right_segment_id"]).to_pylist()
        lf.checked_mu([r["label"] for r in rows], [r["mu"] for r in rows])
        comps = []
        for r in rows:
            if (r["query_id"] is None) != (r["query_created_at"] is None):
                raise ValueError(f"comparison {r['comparison_id']} has one of query_id and "
                                 "query_created_at without the other")
            comps.append((Comparison(
                left_id=r["left_segment_id"], right_id=r["right_segment_id"],
                label=cast(Label, r["label"]), labeller=r["labeller"],
                created_at=r["created_at"], response_time=r["response_time"],
                disagreement=r["disagreement"], timestep=r["timestep"],
                query_id=r["query_id"], id=r["comparison_id"],
            ), r["query_created_at"]))
    except (KeyError, TypeError, ValueError) as e:  # LabelsFormatError is a ValueError
        raise ExportFormatError(
            f"{source} is inconsistent: {type(e).__name__}: {e}") from None
    return Exported(comps, dict(sorted(segs.items())), lf.labels_config(table))


def import_parquet(db: PreferenceDB, path: str | os.PathLike[str]) -> ImportResult:
    """Add a labels file's comparisons to ``db``: see :meth:`PreferenceDB.import_parquet
    <prefrl_nb.data.store.PreferenceDB.import_parquet>`."""
    lf = _labels_format()
    try:
        table = lf.read_labels(path)
    except lf.LabelsFormatError as e:
        raise ExportFormatError(str(e)) from None
    return add_exported(db, exported_from_table(table, os.fspath(path)),
                        f"{os.fspath(path)}: comparisons refer to segments {{}} it lacks")

