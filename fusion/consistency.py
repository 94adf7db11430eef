"""Photometric and geometric-consistency filtering of depth maps, vectorised over whole images.

The geometric check (the MVSNet-family rule, see REFERENCE.md): every reference pixel ``p`` with
depth ``d`` is lifted to 3-D, projected into a source view at ``p_s``, the source depth ``d_s`` is
sampled there bilinearly, and the source point ``(p_s, d_s)`` is projected back into the reference
at ``p'`` with depth ``d'``.  The pixel is consistent with that source when
``|p' - p| < geo_pixel`` (pixels of the reference depth map) and ``|d' - d| / d < geo_depth``.
A pixel is kept when its confidence is above the photometric threshold and it is consistent with
at least ``geo_views`` sources; its fused depth is the mean of ``d`` and the consistent ``d'``.

Conventions are those of :mod:`m3vsnet.runtime.cameras` (pixel centres at integer coordinates);
the cameras here are the cameras *of the depth maps* (the 1/4 cameras of a run folder).

How it is computed: only candidate pixels (valid depth, confident) are processed, as one flat
array per view pair.  A pixel ``(u, v)`` with depth ``d`` is the homogeneous 3-D point
``d * (u, v, 1, 1/d)``, so the map from reference ``(u, v, 1/d)`` to source ``(u_s, v_s, 1/d_s)``
is a single 4x4 projective transform (``cv2.perspectiveTransform``, double precision inside);
the source depth is sampled with ``cv2.remap`` (bilinear, zero outside the image).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m3vsnet.runtime.cameras import Camera

#: cv2.remap takes maps of fewer than 32767 rows; flat pixel lists are laid out in rows this long.
_REMAP_ROW = 1024


@dataclass
class ConsistencyResult:
    """The outcome of filtering one reference depth map (all arrays ``(H, W)``)."""

    mask: np.ndarray            #: bool, pixels kept (photometric and geometric)
    fused_depth: np.ndarray     #: float32, mean of the reference and consistent reprojected depths (0 elsewhere)
    consistent_views: np.ndarray  #: int16, the number of sources each pixel agrees with
    photometric_mask: np.ndarray  #: bool, valid depth and confidence above the threshold


def valid_depth_mask(depth: np.ndarray) -> np.ndarray:
    """Pixels whose depth is a finite positive number."""
    return np.isfinite(depth) & (depth > 0)


def photometric_mask(depth: np.ndarray, confidence: np.ndarray | None, threshold: float) -> np.ndarray:
    """Valid depth and (when a confidence map is given) confidence strictly above ``threshold``."""
    mask = valid_depth_mask(depth)
    if confidence is not None:
        mask &= np.nan_to_num(confidence, nan=-np.inf) > threshold
    return mask


def inverse_depth_transform(from_cam: Camera, to_cam: Camera) -> np.ndarray:
    """4x4 projective map from ``(u, v, 1/d)`` in ``from_cam`` to ``(u', v', 1/d')`` in ``to_cam``.

    ``M = P_to inv(P_from)`` maps ``d (u, v, 1, 1/d)`` to ``d' (u', v', 1, 1/d')``; swapping the
    last two columns and rows makes it act on ``(u, v, 1/d, 1)`` with output ``(.., .., .., w)``
    whose perspective division gives ``(u', v', 1/d')``.
    """
    relative = to_cam.projection @ np.linalg.inv(from_cam.projection)
    order = [0, 1, 3, 2]
    return relative[np.ix_(order, order)]


def _as_remap_rows(values: np.ndarray, count: int) -> np.ndarray:
    """Pad a flat ``(count, C)`` float32 array to ``(rows, _REMAP_ROW, C)`` for OpenCV."""
    rows = -(-count // _REMAP_ROW)
    padded = np.zeros((rows * _REMAP_ROW,) + values.shape[1:], dtype=np.float32)
    padded[:count] = values
    return padded.reshape((rows, _REMAP_ROW) + values.shape[1:])


def reproject_pixels(ref_points: np.ndarray, ref_cam: Camera, src_depth: np.ndarray,
                     src_cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Round trip of reference pixels through one source depth map.

    ``ref_points`` is ``(rows, _REMAP_ROW, 3)`` float32 of ``(u, v, 1/d)``.  Returns the
    reprojected reference pixels ``(rows, cols, 2)``, the reprojected inverse depth
    ``(rows, cols)`` and a bool ``(rows, cols)`` that is False where the round trip is undefined
    (behind a camera, outside the source image, no source depth).
    """
    forward = cv2.perspectiveTransform(ref_points, inverse_depth_transform(ref_cam, src_cam))
    in_front = forward[..., 2] > 0
    src_pixels = np.ascontiguousarray(forward[..., :2])
    sampled = cv2.remap(src_depth, src_pixels, None, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    defined = in_front & (sampled > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        forward[..., 2] = np.where(defined, 1.0 / sampled, 0.0)
    back = cv2.perspectiveTransform(forward, inverse_depth_transform(src_cam, ref_cam))
    defined &= back[..., 2] > 0
    return back[..., :2], back[..., 2], defined


def filter_depth_map(ref_depth: np.ndarray, ref_cam: Camera, sources: list[tuple[np.ndarray, Camera]],
                     confidence: np.ndarray | None = None, photometric: float = 0.8, geo_pixel: float = 1.0,
                     geo_depth: float = 0.01, geo_views: int = 3) -> ConsistencyResult:
    """Photometric and geometric filter of one reference depth map against its source depth maps.

    ``sources`` is a list of ``(depth (H_s, W_s) float32, camera of that depth map)``.
    """
    ref_depth = np.ascontiguousarray(ref_depth, dtype=np.float32)
    height, width = ref_depth.shape
    photo = photometric_mask(ref_depth, confidence, photometric)
    flat_index = np.flatnonzero(photo)
    count = flat_index.size
    consistent = np.zeros(count, dtype=np.int16)
    depth_sum = np.zeros(count, dtype=np.float64)
    if count:
        depths = ref_depth.ravel()[flat_index]
        rows, cols = np.divmod(flat_index, width)
        ref_flat = np.stack([cols.astype(np.float32), rows.astype(np.float32),
                             (1.0 / depths).astype(np.float32)], axis=-1)
        ref_points = _as_remap_rows(ref_flat, count)
        depths_grid = _as_remap_rows(depths[:, None], count)[..., 0]
        pixel_limit = np.float32(geo_pixel) ** 2
        for src_depth, src_cam in sources:
            src_depth = np.ascontiguousarray(np.nan_to_num(src_depth, nan=0.0, posinf=0.0, neginf=0.0),
                                             dtype=np.float32)
            pixels, inv_depth, defined = reproject_pixels(ref_points, ref_cam, src_depth, src_cam)
            error2 = (pixels[..., 0] - ref_points[..., 0]) ** 2 + (pixels[..., 1] - ref_points[..., 1]) ** 2
            with np.errstate(divide="ignore", invalid="ignore"):
                reprojected = np.where(defined, 1.0 / inv_depth, 0.0).astype(np.float32)
                relative = np.abs(reprojected - depths_grid) / depths_grid
            agree = (defined & (error2 < pixel_limit) & (relative < geo_depth)).ravel()[:count]
            consistent += agree
            depth_sum += np.where(agree, reprojected.ravel()[:count], 0.0)
        keep = consistent >= geo_views
        fused = ((depth_sum + depths) / (consistent + 1.0)).astype(np.float32)
    else:
        keep = np.zeros(0, dtype=bool)
        fused = np.zeros(0, dtype=np.float32)
    mask = np.zeros(height * width, dtype=bool)
    mask[flat_index[keep]] = True
    fused_depth = np.zeros(height * width, dtype=np.float32)
    fused_depth[flat_index[keep]] = fused[keep]
    views = np.zeros(height * width, dtype=np.int16)
    views[flat_index] = consistent
    return ConsistencyResult(mask.reshape(height, width), fused_depth.reshape(height, width),
                             views.reshape(height, width), photo)
