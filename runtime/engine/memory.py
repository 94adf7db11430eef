"""Memory: what a view will need, what the machine has, which tile size fits and which input size would.

The estimate is a linear model in the two quantities that dominate the network's memory:
cost-volume voxels ``D * h * w`` (the variance volume and the 3D U-Net's activations; for the whole
graph also the warped features) and input pixels ``N * H * W`` (images and 2D feature maps).
Its coefficients were measured with ``bench/bench_runtime.py`` and rounded up, so the estimate errs
on the safe side:

* the whole graph (a model without stages): peak RSS at 320x256 and 640x512, D=192, N=3: 1.1 and 4.2 GB;
* the staged path (:mod:`m3vsnet.runtime.engine.tiling`, the head with onnxruntime's arena): peak RSS at
  320x256 and 640x512 untiled 0.69 and 2.14 GB, and at 1600x1184 in windows of 232x184 5.3 GB: after
  the fixed cost and 100 bytes per pixel and view, 310, 430 and 540 bytes per window voxel (at the
  head's first convolution the variance volume, its blocked copy and the 24-channel output are alive
  together).  OpenVINO's head (bf16 or fp32) needs as much: peak RSS at 640x512, 960x768 and
  1280x1024 untiled 2.12, 4.53 and 7.84 GiB with bf16 (4.53 with fp32 at 960x768), and 8.48 GiB at
  2400x1568 in windows of 336x232, i.e. 460-510 bytes per window voxel; onnxruntime gave 1.94, 5.26
  and 7.21 GiB (410-570), so one coefficient serves both backends.
  Only one window's volume exists at a time, so :func:`choose_tile` picks the grid of tiles whose
  windows fit the budget with the least total work: memory is bounded at any resolution.
"""

from __future__ import annotations

import math
import resource
import sys
from dataclasses import dataclass

import psutil

from m3vsnet.runtime.engine.tiling import WINDOW_MULTIPLE, window_size
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.constants import DEPTH_SCALE, SIZE_MULTIPLE

GIB = 1024 ** 3

#: Bytes per cost-volume voxel (D * H/4 * W/4) at peak, for the untiled network.
BYTES_PER_VOXEL = 1000.0
#: Bytes per input pixel and view (N * H * W): images, 2D features at 1 .. 1/8 scale.
BYTES_PER_PIXEL_VIEW = 420.0
#: Bytes per window voxel of the staged path: variance volume (128) + the head's activations in
#: onnxruntime's arena (measured 310-540, larger windows higher).
STAGED_BYTES_PER_VOXEL = 580.0
#: Bytes per input pixel and view of the staged path: images, the feature stage, padded features.
STAGED_BYTES_PER_PIXEL_VIEW = 100.0
#: Fixed cost: onnxruntime, the model's weights, Python, NumPy, OpenCV.
BASE_BYTES = 350 * 1024 ** 2
#: Share of the available memory a view may plan to use when --max-memory asks for more.
SAFETY = 0.85
#: The default budget: this share of the available memory ...
DEFAULT_SHARE = 0.5
#: ... and never more than this (bytes), unless tiles within it would cost more than
#: :data:`MAX_DEFAULT_WORK` times the untiled work (:func:`default_tile`).
DEFAULT_CAP = 4 * GIB
#: The most work (windows' area over the map's) the default budget accepts before it grows past the cap.
MAX_DEFAULT_WORK = 1.25


@dataclass(frozen=True)
class MemoryEstimate:
    """Planned peak memory of one view, in bytes."""

    width: int
    height: int
    depth_num: int
    num_views: int
    bytes: int

    @property
    def gib(self) -> float:
        return self.bytes / GIB


