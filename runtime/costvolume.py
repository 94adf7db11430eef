"""The variance cost volume in NumPy, one window of the depth map at a time (no GridSample).

The network's cost volume (paper eq. 1, MVSNet's variance) over ``D`` fronto-parallel planes is
built here from the feature maps the feature stage returns, so that the rest of the network can
run on spatial windows (tiles) of it and so that no graph has to sample bilinearly:

* for every plane ``d`` and source ``s`` the reference pixel ``(u, v)`` of the window maps to
  ``M_s (u d, v d, d, 1)`` (``M_s = P_s inv(P_ref)``, :func:`~m3vsnet.runtime.cameras.relative_projections`
  at the depth map's scale), and the source features are sampled there bilinearly with the
  semantics of ``torch.nn.functional.grid_sample(align_corners=True, padding_mode="zeros")``
  (pixel centres at integers; taps outside the map read 0; points at or behind the source camera read 0),
  as gathers of the four neighbours' feature rows with weights computed once per plane;
* the variance is accumulated per plane, source by source, in the cache:
  ``mean(f^2) - mean(f)^2`` over the reference and the ``N - 1`` warped sources.

:func:`variance_volume` is the whole computation for one window (the tests hold a plain float64
reference and compare it with the network's own ``grid_sample`` warp).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

#: Points closer to the source camera than this (in depth units) are treated as behind it (as in the network).
MIN_CAMERA_DEPTH = 1e-6


@dataclass(frozen=True)
class Window:
    """A rectangle of the depth map's grid: columns ``x0 .. x0+width-1``, rows ``y0 .. y0+height-1``."""

    x0: int
    y0: int
    width: int
    height: int

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, columns)`` slices of this window in a map."""
        return slice(self.y0, self.y0 + self.height), slice(self.x0, self.x0 + self.width)


class SourceFeatures:
    """One source's feature map ``(C, h, w)`` laid out for bilinear gathers: channels last, with a
    zero border (one pixel before, two after, so taps off the map read zeros), and each pixel's row
    holding its four bilinear taps ``(i, i + 1, i + row, i + row + 1)``: one gather per sample."""

    def __init__(self, features: np.ndarray):
        channels, height, width = features.shape
        padded = np.zeros((height + 3, width + 3, channels), np.float32)
        padded[1:height + 1, 1:width + 1] = features.transpose(1, 2, 0)
        rows = padded.reshape(-1, channels)
        self.row_stride = stride = width + 3
        self.taps = np.zeros((len(rows), 4, channels), np.float32)
        for k, offset in enumerate((0, 1, stride, stride + 1)):
            self.taps[:len(rows) - offset, k] = rows[offset:]
        self.height, self.width, self.channels = height, width, channels

    def sample(self, x: np.ndarray, y: np.ndarray, out: np.ndarray | None = None,
               gathered: np.ndarray | None = None) -> np.ndarray:
        """Bilinear samples ``(P, C)`` at finite pixel coordinates ``x``, ``y`` ``(P,)`` (float32).

        ``out`` ``(P, C)`` and ``gathered`` ``(P, 4, C)`` (float32) may be given to avoid allocations.
        """
        x = np.clip(x, -1.0, self.width, dtype=np.float32)
        y = np.clip(y, -1.0, self.height, dtype=np.float32)
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = x - x0
        fy = y - y0
        gx = 1 - fx
        gy = 1 - fy
        weights = np.stack([gx * gy, fx * gy, gx * fy, fx * fy], axis=1)
        base = (y0.astype(np.intp) + 1) * self.row_stride + (x0.astype(np.intp) + 1)
        gathered = np.empty((x.size, 4, self.channels), np.float32) if gathered is None else gathered
        np.take(self.taps, base, axis=0, out=gathered)
        if out is None:
            out = np.empty((x.size, self.channels), np.float32)
        return np.einsum("pk,pkc->pc", weights, gathered, out=out)


def _plane_coordinates(proj: np.ndarray, rays: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Source pixel coordinates ``(P,)`` x, y of rays ``(3, P)`` at reference depth ``depth``
    (``(-1, -1)``, a zero tap, where the point is not in front of the source camera)."""
    points = rays * np.float32(depth) + proj[:3, 3:4]
    z = points[2]
    in_front = z > MIN_CAMERA_DEPTH
    safe = np.where(in_front, z, np.float32(1))
    x = np.where(in_front, points[0] / safe, np.float32(-1))
    y = np.where(in_front, points[1] / safe, np.float32(-1))
    return x, y


