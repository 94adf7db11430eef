"""The variance cost volume's fused kernel: sampling, sums and squares in one pass (Numba).

:func:`m3vsnet.runtime.engine.costvolume.variance_volume` builds the volume plane by plane; in NumPy
each plane and block of pixels takes the bilinear weights, a sparse product per source and six passes
over the block's sums and squares, memory-bound at a few percent of the CPU's peak.  This kernel does
the same arithmetic, in the same order, in one pass per voxel: for every reference pixel and plane, the
source pixel ``M_s (u d, v d, d, 1)``, its four bilinear taps over the source's channels-last rows, the
running sum and sum of squares of the row in the cache, and the variance written once.  The result equals the
NumPy path bit for bit (``tests/test_tiling.py``): the same float32 operations in the same order, no
fused multiply-adds (Numba's default keeps IEEE semantics).

The kernel is compiled by Numba on first use and cached on disk (in the package's ``__pycache__``, or
the user's cache folder where that is read-only), so only the first run after an install pays the
compilation (a few seconds).  :func:`available` is False where Numba is not installed (the NumPy path
runs then) or ``M3VSNET_COST_VOLUME=numpy`` is set.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import os
import threading

import numpy as np

#: Environment variable that selects the cost volume's implementation: ``numpy`` forces the NumPy path.
IMPLEMENTATION_VARIABLE = "M3VSNET_COST_VOLUME"

log = logging.getLogger("m3vsnet")


def available() -> bool:
    """Whether the fused kernel can run: Numba is installed and the NumPy path is not forced (a look at
    the installed packages: Numba itself is imported by :func:`warm_up` or the first volume)."""
    if os.environ.get(IMPLEMENTATION_VARIABLE, "").strip().lower() == "numpy":
        return False
    return _numba_installed() and (not _KERNEL or _KERNEL[0] is not None)


@functools.lru_cache(maxsize=1)
def _numba_installed() -> bool:
    return importlib.util.find_spec("numba") is not None


def _variance_planes(ref, ref_sq, rows, strides, sizes, rays, translations, depths, first, last, scale,
                     inv_views, min_depth, out):  # pragma: no cover - compiled by Numba
    """The kernel, for Numba to compile (:func:`variance_planes` is its interface).  Row by row of the
    window: the reference's sums and squares, then per source the row's coordinates and bilinear weights
    (a loop the compiler vectorises), then its taps; then the row's variance."""
    sources = rows.shape[0]
    height, width, channels = out.shape[1], out.shape[2], out.shape[3]
    total = np.empty((width, channels), np.float32)
    squares = np.empty((width, channels), np.float32)
    weights = np.empty((4, width), np.float32)
    bases = np.empty(width, np.int64)
    minus_one = np.float32(-1.0)
    one = np.float32(1.0)
    for d in range(first, last):
        depth = depths[d]
        for row in range(height):
            start = row * width
            for col in range(width):
                for c in range(channels):
                    total[col, c] = ref[start + col, c]
                    squares[col, c] = ref_sq[start + col, c]
            for s in range(sources):
                stride = strides[s]
                x_max = np.float32(sizes[s, 0])
                y_max = np.float32(sizes[s, 1])
                for col in range(width):
                    p = start + col
                    px = rays[s, 0, p] * depth + translations[s, 0]
                    py = rays[s, 1, p] * depth + translations[s, 1]
                    pz = rays[s, 2, p] * depth + translations[s, 2]
                    in_front = pz > min_depth
                    safe = pz if in_front else one
                    x = px / safe if in_front else minus_one      # behind the source camera: a zero tap
                    y = py / safe if in_front else minus_one
                    x = min(max(x, minus_one), x_max)
                    y = min(max(y, minus_one), y_max)
                    x0 = np.floor(x)
                    y0 = np.floor(y)
                    fx = x - x0
                    fy = y - y0
                    gx = one - fx
                    gy = one - fy
                    fy = fy * scale
                    gy = gy * scale
                    weights[0, col] = gx * gy
                    weights[1, col] = fx * gy
                    weights[2, col] = gx * fy
                    weights[3, col] = fx * fy
                    bases[col] = (np.int64(y0) + 1) * stride + np.int64(x0) + 1
                for col in range(width):
                    base = bases[col]
                    w00, w01, w10, w11 = weights[0, col], weights[1, col], weights[2, col], weights[3, col]
                    for c in range(channels):
                        sample = w00 * rows[s, base, c]
                        sample += w01 * rows[s, base + 1, c]
                        sample += w10 * rows[s, base + stride, c]
                        sample += w11 * rows[s, base + stride + 1, c]
                        total[col, c] += sample
                        squares[col, c] += sample * sample
            for col in range(width):
                for c in range(channels):
                    mean_sq = total[col, c] * total[col, c]
                    mean_sq *= inv_views
                    out[d, row, col, c] = squares[col, c] - mean_sq


