"""COLMAP's dense-workspace files: depth and normal maps (``*.bin`` arrays) and ``fused.ply.vis``.

**Arrays** (``stereo/depth_maps/NAME.geometric.bin``, ``stereo/normal_maps/NAME.geometric.bin``; COLMAP's
``mvs::Mat::Read`` / ``Write``): an ASCII header ``WIDTH&HEIGHT&CHANNELS&``, then ``W * H * C`` little-endian
float32 values, channel by channel, each channel row by row (column fastest): value ``(row, col, c)`` is
number ``c * W * H + row * W + col``.  In numpy that is ``data.reshape(C, H, W)``, which is what COLMAP's
own ``read_array`` script computes with its column-major reshape to ``(W, H, C)`` and transpose.

**Visibility** (``fused.ply.vis``, what ``colmap stereo_fusion`` writes beside its PLY and OpenMVS's
``InterfaceCOLMAP`` reads): ``uint64`` number of points, then per point ``uint32`` count and that many
``uint32`` image indices, little-endian.  An image index is the image's position in the workspace's
sparse model (0-based), not its ``IMAGE_ID``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_bytes

_HEADER = re.compile(rb"^\s*(\d+)\s*&\s*(\d+)\s*&\s*(\d+)\s*&")


def encode_array(array: np.ndarray) -> bytes:
    """The bytes of a COLMAP array file of ``(H, W)`` or ``(H, W, C)`` values (stored as float32)."""
    array = np.asarray(array)
    if array.ndim not in (2, 3) or 0 in array.shape:
        raise ValueError(f"a COLMAP array is (H, W) or (H, W, C) and not empty, not {array.shape}")
    height, width = array.shape[:2]
    channels = 1 if array.ndim == 2 else array.shape[2]
    planes = array.reshape(height, width, channels).transpose(2, 0, 1)  # (C, H, W): COLMAP's order
    return f"{width}&{height}&{channels}&".encode("ascii") + np.ascontiguousarray(planes, dtype="<f4").tobytes()


def decode_array(data: bytes, path: str | os.PathLike | None = None) -> np.ndarray:
    """A COLMAP array file's values: ``(H, W)`` float32 for one channel, ``(H, W, C)`` for more."""
    match = _HEADER.match(data[:64])
    if not match:
        raise InputError("not a COLMAP array file (header must be WIDTH&HEIGHT&CHANNELS&)", path)
    width, height, channels = (int(v) for v in match.groups())
    if not (width and height and channels):
        raise InputError(f"COLMAP array has an empty size {width}x{height}x{channels}", path)
    count = width * height * channels
    if len(data) - match.end() != 4 * count:
        raise InputError(f"COLMAP array holds {len(data) - match.end()} bytes of values, its header says "
                         f"{width}x{height}x{channels} float32 ({4 * count} bytes)", path)
    planes = np.frombuffer(data, "<f4", count, match.end()).reshape(channels, height, width)
    array = np.ascontiguousarray(planes.transpose(1, 2, 0), dtype=np.float32)
    return array[..., 0] if channels == 1 else array


def write_array(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a COLMAP array file, atomically."""
    atomic_write_bytes(path, encode_array(array))


def read_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP array file (:func:`decode_array`)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError("COLMAP array file does not exist", path) from None
    return decode_array(data, path)


def encode_visibility(offsets: np.ndarray, indices: np.ndarray) -> bytes:
    """``fused.ply.vis`` bytes of point ``i``'s image indices ``indices[offsets[i]:offsets[i + 1]]``."""
    offsets = np.asarray(offsets, dtype=np.int64)
    indices = np.asarray(indices)
    counts = np.diff(offsets)
    if offsets.ndim != 1 or offsets.size == 0 or offsets[0] != 0 or offsets[-1] != indices.size or (counts < 0).any():
        raise ValueError("offsets must rise from 0 to the number of indices")
    if indices.size and (indices.min() < 0 or indices.max() >= 2 ** 32):
        raise ValueError("image indices must fit in uint32")
    # Each point's record is its count followed by its indices: the counts go in front of each run.
    records = np.empty(counts.size + indices.size, "<u4")
    starts = offsets[:-1] + np.arange(counts.size)
    records[starts] = counts
    is_index = np.ones(records.size, bool)
    is_index[starts] = False
    records[is_index] = indices
    return np.uint64(counts.size).astype("<u8").tobytes() + records.tobytes()


def decode_visibility(data: bytes, path: str | os.PathLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(offsets (N + 1,), indices)`` int64 of a ``fused.ply.vis`` file (point ``i``: ``indices[offsets[i]:offsets[i+1]]``)."""
    if len(data) < 8 or (len(data) - 8) % 4:
        raise InputError("not a COLMAP visibility file (uint64 count, then uint32 records)", path)
    count = int(np.frombuffer(data, "<u8", 1)[0])
    records = np.frombuffer(data, "<u4", offset=8).astype(np.int64)
    offsets = np.zeros(count + 1, np.int64)
    keep = np.ones(records.size, bool)
    at = 0
    for point in range(count):  # a record's length is only known once its count is read
        if at >= records.size:
            raise InputError(f"COLMAP visibility file is truncated at point {point} of {count}", path)
        length = records[at]
        keep[at] = False
        at += 1 + length
        offsets[point + 1] = offsets[point] + length
    if at != records.size:
        raise InputError(f"COLMAP visibility file has {records.size - at} values after its {count} points"
                         if at < records.size else f"COLMAP visibility file is truncated in its last point", path)
    return offsets, records[keep]


def write_visibility(path: str | os.PathLike, offsets: np.ndarray, indices: np.ndarray) -> None:
    """Write ``fused.ply.vis``, atomically (:func:`encode_visibility`)."""
    atomic_write_bytes(path, encode_visibility(offsets, indices))


def read_visibility(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read ``fused.ply.vis`` (:func:`decode_visibility`)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError("COLMAP visibility file does not exist", path) from None
    return decode_visibility(data, path)
