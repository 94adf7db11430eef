"""Photometric and geometric-consistency filtering of depth maps, vectorised over whole images.

The geometric check (the rule of MVSNet and its successors): every reference pixel ``p`` with
depth ``d`` is lifted to 3-D, projected into a source view at ``p_s``, the source depth ``d_s`` is
sampled there bilinearly, and the source point ``(p_s, d_s)`` is projected back into the reference
at ``p'`` with depth ``d'``.  The pixel is consistent with that source when
``|p' - p| < geo_pixel`` (pixels of the reference depth map) and ``|d' - d| / d < geo_depth``.
A pixel is kept when its confidence is above the photometric threshold and it is consistent with
at least ``geo_views`` sources; its fused depth is the mean of ``d`` and the consistent ``d'``.

Conventions are those of :mod:`m3vsnet.runtime.geometry.cameras` (pixel centres at integer coordinates);
the cameras here are the cameras *of the depth maps* (the 1/4 cameras of a run folder).

How it is computed: only candidate pixels (valid depth, confident) are processed, as one flat
array per view pair.  A pixel ``(u, v)`` with depth ``d`` is the homogeneous 3-D point
``d * (u, v, 1, 1/d)``, so the map from reference ``(u, v, 1/d)`` to source ``(u_s, v_s, 1/d_s)``
is a single 4x4 projective transform, applied as one float32 matrix product to the ``(4, N)``
matrix of homogeneous pixels; the source depth is sampled with ``cv2.remap`` (bilinear, zero
outside the image).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera

#: Index of a 4x4 matrix with its last two rows and columns swapped (made once: np.ix_ costs microseconds).
_SWAP_LAST_TWO = np.ix_([0, 1, 3, 2], [0, 1, 3, 2])
#: Rows of an inverse-depth transform that carry information (row 2 is ``(0, 0, 1, 0)``).
_ROWS_UVD = [0, 1, 3]
#: cv2.remap takes maps of fewer than 32767 rows; flat pixel lists are laid out in rows this long.
_REMAP_ROW = 1024


@dataclass
class ConsistencyResult:
    """The outcome of filtering one reference depth map.

    Fusion needs only the kept pixels' flat indices and depths; the full ``(H, W)`` maps are built
    from them on first use.
    """

    shape: tuple[int, int]      #: (H, W) of the reference depth map
    photometric_mask: np.ndarray  #: bool (H, W), valid depth and confidence above the threshold
    kept_index: np.ndarray      #: int64, flat (row-major) indices of the kept pixels, ascending
    kept_depth: np.ndarray      #: float32, their fused depths
    candidate_index: np.ndarray  #: int64, flat indices of the photometric candidates, ascending
    candidate_views: np.ndarray  #: int16, the number of sources each candidate agrees with
    kept_rows: np.ndarray       #: int64, rows of the kept pixels (``kept_index // W``)
    kept_cols: np.ndarray       #: int64, their columns (``kept_index % W``)
    #: bool (S, K) or None: source ``s`` (in the order given) agreed with kept pixel ``k``; recorded only
    #: when asked for (``record_agreement``)
    kept_agreement: np.ndarray | None = None

    def _image(self, index: np.ndarray, values, dtype) -> np.ndarray:
        image = np.zeros(self.shape[0] * self.shape[1], dtype)
        image[index] = values
        return image.reshape(self.shape)

    @property
    def mask(self) -> np.ndarray:
        """bool (H, W), pixels kept (photometric and geometric)."""
        return self._image(self.kept_index, True, bool)

    @property
    def fused_depth(self) -> np.ndarray:
        """float32 (H, W), mean of the reference and consistent reprojected depths (0 elsewhere)."""
        return self._image(self.kept_index, self.kept_depth, np.float32)

    @property
    def consistent_views(self) -> np.ndarray:
        """int16 (H, W), the number of sources each pixel agrees with."""
        return self._image(self.candidate_index, self.candidate_views, np.int16)


def valid_depth_mask(depth: np.ndarray) -> np.ndarray:
    """Pixels whose depth is a finite positive number."""
    return np.isfinite(depth) & (depth > 0)


def clean_depth(depth: np.ndarray) -> np.ndarray:
    """Depth as contiguous float32 with 0 wherever it is not a finite positive number (no copy if already so)."""
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    valid = valid_depth_mask(depth)
    if valid.all() or not (~valid & (depth != 0)).any():
        return depth
    return np.where(valid, depth, np.float32(0))


def photometric_mask(depth: np.ndarray, confidence: np.ndarray | None, threshold: float) -> np.ndarray:
    """Valid depth and (when a confidence map is given) confidence strictly above ``threshold``
    (a NaN confidence is never above it)."""
    mask = valid_depth_mask(depth)
    if confidence is not None:
        mask &= np.asarray(confidence) > threshold
    return mask


@dataclass(frozen=True, eq=False)  # compared by identity: its fields are arrays
class ProjectedCamera:
    """A camera's 4x4 projection and its inverse (float64), computed once per view.

    :func:`filter_depth_map` takes these in place of cameras, so that a caller filtering many views
    against each other (fusion) inverts each view's projection once instead of once per view pair.
    """

    projection: np.ndarray
    inverse: np.ndarray

    @classmethod
    def of(cls, camera: "Camera | ProjectedCamera") -> "ProjectedCamera":
        if isinstance(camera, ProjectedCamera):
            return camera
        projection = camera.projection
        return cls(projection, np.linalg.inv(projection))


def inverse_depth_transform(to_projection: np.ndarray, from_inverse: np.ndarray) -> np.ndarray:
    """4x4 projective map from ``(u, v, 1/d)`` in one camera to ``(u', v', 1/d')`` in another, from the
    target's 4x4 projection and the inverse of the origin's.

    ``M = P_to inv(P_from)`` maps ``d (u, v, 1, 1/d)`` to ``d' (u', v', 1, 1/d')``; swapping the
    last two columns and rows makes it act on ``(u, v, 1/d, 1)`` with output ``(.., .., .., w)``
    whose perspective division gives ``(u', v', 1/d')``.
    """
    return (to_projection @ from_inverse)[_SWAP_LAST_TWO]


def _padded_length(count: int) -> int:
    """Length of flat pixel lists laid out as ``(rows, _REMAP_ROW)`` for cv2.remap (fewer than 32767 rows)."""
    return -(-count // _REMAP_ROW) * _REMAP_ROW


class FilterWorkspace:
    """Buffers of :func:`filter_depth_map`, kept from call to call.

    Filtering every view of a run with one workspace allocates its buffers once, at the largest
    view's size, instead of several MB of fresh memory per view and per pair (on this project's
    VM, faulting fresh pages in cost up to a fifth of the filter's time).
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def take(self, name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        """An uninitialised C-contiguous array ``shape`` of ``dtype``: the named buffer, grown when too small."""
        size = int(np.prod(shape))
        buffer = self._buffers.get(name)
        if buffer is None or buffer.dtype != dtype or buffer.size < size:
            buffer = self._buffers[name] = np.empty(size, dtype)
        return buffer[:size].reshape(shape)


class _PairGeometry:
    """Buffers for the round trips of one reference view's candidate pixels through its sources.

    ``ref`` holds the homogeneous reference pixels ``(u, v, 1/d, 1)`` as a ``(4, P)`` float32 matrix,
    so each projective map is one small matrix product; the other buffers are reused for every
    source, and every step writes into them in place (no temporaries of ``P`` values per step).
    """

    def __init__(self, cols: np.ndarray, rows: np.ndarray, depths: np.ndarray, workspace: FilterWorkspace):
        count = depths.size
        length = _padded_length(count)
        self.count, self.shape = count, (length // _REMAP_ROW, _REMAP_ROW)
        take = workspace.take
        self.ref = take("ref", (4, length), np.float32)
        for row, values in enumerate((cols, rows, 1.0 / depths.astype(np.float64))):
            self.ref[row, :count] = values
            self.ref[row, count:] = values[0]  # padding copies a real pixel: nothing undefined is computed
        self.ref[3] = 1.0
        self.depth = take("depth", (length,), np.float32)
        self.depth[:count] = depths
        self.depth[count:] = depths[0]
        # Only rows 0, 1 and 3 of each map are computed: row 2 just copies the inverse depth.
        self.forward = take("forward", (3, length), np.float32)
        self.src = take("src", (4, length), np.float32)
        self.src[3] = 1.0
        self.sampled = take("sampled", self.shape, np.float32)
        self.in_front = take("in_front", (length,), bool)
        self.back = take("back", (3, length), np.float32)
        self.back_depth = take("back_depth", (length,), np.float32)

    def round_trip(self, forward: np.ndarray, src_depth: np.ndarray,
                   backward: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Reference pixels -> source (sample its depth) -> reference, with ``forward`` and ``backward``
        the float32 rows 0, 1, 3 of :func:`inverse_depth_transform` there and back.

        Returns flat ``(P,)`` arrays: reprojected ``u'``, ``v'``, depth ``d'`` (NaN where nothing was
        sampled: outside the source image or no source depth) and a bool that is False where the
        pixel is behind the source camera.  The arrays are the object's buffers, valid until the next call.
        """
        np.matmul(forward, self.ref, out=self.forward)
        numerator_u, numerator_v, denominator = self.forward
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(numerator_u, denominator, out=self.src[0])
            np.divide(numerator_v, denominator, out=self.src[1])
            sampled = cv2.remap(src_depth, self.src[0].reshape(self.shape), self.src[1].reshape(self.shape),
                                dst=self.sampled, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0).reshape(-1)
            np.greater(denominator, 0, out=self.in_front)
            np.divide(np.float32(1.0), sampled, out=self.src[2])
            np.matmul(backward, self.src, out=self.back)
            back_u, back_v, back_denominator = self.back
            # The third row of the back map is exactly 1/sampled, so d' = denominator * sampled.  Where
            # nothing was sampled (0: outside the image or no source depth) 1/sampled is inf and d'
            # is NaN, which fails every later comparison; only "in front of the source" needs a test.
            np.multiply(back_denominator, sampled, out=self.back_depth)
            np.divide(back_u, back_denominator, out=back_u)
            np.divide(back_v, back_denominator, out=back_v)
            return back_u, back_v, self.back_depth, self.in_front


def _round_trip_rows(to_projection: np.ndarray, from_inverse: np.ndarray) -> np.ndarray:
    """Rows 0, 1, 3 of :func:`inverse_depth_transform`, float32: what :meth:`_PairGeometry.round_trip` takes."""
    return inverse_depth_transform(to_projection, from_inverse)[_ROWS_UVD].astype(np.float32)


def _count_dtype(sources: int) -> type:
    """The narrowest counter of agreeing sources: uint8 adds the uint8 view of a bool mask in one SIMD pass."""
    return np.uint8 if sources < 256 else np.int16


def filter_depth_map(ref_depth: np.ndarray, ref_cam: Camera | ProjectedCamera,
                     sources: list[tuple[np.ndarray, Camera | ProjectedCamera]], confidence: np.ndarray | None = None,
                     photometric: float = 0.8, geo_pixel: float = 1.0, geo_depth: float = 0.01, geo_views: int = 3,
                     inputs_clean: bool = False, workspace: FilterWorkspace | None = None,
                     record_agreement: bool = False) -> ConsistencyResult:
    """Photometric and geometric filter of one reference depth map against its source depth maps.

    ``sources`` is a list of ``(depth (H_s, W_s), camera of that depth map)``; the cameras may be
    :class:`ProjectedCamera` (projections inverted once by the caller).  ``inputs_clean=True``
    promises that every depth map already went through :func:`clean_depth` (saves a pass per pair).
    ``workspace`` lends the buffers (one for many calls saves allocating them each time).
    ``record_agreement=True`` also returns which sources agreed with each kept pixel (``kept_agreement``).
    """
    if not inputs_clean:
        ref_depth = clean_depth(ref_depth)
        sources = [(clean_depth(depth), cam) for depth, cam in sources]
    height, width = ref_depth.shape
    photo = photometric_mask(ref_depth, confidence, photometric)
    flat_index = np.flatnonzero(photo)
    count = flat_index.size
    if not count:
        empty = np.zeros(0, dtype=np.int64)
        return ConsistencyResult((height, width), photo, empty, np.zeros(0, np.float32), flat_index,
                                 np.zeros(0, np.int16), empty, empty,
                                 np.zeros((len(sources), 0), bool) if record_agreement else None)
    depths = ref_depth.ravel()[flat_index]
    rows, cols = np.divmod(flat_index, width)
    workspace = workspace or FilterWorkspace()
    pairs = _PairGeometry(cols, rows, depths, workspace)
    grid = pairs.shape
    # Over the padded length (the padding repeats a real pixel and is cut off at the end), as 2-D
    # grids for OpenCV, which would read a 1-D array of up to 4 numbers as a scalar.
    u, v, d = pairs.ref[0], pairs.ref[1], pairs.depth.reshape(grid)
    depth_limit = np.multiply(np.float32(geo_depth), d, out=workspace.take("depth_limit", grid, np.float32))
    ref = ProjectedCamera.of(ref_cam)
    consistent = workspace.take("consistent", grid, _count_dtype(len(sources)))
    consistent[:] = 0
    depth_sum = workspace.take("depth_sum", grid, np.float32)
    depth_sum[:] = 0
    agree = workspace.take("agree", grid, bool)
    agree_bytes = agree.view(np.uint8)  # 0/1, what OpenCV's masks and the uint8 counter take
    close = workspace.take("close", grid, bool)
    distance = workspace.take("distance", grid, np.float32)
    agreement = np.empty((len(sources), count), bool) if record_agreement else None
    for source_number, (src_depth, src_cam) in enumerate(sources):
        src = ProjectedCamera.of(src_cam)
        back_u, back_v, back_d, in_front = pairs.round_trip(
            _round_trip_rows(src.projection, ref.inverse), src_depth, _round_trip_rows(ref.projection, src.inverse))
        with np.errstate(invalid="ignore"):
            np.subtract(back_u, u, out=back_u)
            np.subtract(back_v, v, out=back_v)
            np.less(cv2.magnitude(back_u.reshape(grid), back_v.reshape(grid), magnitude=distance), geo_pixel,
                    out=agree)
            agree &= in_front.reshape(grid)
            np.less(cv2.absdiff(back_d.reshape(grid), d, dst=distance), depth_limit, out=close)
            agree &= close
        if consistent.dtype == np.uint8:
            np.add(consistent, agree_bytes, out=consistent)
        else:
            consistent += agree
        # The reprojected depths of the agreeing sources (one masked pass; back_d is NaN elsewhere).
        cv2.add(depth_sum, back_d.reshape(grid), dst=depth_sum, mask=agree_bytes)
        if agreement is not None:
            agreement[source_number] = agree.reshape(-1)[:count]
    consistent = consistent.reshape(-1)[:count].astype(np.int16)
    depth_sum = depth_sum.reshape(-1)[:count]  # (a view of the workspace: used up below)
    keep = consistent >= geo_views
    kept = flat_index[keep]
    kept_depth = ((depth_sum[keep] + depths[keep]) / (consistent[keep] + 1.0)).astype(np.float32)
    return ConsistencyResult((height, width), photo, kept, kept_depth, flat_index, consistent, rows[keep], cols[keep],
                             None if agreement is None else agreement[:, keep])
