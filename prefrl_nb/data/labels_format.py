"""The labels file: a session's comparisons as one Parquet table, read with pyarrow and
numpy alone, and the imitation library's ``PreferenceDataset`` made from it.

One row per comparison holds the answer and both segments' arrays; the layout (columns,
types, shapes, metadata keys, version) is described in ``docs/labels_format.md``.
:mod:`prefrl_nb.data.parquet` writes such a file from a database and imports one back.

This module imports nothing else of prefrl-nb, only numpy and pyarrow (and imitation,
inside :func:`to_preference_dataset`), so a project that uses imitation, whose pinned
versions of gymnasium and Stable-Baselines3 cannot live beside prefrl-nb's, reads labels
with ``pip install --no-deps prefrl-nb`` or with a copy of this one file:

    >>> from prefrl_nb.data.labels_format import to_preference_dataset  # doctest: +SKIP
    >>> dataset = to_preference_dataset("labels.parquet")  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

try:
    import pyarrow as pa
    import pyarrow.parquet as pq
except ImportError as e:  # an optional dependency: say which extra brings it
    raise ImportError(
        "labels as Parquet need pyarrow: pip install 'prefrl-nb[parquet]' "
        "(or pip install pyarrow)"
    ) from e

if TYPE_CHECKING:
    from imitation.algorithms.preference_comparisons import PreferenceDataset
    from imitation.data.types import Trajectory

FORMAT = "prefrl-nb-labels"
"""The value of the file's ``prefrl_nb.format`` metadata key."""
VERSION = 1
"""The layout's version; a reader refuses files of a newer one."""
META_FORMAT, META_VERSION, META_CONFIG, META_SOURCE, META_EXPORTED_AT = (
    b"prefrl_nb.format", b"prefrl_nb.version", b"prefrl_nb.config", b"prefrl_nb.source",
    b"prefrl_nb.exported_at",
)
"""Keys of the file-level (schema) metadata; values are UTF-8 text, the config JSON."""

SIDES = ("left", "right")
ARRAYS = ("obs", "actions", "next_obs", "true_rewards", "qpos", "qvel", "state", "failed")
"""A segment's array fields; a column ``{side}_{field}`` exists where any segment has it."""
REQUIRED_ARRAYS = ("obs", "actions", "next_obs")
INFO = "info_"
"""Columns ``{side}_info_{key}`` hold the segment's ``info`` entry ``key``."""

COMPARISON_COLUMNS: dict[str, pa.DataType] = {
    "comparison_id": pa.int64(), "label": pa.string(), "mu": pa.float64(),
    "labeller": pa.string(), "created_at": pa.float64(), "response_time": pa.float64(),
    "disagreement": pa.float64(), "timestep": pa.int64(), "query_id": pa.int64(),
    "query_created_at": pa.float64(),
}
"""The answer's columns, in order, and their types."""
SEGMENT_COLUMNS: dict[str, pa.DataType] = {
    "segment_id": pa.int64(), "env_id": pa.string(), "timestep": pa.int64(),
    "episode": pa.int64(), "start": pa.int64(),
}
"""Each side's scalar columns, ``{side}_{name}``, and their types."""
MU = {"left": 1.0, "right": 0.0, "equal": 0.5, "cant_tell": None}
"""μ = P[left ≻ right] of each answer ("can't tell" has none)."""


class LabelsFormatError(ValueError):
    """A file is not a labels file, is of a newer version, or is inconsistent."""


# --------------------------------------------------------------------------- arrays
def steps_column(arrays: Sequence[np.ndarray | None], name: str) -> pa.Array:
    """One array per row, each of shape ``(k_i,) + step_shape``, as a column of type
    ``list<fixed_size_list<…>>``: a list of steps, each nested to the step's shape.
    ``None`` is a null entry.

    Raises:
        ValueError: the arrays differ in dtype or step shape (a column holds one of
            each), or have a dtype Arrow lacks (complex).
    """
    present = [a for a in arrays if a is not None]
    if not present:
        raise ValueError(f"column {name!r} has no arrays")
    shape, dtype = present[0].shape[1:], present[0].dtype
    for a in present:
        if a.shape[1:] != shape or a.dtype != dtype:
            raise ValueError(
                f"column {name!r} holds steps of {dtype} {shape} and of {a.dtype} "
                f"{a.shape[1:]}; a labels file holds one dtype and step shape per column, "
                "so export the segments of each environment to a file of their own"
            )
    if dtype.kind == "c":
        raise ValueError(f"column {name!r} is complex ({dtype}): Arrow has no complex type")
    flat = np.concatenate([a.reshape(-1) for a in present]).astype(
        dtype.newbyteorder("="), copy=False)
    values: pa.Array = pa.array(flat)
    for size in reversed(shape):
        values = pa.FixedSizeListArray.from_arrays(values, size)
    offsets = np.cumsum([0] + [0 if a is None else len(a) for a in arrays], dtype=np.int32)
    return pa.ListArray.from_arrays(
        pa.array(offsets), values, mask=pa.array([a is None for a in arrays])
    )