def estimate_view_memory(width: int, height: int, depth_num: int, num_views: int, depth_scale: int = DEPTH_SCALE,
                         window: tuple[int, int] | None = None, staged: bool = False) -> MemoryEstimate:
    """Peak memory of running one ``width x height`` view with ``depth_num`` planes and ``num_views`` views.

    ``staged``: through the model's stages, whose cost volume is one ``window`` = ``(w, h)`` of the
    depth map at a time (default: the whole map); else the whole graph.
    """
    map_w, map_h = width // depth_scale, height // depth_scale
    pixels = num_views * width * height
    if not staged:
        total = BASE_BYTES + BYTES_PER_VOXEL * depth_num * map_w * map_h + BYTES_PER_PIXEL_VIEW * pixels
    else:
        win_w, win_h = window if window is not None else (map_w, map_h)
        total = (BASE_BYTES + STAGED_BYTES_PER_VOXEL * depth_num * min(win_w, map_w) * min(win_h, map_h)
                 + STAGED_BYTES_PER_PIXEL_VIEW * pixels)
    return MemoryEstimate(width, height, depth_num, num_views, int(total))


def tile_work(width: int, height: int, tile: tuple[int, int] | None, margin: int, depth_scale: int = DEPTH_SCALE) -> float:
    """The work of a tile plan over the untiled one: the windows' total area (margins included) over
    the depth map's (1.0 untiled)."""
    if tile is None:
        return 1.0
    map_w, map_h = width // depth_scale, height // depth_scale
    window = window_size(map_w, map_h, tile, margin)
    return math.ceil(map_w / tile[0]) * math.ceil(map_h / tile[1]) * window[0] * window[1] / (map_w * map_h)


def choose_tile(width: int, height: int, depth_num: int, num_views: int, budget: int, margin: int,
                depth_scale: int = DEPTH_SCALE, max_tiles: int = 16, max_work: float | None = None) -> tuple[int, int] | None:
    """The tile size ``(w, h)`` (depth-map pixels) of the staged path within ``budget``: None when the
    whole map fits at once, else, over grids of up to ``max_tiles`` tiles per axis, the one whose
    windows fit and whose total window area (the work, margins included) is least.
    With ``max_work``: of the plans (untiled included) that fit and whose work (:func:`tile_work`) is at
    most that, the one that needs the least memory; the least work when none is within it.
    :class:`InputError` when not even the finest grid fits."""
    untiled = estimate_view_memory(width, height, depth_num, num_views, depth_scale, staged=True).bytes
    if untiled <= budget and max_work is None:
        return None
    map_w, map_h = width // depth_scale, height // depth_scale
    best, best_area, least = None, math.inf, math.inf
    # the lightest plan within max_work so far: untiled (work 1) when it fits
    light, light_bytes, found = None, untiled, untiled <= budget
    for nx in range(1, max_tiles + 1):
        for ny in range(1, max_tiles + 1):
            tile = (WINDOW_MULTIPLE * math.ceil(map_w / nx / WINDOW_MULTIPLE),
                    WINDOW_MULTIPLE * math.ceil(map_h / ny / WINDOW_MULTIPLE))
            if (nx, ny) == (1, 1) or (tile[0] * (nx - 1) >= map_w) or (tile[1] * (ny - 1) >= map_h):
                continue  # untiled (checked above), or a grid that rounds to fewer tiles
            window = window_size(map_w, map_h, tile, margin)
            needed = estimate_view_memory(width, height, depth_num, num_views, depth_scale, window, staged=True).bytes
            least = min(least, needed)
            if needed > budget:
                continue
            area = math.ceil(map_w / tile[0]) * math.ceil(map_h / tile[1]) * window[0] * window[1]
            if area < best_area:
                best, best_area = tile, area
            if max_work is not None and area <= max_work * map_w * map_h and (needed < light_bytes or not found):
                light, light_bytes, found = tile, needed, True
    if max_work is not None and found:
        return light
    if best is None:
        raise InputError(f"a {width}x{height} view with D={depth_num} and N={num_views} needs about "
                         f"{least / GIB:.1f} GiB even in the smallest tiles, but only {budget / GIB:.1f} GiB "
                         f"may be used; free memory, raise --max-memory or use a smaller --max-side")
    return best


