"""The variance cost volume on the CPU, one window of the depth map at a time (no GridSample).

The network's cost volume (paper eq. 1, MVSNet's variance) over ``D`` fronto-parallel planes is
built here from the feature maps the feature stage returns, so that the rest of the network can
run on spatial windows (tiles) of it and so that no graph has to sample bilinearly:

* for every plane ``d`` and source ``s`` the reference pixel ``(u, v)`` of the window maps to
  ``M_s (u d, v d, d, 1)`` (``M_s = P_s inv(P_ref)``, :func:`~m3vsnet.runtime.geometry.cameras.relative_projections`
  at the depth map's scale), and the source features are sampled there bilinearly with the
  semantics of ``torch.nn.functional.grid_sample(align_corners=True, padding_mode="zeros")``
  (pixel centres at integers; taps outside the map read 0; points at or behind the source camera read 0);
* the variance is accumulated with every view's features scaled by ``1/sqrt(N)``:
  ``sum (f/sqrt N)^2 - (sum f/sqrt N)^2 / N = mean(f^2) - mean(f)^2`` over the reference and the
  ``N - 1`` warped sources;
* the volume is depth-major and channels-last, ``(D, h, w, C)``: each plane is one channels-last
  image for the head stage's per-plane convolutions (:mod:`m3vsnet.export.fast_head`).

Two implementations give the same volume bit for bit.  The fused kernel
(:mod:`m3vsnet.runtime.engine.warpkernel`, Numba; the default where Numba is installed) samples and
accumulates each voxel in one pass, faster (docs/benchmarks.md, stage profile).  The NumPy path works in blocks of pixels: the four
bilinear weights of every sample times the source's feature rows as one sparse product per plane and
block (SciPy's CSR kernel gathers and sums in one pass, faster than a NumPy gather followed by the
weighted sum), one source sampled for a run of :data:`SOURCE_RUN` planes before the next so that its
feature rows stay in the cache, the sums and squares accumulated straight into each plane's place.

:func:`variance_volume` is the whole computation for one window (the tests hold a plain float64
reference and compare it with the network's own ``grid_sample`` warp).
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from m3vsnet.runtime.engine import warpkernel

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
    """One source's feature map ``(C, h, w)`` laid out for bilinear sampling: one row of ``C`` values
    per pixel, channels last, behind a zero border (one pixel before, two after) so that taps off the
    map read zeros.  Sampling is a sparse product: an interpolation matrix with the four bilinear
    weights of each sample in its row, times the rows (:meth:`bilinear`)."""

    def __init__(self, features: np.ndarray):
        channels, height, width = features.shape
        padded = np.zeros((height + 3, width + 3, channels), np.float32)
        padded[1:height + 1, 1:width + 1] = features.transpose(1, 2, 0)
        self.rows = padded.reshape(-1, channels)
        self.row_stride = width + 3
        self.height, self.width, self.channels = height, width, channels
        self._taps = np.array([0, 1, self.row_stride, self.row_stride + 1], np.int32)

    def weights(self, x: np.ndarray, y: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The four bilinear weights (times ``scale``) ``(P, 4)`` float32 of each sample at finite pixel
        coordinates ``x``, ``y`` ``(P,)`` and the rows they weigh ``(P, 4)`` int32: one CSR matrix's
        ``data`` and ``indices``, four entries per row."""
        x = np.clip(x, -1.0, self.width, dtype=np.float32)
        y = np.clip(y, -1.0, self.height, dtype=np.float32)
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = x - x0
        fy = y - y0
        gx = 1 - fx
        gy = 1 - fy
        if scale != 1.0:
            fy *= np.float32(scale)
            gy *= np.float32(scale)
        count = len(x)
        weights = np.empty((count, 4), np.float32)
        np.multiply(gx, gy, out=weights[:, 0])
        np.multiply(fx, gy, out=weights[:, 1])
        np.multiply(gx, fy, out=weights[:, 2])
        np.multiply(fx, fy, out=weights[:, 3])
        base = y0.astype(np.int32)                 # integer arithmetic: exact for any map size
        base += 1
        base *= self.row_stride
        base += x0.astype(np.int32)
        base += 1
        return weights, base[:, None] + self._taps

    def bilinear(self, x: np.ndarray, y: np.ndarray, scale: float = 1.0) -> "scipy.sparse.csr_array":
        """The ``(P, rows)`` matrix of bilinear weights (times ``scale``) at finite pixel coordinates
        ``x``, ``y`` ``(P,)``."""
        import scipy.sparse

        weights, indices = self.weights(x, y, scale)
        count = len(weights)
        return scipy.sparse.csr_array((weights.ravel(), indices.ravel(), _row_starts(count)),
                                      shape=(count, len(self.rows)))

    def sample(self, x: np.ndarray, y: np.ndarray, scale: float = 1.0, out: np.ndarray | None = None) -> np.ndarray:
        """Bilinear samples ``(P, C)`` (float32, times ``scale``) at finite pixel coordinates ``x``, ``y``
        ``(P,)``; written into ``out`` (a C-contiguous float32 ``(P, C)`` buffer) when given.

        SciPy's CSR kernel itself (``csr_matvecs``) runs the product, as ``bilinear(x, y) @ rows`` does,
        without building the matrix object (its checks of the indices are a sizeable part of the volume) and into
        a reused buffer instead of fresh zeros: the same arithmetic, bit for bit."""
        csr_matvecs = _csr_matvecs()
        if csr_matvecs is None:
            samples = self.bilinear(x, y, scale) @ self.rows
            if out is None:
                return samples
            out[...] = samples
            return out
        weights, indices = self.weights(x, y, scale)
        count = len(weights)
        if out is None:
            out = np.zeros((count, self.channels), np.float32)
        else:
            out.fill(0.0)
        csr_matvecs(count, len(self.rows), self.channels, _row_starts(count), indices.ravel(), weights.ravel(),
                     self.rows.ravel(), out.ravel())
        return out


