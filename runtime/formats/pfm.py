"""PFM images: ``Pf`` (one channel) or ``PF`` (three), ``W H``, a scale whose sign gives the byte
order (negative = little endian), then float32 rows stored **bottom-up**.

Arrays in memory are top-down: ``read_pfm`` flips, ``write_pfm`` flips back.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_bytes

_HEADER = re.compile(rb"^(P[Ff])\s+(\d+)\s+(\d+)\s+(\S+)\s", re.S)


def parse_pfm(data: bytes, path: str | os.PathLike | None = None) -> np.ndarray:
    """Decode PFM bytes to a float32 array ``(H, W)`` or ``(H, W, 3)``, top row first."""
    match = _HEADER.match(data[:256])
    if not match:
        raise InputError("not a PFM file (header must be 'Pf' or 'PF', width height, scale)", path)
    kind, width, height, scale_text = match.groups()
    width, height = int(width), int(height)
    try:
        scale = float(scale_text)
    except ValueError:
        raise InputError(f"PFM scale {scale_text[:20]!r} is not a number", path) from None
    if scale == 0 or not np.isfinite(scale):
        raise InputError("PFM scale must be a non-zero finite number", path)
    if width <= 0 or height <= 0:
        raise InputError(f"PFM size {width}x{height} is empty", path)
    channels = 3 if kind == b"PF" else 1
    count = width * height * channels
    offset = match.end()
    if len(data) - offset < 4 * count:
        raise InputError(f"PFM data is truncated ({len(data) - offset} bytes for {width}x{height}x{channels})", path)
    dtype = "<f4" if scale < 0 else ">f4"
    shape = (height, width, 3) if channels == 3 else (height, width)
    stored = np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape(shape)
    return np.array(stored[::-1], dtype=np.float32, order="C")  # flipped and converted in one copy


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file (either byte order)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError("PFM file is missing", path) from None
    except OSError as exc:
        raise InputError(f"PFM file is unreadable ({exc.__class__.__name__})", path) from None
    return parse_pfm(data, path)


def encode_pfm(array: np.ndarray, little_endian: bool = True) -> bytes:
    """Encode a ``(H, W)`` or ``(H, W, 3)`` array as PFM bytes."""
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise ValueError(f"PFM holds (H, W) or (H, W, 3) arrays, not {array.shape}")
    kind = "PF" if array.ndim == 3 else "Pf"
    height, width = array.shape[:2]
    header = f"{kind}\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode("ascii")
    body = np.flipud(array).astype("<f4" if little_endian else ">f4").tobytes()
    return header + body


def write_pfm(path: str | os.PathLike, array: np.ndarray, little_endian: bool = True) -> None:
    """Write a PFM file atomically."""
    atomic_write_bytes(path, encode_pfm(array, little_endian))