def column_steps(column: pa.Array | pa.ChunkedArray) -> list[np.ndarray | None]:
    """Inverse of :func:`steps_column`: each row's array, shape ``(k_i,) + step_shape``
    (read-only views where Arrow's buffers allow), or ``None`` for a null entry.

    Raises:
        LabelsFormatError: the column is not a list of (nested fixed-size lists of)
            numbers or bools without nulls inside.
    """
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if not pa.types.is_list(arr.type):
        raise LabelsFormatError(f"an array column has type {arr.type}, not a list of steps")
    shape: list[int] = []
    kind = arr.type.value_type
    while pa.types.is_fixed_size_list(kind):
        shape.append(kind.list_size)
        kind = kind.value_type
    if not (pa.types.is_integer(kind) or pa.types.is_floating(kind)
            or pa.types.is_boolean(kind)):
        raise LabelsFormatError(f"an array column holds {kind}, not numbers")
    values = arr.values  # the whole child: the offsets index it
    for _ in shape:
        values = values.flatten()
    if values.null_count:
        raise LabelsFormatError(f"an array column of type {arr.type} has nulls inside")
    steps = values.to_numpy(zero_copy_only=False).reshape(-1, *shape)
    offsets = arr.offsets.to_numpy()
    valid = arr.is_valid().to_numpy(zero_copy_only=False)
    return [steps[offsets[i] : offsets[i + 1]] if valid[i] else None for i in range(len(arr))]


# --------------------------------------------------------------------------- the file
def read_labels(path: str | os.PathLike[str]) -> pa.Table:
    """The labels file at ``path`` as a table, its format and version checked.

    Raises:
        FileNotFoundError: there is no such file.
        LabelsFormatError: the file is not Parquet, not a labels file, of a newer version,
            or lacks a column every labels file has.
    """
    try:
        table = pq.read_table(path)
    except pa.ArrowInvalid as e:
        raise LabelsFormatError(f"{os.fspath(path)} is not a Parquet file ({e})") from None
    meta = table.schema.metadata or {}
    if meta.get(META_FORMAT) != FORMAT.encode():
        raise LabelsFormatError(
            f"{os.fspath(path)} is a Parquet file but not a prefrl-nb labels file (its "
            f"metadata key {META_FORMAT.decode()!r} is not {FORMAT!r})"
        )
    try:
        version = int(meta.get(META_VERSION, b""))
    except ValueError:
        raise LabelsFormatError(f"{os.fspath(path)} has no labels format version") from None
    if version > VERSION:
        raise LabelsFormatError(
            f"{os.fspath(path)} has labels format version {version}; this reader reads up "
            f"to {VERSION}: upgrade prefrl-nb (or take a newer copy of labels_format.py)"
        )
    wanted = [*COMPARISON_COLUMNS, *(f"{side}_{name}" for side in SIDES
                                     for name in (*SEGMENT_COLUMNS, *REQUIRED_ARRAYS))]
    missing = [c for c in wanted if c not in table.column_names]
    # A file without rows has no array columns: no segment gave them a type.
    if missing and (table.num_rows or set(missing) - {
            f"{side}_{name}" for side in SIDES for name in REQUIRED_ARRAYS}):
        raise LabelsFormatError(f"{os.fspath(path)} lacks the columns {missing}")
    return table


def labels_config(table: pa.Table) -> dict[str, Any] | None:
    """The session's config stored in the file's metadata, or ``None`` where it had none."""
    text = (table.schema.metadata or {}).get(META_CONFIG, b"null")
    config = json.loads(text)
    if config is not None and not isinstance(config, dict):
        raise LabelsFormatError(f"the file's config is a {type(config).__name__}, not a dict")
    return config