@functools.lru_cache(maxsize=1)
def _csr_matvecs():
    """SciPy's CSR x dense kernel (``Y += A X``), the one ``csr_array @ ndarray`` calls; None where a SciPy
    version does not have it under this name (then the public product runs).  SciPy is imported on the
    NumPy path's first use only (0.2 s that the fused kernel's runs do not pay)."""
    import scipy.sparse

    return getattr(getattr(scipy.sparse, "_sparsetools", None), "csr_matvecs", None)


@functools.lru_cache(maxsize=8)
def _row_starts(count: int) -> np.ndarray:
    """``indptr`` of a CSR matrix of ``count`` rows with 4 entries each."""
    starts = np.arange(0, 4 * count + 1, 4, dtype=np.int32)
    starts.flags.writeable = False
    return starts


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


#: Reference pixels per block of the plane loop (at most; blocks are whole rows of the window).  A run
#: of :data:`SOURCE_RUN` planes of a block (sums and squares, 2 x 8 MB) then stays in the cache: on a
#: 336x232 window of a 2400x1568 view 290 ns of CPU per voxel against 355-395 with blocks of 32768,
#: as fast as the whole 640x512 map (300-330 either way; 1 thread, DTU features).
BLOCK_PIXELS = 8192
#: Planes sampled from one source before the next: alternating sources plane by plane evicts each
#: one's feature rows from the cache, and the sampling slows down several times.
SOURCE_RUN = 8