def default_tile(width: int, height: int, depth_num: int, num_views: int, margin: int,
                 depth_scale: int = DEPTH_SCALE) -> tuple[tuple[int, int] | None, int]:
    """The tile plan without ``--max-memory``, and the budget it was planned in.

    The default budget (:func:`memory_budget`: half of what is available, at most :data:`DEFAULT_CAP`)
    unless its tiles would spend more than :data:`MAX_DEFAULT_WORK` times the untiled work (the margins
    of small tiles: a 2400x1568 view in 4 GiB takes 30 windows of 104x232, 3.1 times the work); then up
    to half of the available memory, the least of it that keeps the work within that (or the least
    work it allows).
    """
    capped = memory_budget(None)
    tile = choose_tile(width, height, depth_num, num_views, capped, margin, depth_scale)
    roomy = int(available_memory() * DEFAULT_SHARE)
    if tile_work(width, height, tile, margin, depth_scale) <= MAX_DEFAULT_WORK or roomy <= capped:
        return tile, capped
    tile = choose_tile(width, height, depth_num, num_views, roomy, margin, depth_scale, max_work=MAX_DEFAULT_WORK)
    window = None if tile is None else window_size(width // depth_scale, height // depth_scale, tile, margin)
    needed = estimate_view_memory(width, height, depth_num, num_views, depth_scale, window, staged=True).bytes
    return tile, max(capped, needed)


def available_memory() -> int:
    """Bytes of memory available to a new allocation now."""
    return int(psutil.virtual_memory().available)


def memory_budget(max_memory: float | None = None) -> int:
    """Bytes a view may use.

    Default: :data:`DEFAULT_SHARE` of what is available now, at most :data:`DEFAULT_CAP` (the machine is
    shared with other work; smaller tiles cost little: a 1600x1184 view in 8 tiles instead of 4 takes a
    few percent longer).  With ``max_memory`` (GiB): that, but never more than ``SAFETY`` of what is
    available.
    """
    available = available_memory()
    if max_memory is None:
        return int(min(available * DEFAULT_SHARE, DEFAULT_CAP))
    if not (max_memory > 0 and math.isfinite(max_memory)):
        raise InputError(f"--max-memory must be a positive number of GiB, not {max_memory:g}")
    return min(int(available * SAFETY), int(max_memory * GIB))


def peak_rss() -> int:
    """Peak resident memory of this process so far, in bytes."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def fitting_size(width: int, height: int, depth_num: int, num_views: int, budget: int, multiple: int = SIZE_MULTIPLE,
                 depth_scale: int = DEPTH_SCALE) -> tuple[int, int] | None:
    """The largest size with the aspect of ``width x height`` (multiples of ``multiple``) whose estimate
    fits ``budget``; ``None`` when not even the smallest does."""
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = (lo + hi) / 2
        w = max(multiple, math.floor(width * mid / multiple) * multiple)
        h = max(multiple, math.floor(height * mid / multiple) * multiple)
        if estimate_view_memory(w, h, depth_num, num_views, depth_scale).bytes <= budget:
            lo = mid
        else:
            hi = mid
    w = math.floor(width * lo / multiple) * multiple
    h = math.floor(height * lo / multiple) * multiple
    if w < multiple or h < multiple:
        return None
    return w, h


def check_memory(estimate: MemoryEstimate, budget: int, multiple: int = SIZE_MULTIPLE, depth_scale: int = DEPTH_SCALE,
                 path=None) -> None:
    """:class:`InputError` before a view starts when its estimate exceeds ``budget``, saying what would fit."""
    if estimate.bytes <= budget:
        return
    fit = fitting_size(estimate.width, estimate.height, estimate.depth_num, estimate.num_views, budget,
                       multiple, depth_scale)
    advice = (f"--max-side {max(fit)} would fit ({fit[0]}x{fit[1]})" if fit is not None
              else "not even the smallest input fits; free memory or use fewer depth hypotheses")
    raise InputError(f"a {estimate.width}x{estimate.height} view with D={estimate.depth_num} and "
                     f"N={estimate.num_views} needs about {estimate.gib:.1f} GiB but only "
                     f"{budget / GIB:.1f} GiB may be used; {advice}", path)