#: Reference pixels per block of the plane loop (its (P, C) buffers stay in the cache).
BLOCK_PIXELS = 2048


def variance_volume(ref_features: np.ndarray, src_features: list[np.ndarray] | list[SourceFeatures],
                    proj_matrices: np.ndarray, depth_values: np.ndarray, window: Window | None = None,
                    threads: int = 1, buffer: np.ndarray | None = None) -> np.ndarray:
    """The variance volume ``(1, C, D, height, width)`` (float32) of ``window`` of the depth map.

    ``ref_features`` ``(C, h, w)``; ``src_features`` one ``(C, h, w)`` map (or prepared
    :class:`SourceFeatures`) per source; ``proj_matrices`` ``(N-1, 4, 4)`` at the depth map's scale;
    ``depth_values`` ``(D,)``; ``window`` defaults to the whole map.  ``threads`` > 1 splits the
    planes over threads (NumPy releases the GIL in the gathers and arithmetic).  ``buffer``, a flat
    float32 array of at least the volume's size, is written into instead of new memory: reusing it
    saves the first-touch page faults of a fresh volume (0.5 s for 500 MB on the test machine).
    """
    channels, height, width = ref_features.shape
    window = window or Window(0, 0, width, height)
    sources = [s if isinstance(s, SourceFeatures) else SourceFeatures(np.asarray(s, np.float32)) for s in src_features]
    proj_matrices = np.asarray(proj_matrices, np.float32).reshape(-1, 4, 4)
    if len(sources) != len(proj_matrices) or not sources:
        raise ValueError(f"{len(sources)} source feature maps but {len(proj_matrices)} projection matrices")
    depth_values = np.asarray(depth_values, np.float32).reshape(-1)
    rows, cols = window.slices
    ref = np.ascontiguousarray(ref_features[:, rows, cols].reshape(channels, -1).T)  # (P, C)
    ref_sq = ref * ref
    v, u = np.mgrid[window.y0:window.y0 + window.height, window.x0:window.x0 + window.width].astype(np.float32)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size, np.float32)])           # (3, P)
    rays = [np.ascontiguousarray(m[:3, :3] @ pixels) for m in proj_matrices]
    inv_views = np.float32(1.0 / (len(sources) + 1))
    shape = (1, channels, len(depth_values), window.height, window.width)
    size = int(np.prod(shape))
    if buffer is not None and buffer.dtype == np.float32 and buffer.ndim == 1 and buffer.size >= size:
        volume = buffer[:size].reshape(shape)
    else:
        volume = np.empty(shape, np.float32)
    flat = volume.reshape(channels, len(depth_values), -1)
    blocks = [slice(b, min(b + BLOCK_PIXELS, u.size)) for b in range(0, u.size, BLOCK_PIXELS)]

    def planes(indices: range) -> None:
        size = min(BLOCK_PIXELS, u.size)
        total, total_sq, warped = (np.empty((size, channels), np.float32) for _ in range(3))
        gathered = np.empty((size, 4, channels), np.float32)
        for d in indices:
            depth = float(depth_values[d])
            for block in blocks:
                n = block.stop - block.start
                t, t2, w, g = total[:n], total_sq[:n], warped[:n], gathered[:n]
                t[:] = ref[block]
                t2[:] = ref_sq[block]
                for source, proj, ray in zip(sources, proj_matrices, rays):
                    x, y = _plane_coordinates(proj, ray[:, block], depth)
                    source.sample(x, y, w, g)
                    t += w
                    w *= w
                    t2 += w
                t *= inv_views
                t2 *= inv_views
                t *= t
                t2 -= t
                flat[:, d, block] = t2.T

    count = len(depth_values)
    if threads <= 1 or count < 2:
        planes(range(count))
    else:
        bounds = np.linspace(0, count, min(threads, count) + 1).round().astype(int)
        with ThreadPoolExecutor(max_workers=len(bounds) - 1) as pool:
            list(pool.map(planes, [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]))
    return volume