def variance_volume(ref_features: np.ndarray, src_features: list[np.ndarray] | list[SourceFeatures],
                    proj_matrices: np.ndarray, depth_values: np.ndarray, window: Window | None = None,
                    threads: int = 1, buffer: np.ndarray | None = None, out: np.ndarray | None = None,
                    method: str = "auto") -> np.ndarray:
    """The variance volume ``(D, height, width, C)`` (float32; depth-major, channels last) of ``window``
    of the depth map.

    ``ref_features`` ``(C, h, w)``; ``src_features`` one ``(C, h, w)`` map (or prepared
    :class:`SourceFeatures`) per source; ``proj_matrices`` ``(N-1, 4, 4)`` at the depth map's scale;
    ``depth_values`` ``(D,)``; ``window`` defaults to the whole map.  ``threads`` > 1 splits the
    planes over threads (NumPy and SciPy's sparse product release the GIL).  ``buffer``, a flat
    float32 array of at least the volume's size, is written into instead of new memory: reusing it
    saves the first-touch page faults of a fresh volume.
    ``out``, a float32 array of the volume's shape whose channels are contiguous (any view: a strip of
    rows or columns of a larger window's volume, :func:`m3vsnet.runtime.engine.tiling.run_tiled`), is written
    into instead.  Every voxel's value depends only on its own pixel and plane, so a window's volume
    equals the same voxels of any window around it, bit for bit.  ``method``: ``"kernel"`` the fused
    Numba kernel (:mod:`m3vsnet.runtime.engine.warpkernel`), ``"numpy"`` the blocks of NumPy and SciPy
    below, ``"auto"`` the kernel where it is available; both give the same volume bit for bit.
    """
    channels, height, width = ref_features.shape
    window = window or Window(0, 0, width, height)
    sources = [s if isinstance(s, SourceFeatures) else SourceFeatures(np.asarray(s, np.float32)) for s in src_features]
    proj_matrices = np.asarray(proj_matrices, np.float32).reshape(-1, 4, 4)
    if len(sources) != len(proj_matrices) or not sources:
        raise ValueError(f"{len(sources)} source feature maps but {len(proj_matrices)} projection matrices")
    depth_values = np.asarray(depth_values, np.float32).reshape(-1)
    rows, cols = window.slices
    # every view's features are scaled by 1/sqrt(N): their squares sum to mean(f^2) directly
    views = len(sources) + 1
    scale = float(np.float32(1.0 / np.sqrt(views)))
    ref = np.ascontiguousarray(ref_features[:, rows, cols].reshape(channels, -1).T) * np.float32(scale)  # (P, C)
    ref_sq = ref * ref
    v, u = np.mgrid[window.y0:window.y0 + window.height, window.x0:window.x0 + window.width].astype(np.float32)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size, np.float32)])           # (3, P)
    rays = [np.ascontiguousarray(m[:3, :3] @ pixels) for m in proj_matrices]
    inv_views = np.float32(1.0 / views)
    volume = _output_volume((len(depth_values), window.height, window.width, channels), out, buffer)
    if _takes_kernel(method, sources):
        _kernel_volume(ref, ref_sq, sources, rays, proj_matrices, depth_values, scale, float(inv_views), volume,
                       threads)
        return volume
    _numpy_volume(ref, ref_sq, sources, rays, proj_matrices, depth_values, scale, inv_views, volume, window, threads)
    return volume