_KERNEL: list = []          # the compiled kernel, or None when it could not be built
_KERNEL_LOCK = threading.Lock()


def kernel():
    """The compiled kernel, built (compiled, or loaded from Numba's cache) on the first call, or None
    when it cannot be (a warning says why once; the NumPy path runs then).  A second thread waits for the
    first one's build."""
    with _KERNEL_LOCK:
        if not _KERNEL:
            _KERNEL.append(_build())
    return _KERNEL[0]


def _build():
    """Compile :func:`_variance_planes` for its one signature (any strides for the output: a strip of a
    larger volume included), cached on disk where a cache folder is writable."""
    try:
        import numba

        f32, i64 = numba.float32, numba.int64
        signature = numba.void(f32[:, ::1], f32[:, ::1], f32[:, :, ::1], i64[::1], i64[:, ::1], f32[:, :, ::1],
                               f32[:, ::1], f32[::1], i64, i64, f32, f32, f32, f32[:, :, :, :])
        options = {"nogil": True, "boundscheck": False, "error_model": "numpy"}
        try:
            return numba.njit(signature, cache=True, **options)(_variance_planes)
        except RuntimeError:  # no writable cache folder: compile for this process only
            return numba.njit(signature, **options)(_variance_planes)
    except Exception as exc:  # noqa: BLE001 - a broken Numba install must not stop inference
        log.warning("the cost volume's fused kernel is not available (%s: %s); the NumPy path runs",
                    type(exc).__name__, str(exc).splitlines()[0][:200] if str(exc) else "")
        return None


def warm_up() -> None:
    """Import Numba and load (or compile) the kernel in a background thread, so that a command's first
    volume does not wait for it (0.6 s from the cache here, mostly Numba's import): the engine calls it
    while the network's graphs compile."""
    if available():
        threading.Thread(target=kernel, name="m3vsnet-warm-kernel", daemon=True).start()


def variance_planes(ref: np.ndarray, ref_sq: np.ndarray, rows: np.ndarray, strides: np.ndarray, sizes: np.ndarray,
                    rays: np.ndarray, translations: np.ndarray, depths: np.ndarray, planes: range, scale: float,
                    inv_views: float, min_depth: float, out: np.ndarray) -> None:
    """Write the variance of planes ``planes`` of a window into ``out`` ``(D, height, width, C)`` (any
    strides, contiguous channels).

    ``ref`` and ``ref_sq`` ``(P, C)``: the window's reference features times ``scale`` and their squares,
    ``P = height * width`` in row order; ``rows`` ``(S, R, C)``: each source's zero-bordered channels-last
    rows (:class:`~m3vsnet.runtime.engine.costvolume.SourceFeatures`), ``strides`` ``(S,)`` their row
    strides, ``sizes`` ``(S, 2)`` their maps' width and height; ``rays`` ``(S, 3, P)`` and
    ``translations`` ``(S, 3)``: each source's ``M_s[:3, :3] (u, v, 1)`` and ``M_s[:3, 3]``; ``depths``
    ``(D,)``.  Releases the GIL, so threads may fill disjoint planes at once."""
    compiled = kernel()
    if compiled is None:
        raise RuntimeError("the cost volume's fused kernel could not be built (see the warning); the NumPy path "
                           f"runs with {IMPLEMENTATION_VARIABLE}=numpy")
    compiled(ref, ref_sq, rows, strides, sizes, rays, translations, depths, planes.start, planes.stop,
             np.float32(scale), np.float32(inv_views), np.float32(min_depth), out)
