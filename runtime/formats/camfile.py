"""MVSNet cam files: ``extrinsic`` (4x4), ``intrinsic`` (3x3) and a depth line of 2 to 4 numbers.

The depth line is ``DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]``.  Some files in the wild
write ``DEPTH_MIN DEPTH_MAX`` there instead.  ``depth_line="auto"`` detects that (a second
number larger than the first is no plausible interval: 2 planes would already span more than
twice the near depth) and says so in a warning; ``"interval"`` or ``"minmax"`` force a reading.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import math
import os
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM

log = logging.getLogger("m3vsnet")

#: While set (:func:`collected_depth_line_notes`), cam files read as DEPTH_MIN DEPTH_MAX are listed here
#: instead of one warning each, so that a scene says it once with the count.
_depth_line_notes: contextvars.ContextVar[list | None] = contextvars.ContextVar("depth_line_notes", default=None)


@contextlib.contextmanager
def collected_depth_line_notes(folder: str | os.PathLike):
    """Within the block, the "read as DEPTH_MIN DEPTH_MAX" warnings of the cam files read are gathered
    and said once at its end for ``folder``, with their count and the first file."""
    notes: list = []
    token = _depth_line_notes.set(notes)
    try:
        yield notes
    finally:
        _depth_line_notes.reset(token)
        if len(notes) == 1:
            log.warning("%s: depth line %r read as DEPTH_MIN DEPTH_MAX (an interval above DEPTH_MIN is "
                        "implausible); pass --depth-line interval to read it as an interval", *notes[0])
        elif notes:
            log.warning("%s: the depth lines of %d cam files (the first %s: %r) were read as DEPTH_MIN DEPTH_MAX "
                        "(an interval above DEPTH_MIN is implausible); pass --depth-line interval to read them as "
                        "intervals", folder, len(notes), notes[0][0], notes[0][1])

DEPTH_LINE_MODES = ("auto", "interval", "minmax")


def _numbers(line: str, count: int, path, what: str) -> list[float]:
    parts = line.split()
    if len(parts) != count:
        raise InputError(f"{what}: expected {count} numbers, found {len(parts)} in {line.strip()!r}", path)
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"{what}: not a number in {line.strip()!r}", path) from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{what}: non-finite number in {line.strip()!r}", path)
    return values


def parse_cam(text: str, path: str | os.PathLike | None = None, depth_line: str = "auto") -> Camera:
    """Parse the text of a cam file; raises :class:`InputError` naming ``path`` on any fault."""
    if depth_line not in DEPTH_LINE_MODES:
        raise ValueError(f"depth_line must be one of {DEPTH_LINE_MODES}")
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    try:
        e_at = lines.index("extrinsic")
        k_at = lines.index("intrinsic")
    except ValueError:
        raise InputError("not a cam file: needs an 'extrinsic' and an 'intrinsic' block", path) from None
    if len(lines) < e_at + 5 or len(lines) < k_at + 4:
        raise InputError("cam file is truncated", path)
    extrinsic = np.array([_numbers(lines[e_at + 1 + i], 4, path, f"extrinsic row {i}") for i in range(4)])
    intrinsic = np.array([_numbers(lines[k_at + 1 + i], 3, path, f"intrinsic row {i}") for i in range(3)])
    rest = lines[max(e_at + 5, k_at + 4):]
    if not rest:
        raise InputError("cam file has no depth line (DEPTH_MIN DEPTH_INTERVAL ...)", path)
    parts = rest[0].split()
    if not 2 <= len(parts) <= 4:
        raise InputError(f"depth line: expected 2 to 4 numbers, found {len(parts)} in {rest[0]!r}", path)
    values = _numbers(rest[0], len(parts), path, "depth line")
    depth_min, second = values[0], values[1]
    depth_num = depth_max = None
    if len(values) >= 3:
        if values[2] != int(values[2]) or values[2] < 2:
            raise InputError(f"depth line: DEPTH_NUM must be an integer >= 2, not {values[2]:g}", path)
        depth_num = int(values[2])
    if len(values) == 4:
        depth_max = values[3]
    mode = depth_line
    if mode == "auto" and len(values) == 2 and second > depth_min > 0:
        notes = _depth_line_notes.get()
        if notes is not None:
            notes.append((str(path or "cam file"), rest[0]))
        else:
            log.warning("%s: depth line %r read as DEPTH_MIN DEPTH_MAX (an interval above DEPTH_MIN is implausible); "
                        "pass --depth-line interval to read it as an interval", path or "cam file", rest[0])
        mode = "minmax"
    if mode == "minmax":
        if len(values) != 2:
            raise InputError("depth line: DEPTH_MIN DEPTH_MAX form has exactly 2 numbers", path)
        depth_max = second
        second = 0.0
    cam = Camera(extrinsic, intrinsic, depth_min, second, depth_num, depth_max)
    if mode == "minmax" and depth_max <= depth_min:
        raise InputError(f"DEPTH_MIN {depth_min:g} >= DEPTH_MAX {depth_max:g}", path)
    return cam


def read_cam(path: str | os.PathLike, depth_line: str = "auto") -> Camera:
    """Read an MVSNet cam file."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig", errors="strict")
    except FileNotFoundError:
        raise InputError("cam file is missing", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cam file is unreadable ({exc.__class__.__name__})", path) from None
    return parse_cam(text, path, depth_line)


def format_cam(cam: Camera) -> str:
    """The text of an MVSNet cam file, with as many depth numbers as the camera knows."""
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.9g}" for v in row) for row in cam.extrinsic]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.9g}" for v in row) for row in cam.intrinsic]
    depth = [cam.depth_min, cam.depth_interval]
    if cam.depth_num is not None:
        depth.append(cam.depth_num)
        if cam.depth_max is not None:
            depth.append(cam.depth_max)
    elif cam.depth_max is not None:  # min..max without a plane count: write it explicitly as 4 numbers
        num = DEFAULT_DEPTH_NUM
        depth = [cam.depth_min, (cam.depth_max - cam.depth_min) / (num - 1), num, cam.depth_max]
    rows += ["", " ".join(f"{v:.9g}" for v in depth), ""]
    return "\n".join(rows)


def write_cam(path: str | os.PathLike, cam: Camera) -> None:
    """Write an MVSNet cam file atomically."""
    atomic_write_text(path, format_cam(cam))