def _numpy_volume(ref: np.ndarray, ref_sq: np.ndarray, sources: list[SourceFeatures], rays: list[np.ndarray],
                  proj_matrices: np.ndarray, depth_values: np.ndarray, scale: float, inv_views: np.float32,
                  volume: np.ndarray, window: Window, threads: int) -> None:
    """:func:`variance_volume`'s NumPy path: ``volume`` filled block of rows by block, plane by plane."""
    channels = ref.shape[1]
    # blocks of whole rows: a block of each plane is a (rows, width, C) view of the volume, strided or not
    block_rows = max(1, BLOCK_PIXELS // window.width)
    blocks = [slice(r, min(r + block_rows, window.height)) for r in range(0, window.height, block_rows)]

    def planes(indices: range) -> None:
        block_size = min(block_rows, window.height) * window.width
        squares = np.empty((SOURCE_RUN, block_size, channels), np.float32)
        samples = np.empty((block_size, channels), np.float32)     # one block's warped features, reused
        for run in range(indices.start, indices.stop, SOURCE_RUN):
            run_planes = range(run, min(run + SOURCE_RUN, indices.stop))
            for block in blocks:
                pixels_of = slice(block.start * window.width, block.stop * window.width)
                n = pixels_of.stop - pixels_of.start
                block_shape = (block.stop - block.start, window.width, channels)
                ref_block = ref[pixels_of].reshape(block_shape)
                ref_sq_block = ref_sq[pixels_of].reshape(block_shape)
                # source by source over a run of planes: one source's feature rows stay in the cache
                for index, (source, proj, ray) in enumerate(zip(sources, proj_matrices, rays)):
                    for k, d in enumerate(run_planes):
                        total = volume[d, block]            # the sum, then the variance, in place
                        total_sq = squares[k, :n].reshape(block_shape)
                        x, y = _plane_coordinates(proj, ray[:, pixels_of], float(depth_values[d]))
                        warped = source.sample(x, y, scale, out=samples[:n]).reshape(block_shape)
                        if index == 0:
                            np.add(ref_block, warped, out=total)
                            warped *= warped
                            np.add(ref_sq_block, warped, out=total_sq)
                        else:
                            total += warped
                            warped *= warped
                            total_sq += warped
                for k, d in enumerate(run_planes):
                    total = volume[d, block]
                    total *= total                      # (sum f / sqrt N)^2 / N = mean(f)^2
                    total *= inv_views
                    np.subtract(squares[k, :n].reshape(block_shape), total, out=total)

    _over_planes(planes, len(depth_values), threads)


def _takes_kernel(method: str, sources: list[SourceFeatures]) -> bool:
    """Whether :func:`variance_volume` runs the fused kernel for ``method``: ``"kernel"`` (an error where it
    cannot run), ``"auto"`` where it is available and builds; sources of different sizes (never made by
    the engine) take the NumPy path."""
    if method not in ("auto", "kernel", "numpy"):
        raise ValueError(f"method must be auto, kernel or numpy, not {method!r}")
    if method == "numpy":
        return False
    if not warpkernel.available():
        if method == "kernel":
            raise RuntimeError(f"the fused cost volume kernel needs Numba (pip install numba) and "
                               f"{warpkernel.IMPLEMENTATION_VARIABLE} not set to numpy")
        return False
    if warpkernel.kernel() is None:  # Numba installed but the kernel cannot be built (one warning said why)
        if method == "kernel":
            raise RuntimeError("the fused cost volume kernel could not be built (see the warning)")
        return False
    return len({source.rows.shape for source in sources}) == 1


def _kernel_volume(ref: np.ndarray, ref_sq: np.ndarray, sources: list[SourceFeatures], rays: list[np.ndarray],
                   proj_matrices: np.ndarray, depth_values: np.ndarray, scale: float, inv_views: float,
                   volume: np.ndarray, threads: int) -> None:
    """Fill ``volume`` with the fused kernel (:func:`m3vsnet.runtime.engine.warpkernel.variance_planes`),
    its planes split over ``threads``."""
    rows = np.stack([source.rows for source in sources])
    strides = np.array([source.row_stride for source in sources], np.int64)
    sizes = np.array([[source.width, source.height] for source in sources], np.int64)
    ray_stack = np.ascontiguousarray(np.stack(rays))
    translations = np.ascontiguousarray(proj_matrices[:, :3, 3])

    def planes(indices: range) -> None:
        warpkernel.variance_planes(ref, ref_sq, rows, strides, sizes, ray_stack, translations, depth_values, indices,
                                   scale, inv_views, MIN_CAMERA_DEPTH, volume)

    _over_planes(planes, len(depth_values), threads)


def _output_volume(shape: tuple[int, int, int, int], out: np.ndarray | None, buffer: np.ndarray | None
                   ) -> np.ndarray:
    """Where a volume of ``shape`` is written: ``out`` (checked), else the start of ``buffer`` when it
    is a large enough flat float32 array, else new memory."""
    size = int(np.prod(shape))
    if out is not None:
        if out.shape != shape or out.dtype != np.float32 or out.strides[-1] != out.itemsize:
            raise ValueError(f"out must be a float32 {shape} array with contiguous channels, not {out.dtype} {out.shape}")
        return out
    if buffer is not None and buffer.dtype == np.float32 and buffer.ndim == 1 and buffer.size >= size:
        return buffer[:size].reshape(shape)
    return np.empty(shape, np.float32)


def _over_planes(planes, count: int, threads: int) -> None:
    """Call ``planes(range)`` over ``range(count)``: at once, or split in ``threads`` contiguous ranges."""
    if threads <= 1 or count < 2:
        planes(range(count))
    else:
        bounds = np.linspace(0, count, min(threads, count) + 1).round().astype(int)
        with ThreadPoolExecutor(max_workers=len(bounds) - 1) as pool:
            list(pool.map(planes, [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]))