def side_arrays(table: pa.Table, side: str) -> dict[str, list[np.ndarray | None]]:
    """Each array column of one side (``"left"``/``"right"``), by field name (``obs``,
    ``info_x_velocity``, …), as one array or ``None`` per row."""
    prefix = f"{side}_"
    names = [c[len(prefix):] for c in table.column_names if c.startswith(prefix)
             and (c[len(prefix):] in ARRAYS or c[len(prefix):].startswith(INFO))]
    return {name: column_steps(table.column(prefix + name)) for name in names}


def checked_mu(labels: Sequence[str], mu: Sequence[float | None]) -> None:
    """Check that every label is one of :data:`MU` and that its μ agrees with it.

    Raises:
        LabelsFormatError: an unknown label, or a μ that is not the label's.
    """
    for i, (label, m) in enumerate(zip(labels, mu, strict=True)):
        if label not in MU:
            raise LabelsFormatError(f"row {i} has the unknown label {label!r}")
        if m != MU[label]:
            raise LabelsFormatError(f"row {i} is {label!r} but has mu {m} ({MU[label]} "
                                    "is that label's)")


# --------------------------------------------------------------------------- imitation
def to_preference_dataset(
    path: str | os.PathLike[str], *, max_size: int | None = None
) -> PreferenceDataset:
    """The labels file at ``path`` as imitation's ``PreferenceDataset``.

    Each answered pair is one pair of fragments (left first) and its preference, the
    probability that the first fragment is preferred: 1.0 for ``left``, 0.0 for
    ``right``, 0.5 for ``equal``. "Can't tell" answers are left out: imitation has no
    such label and its loss could not use one.

    A fragment of k steps holds k + 1 observations: a segment's k observations and the
    observation after its last step, its ``next_obs[-1]``. Every segment holds that
    (``next_obs`` is a required field), so nothing is invented; where the episode ended on
    that step it is whatever the environment returned there. ``terminal`` is ``False``: a
    segment does not record whether its episode ended on its last step. ``infos`` are the
    segment's numeric info entries, one dict a step (``None`` where it has none). Fragments
    are ``TrajectoryWithRew`` with the true rewards where every segment in the file has
    them, and plain ``Trajectory`` otherwise (imitation then reports no ground-truth loss).

    Args:
        path: A labels file written by ``PreferenceDB.export_parquet``.
        max_size: The dataset's ``max_size`` (``None``: unbounded).

    Raises:
        LabelsFormatError: as :func:`read_labels`, or a row's label and μ disagree.
        ImportError: imitation is not installed.
    """
    from imitation.algorithms.preference_comparisons import PreferenceDataset

    table = read_labels(path)
    labels = table.column("label").to_pylist()
    mu = table.column("mu").to_pylist()
    checked_mu(labels, mu)
    keep = [i for i, label in enumerate(labels) if label != "cant_tell"]
    dataset = PreferenceDataset(max_size=max_size)
    if not keep:
        return dataset
    arrays = {side: side_arrays(table, side) for side in SIDES}
    rewards = all(
        "true_rewards" in arrays[side] and arrays[side]["true_rewards"][i] is not None
        for side in SIDES for i in keep
    )
    pairs = [
        (_fragment(arrays["left"], i, rewards), _fragment(arrays["right"], i, rewards))
        for i in keep
    ]
    dataset.push(pairs, np.array([mu[i] for i in keep], dtype=np.float32))
    return dataset


def _fragment(arrays: dict[str, list[np.ndarray | None]], i: int, rewards: bool) -> Trajectory:
    from imitation.data.types import Trajectory, TrajectoryWithRew

    obs, acts, next_obs = (arrays[name][i] for name in REQUIRED_ARRAYS)
    if obs is None or acts is None or next_obs is None:
        raise LabelsFormatError(f"row {i} has a segment without obs, actions or next_obs")
    # Copies: imitation hands these to torch, which warns about read-only arrays.
    full_obs = np.concatenate([obs, next_obs[-1:]])
    infos: dict[str, np.ndarray] = {}
    for name, steps in arrays.items():
        if name.startswith(INFO) and (value := steps[i]) is not None:
            infos[name[len(INFO):]] = value
    step_infos = None
    if infos:  # one dict a step, as imitation's rollouts keep them
        step_infos = np.empty(len(acts), dtype=object)
        step_infos[:] = [{key: v[t] for key, v in infos.items()} for t in range(len(acts))]
    if rewards:
        rews = arrays["true_rewards"][i]
        assert rews is not None
        return TrajectoryWithRew(obs=full_obs, acts=np.array(acts), infos=step_infos,
                                 terminal=False, rews=np.array(rews))
    return Trajectory(obs=full_obs, acts=np.array(acts), infos=step_infos, terminal=False)
