"""The segment blob: a segment's arrays packed into one ``bytes``, and back.

Metadata of a segment (env id, timestep, episode, start) lives in table columns; the blob
holds its arrays only. Encoding is deterministic: the same segment gives the same bytes.
"""

from __future__ import annotations

import functools
import json
import math
import struct
import zlib
from typing import Any

import numpy as np

from prefrl_nb.data.segments import Segment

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
    deflated_obs = False
    for name, is_info, dtype, shape, offset, count, deflated in entries:
        if count == 0:
            value = _readonly(np.empty(shape, dtype))
        elif deflated:
            raw = zlib.decompress(blob[base + offset : base + offset + deflated])
            value = np.frombuffer(raw, dtype, count).reshape(shape)
        else:
            value = np.frombuffer(blob, dtype, count, base + offset).reshape(shape)
        (infos if is_info else fields)[name] = value
        deflated_obs = deflated_obs or (name == "obs" and not is_info and bool(deflated))
    if next_obs_tail and deflated_obs:  # one array for both: k + 1 rows, not 2k
        block = _readonly(np.concatenate([fields["obs"], fields["next_obs"]]))
        fields["obs"], fields["next_obs"] = block[:-1], block[1:]
    elif next_obs_tail:  # obs lies in the blob
        fields["next_obs"] = _readonly(np.concatenate([fields["obs"][1:], fields["next_obs"]]))
    return Segment(
        **fields, infos=infos, env_id=env_id, timestep=timestep, episode=episode, start=start
    )
