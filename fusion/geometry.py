"""Per-view geometry of fusion: pixels lifted to world points, and normals from a depth map."""

from __future__ import annotations

import cv2
import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera

#: Largest relative depth step between neighbours that still counts as one surface for normals.
NORMAL_DEPTH_STEP = 0.05


def pixel_rays(cam: Camera, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame rays ``K^-1 (u, v, 1)`` (z = 1) of pixels, as float32 x, y planes and the z of 1."""
    inv_k = np.linalg.inv(cam.intrinsic)
    u, v = cols.astype(np.float32), rows.astype(np.float32)
    x = np.float32(inv_k[0, 0]) * u + np.float32(inv_k[0, 1]) * v + np.float32(inv_k[0, 2])
    y = np.float32(inv_k[1, 1]) * v + np.float32(inv_k[1, 2])
    return x, y, np.ones_like(x)


def lift_pixels(cam: Camera, rows: np.ndarray, cols: np.ndarray, depth: np.ndarray,
                out: np.ndarray | None = None) -> np.ndarray:
    """World points ``(N, 3)`` float32 of pixels at the given depths (float32 arithmetic, planar),
    written into ``out`` when given."""
    x, y, _ = pixel_rays(cam, rows, cols)
    depth = depth.astype(np.float32)
    cam_x, cam_y = x * depth, y * depth
    rotation = cam.rotation.astype(np.float32)
    shifted = [cam_x - np.float32(cam.translation[0]), cam_y - np.float32(cam.translation[1]),
               depth - np.float32(cam.translation[2])]
    world = np.empty((depth.size, 3), np.float32) if out is None else out
    for axis in range(3):  # X = R^T (x_cam - t)
        world[:, axis] = rotation[0, axis] * shifted[0] + rotation[1, axis] * shifted[1] + rotation[2, axis] * shifted[2]
    return world


def depth_normals(depth: np.ndarray, cam: Camera, rows: np.ndarray | None = None,
                  cols: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
    """World-frame unit normals ``(N, 3)`` of pixels ``(rows, cols)`` of a depth map (all pixels when
    not given, in row-major order), oriented toward the camera; written into ``out`` when given.

    The normal is the cross product of the back-projected surface's tangents ``dP/du x dP/dv`` with
    ``P(u, v) = d(u, v) K^-1 (u, v, 1)``.  In closed form, with ``r_u, r_v, r_0`` the columns of
    ``K^-1``: ``dP/du x dP/dv = d (d_u A + d_v B + (u d_u + v d_v + d) C)``, ``A = r_0 x r_v``,
    ``B = r_u x r_0``, ``C = r_u x r_v``, and its dot product with the viewing ray is ``d^2 det K^-1 > 0``,
    so its negative faces the camera.  The depth derivatives ``d_u, d_v`` are differences to the
    neighbours on the same surface (valid depth, relative step under :data:`NORMAL_DEPTH_STEP`):
    central where both exist, one-sided otherwise, zero where neither does (a pixel with no
    neighbours gets the normal facing the camera's optical axis).
    """
    height, width = depth.shape
    if rows is None or cols is None:
        rows, cols = np.divmod(np.arange(height * width), width)
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    # A border of zeros stands for the neighbours outside the map: a zero depth is never on the same
    # surface (the step limit below is then 0), so no pixel needs an in-the-map test or a clamp.
    padded = cv2.copyMakeBorder(np.ascontiguousarray(depth, dtype=np.float32), 1, 1, 1, 1, cv2.BORDER_CONSTANT,
                                value=0).reshape(-1)
    index = rows + 1
    index *= width + 2
    index += cols
    index += 1
    center = padded[index]
    step_limit = np.float32(NORMAL_DEPTH_STEP)
    count = center.size
    difference, limit, same = np.empty(count, np.float32), np.empty(count, np.float32), np.empty(count, bool)

    def derivative(step: int) -> np.ndarray:
        """Depth derivative along a flat-index step (1: columns, width + 2: rows) at the chosen pixels,
        from their neighbours gathered there (not over the whole map)."""
        total = np.zeros(count, np.float32)
        used = np.zeros(count, np.float32)
        for neighbor_index, forward in ((index + step, True), (index - step, False)):
            neighbor = padded[neighbor_index]
            if forward:
                np.subtract(neighbor, center, out=difference)
            else:
                np.subtract(center, neighbor, out=difference)
            # valid depths on both sides (0 or less is invalid: the limit is then at most 0, nothing is below it)
            np.minimum(center, neighbor, out=limit)
            np.multiply(limit, step_limit, out=limit)
            with np.errstate(invalid="ignore"):
                np.less(np.abs(difference, out=neighbor), limit, out=same)
            np.add(total, difference, out=total, where=same)
            used += same
        np.maximum(used, np.float32(1), out=used)
        total /= used
        return total

    d_u = derivative(1)
    d_v = derivative(width + 2)
    inv_k = np.linalg.inv(cam.intrinsic)
    r_u, r_v, r_0 = inv_k[:, 0], inv_k[:, 1], inv_k[:, 2]
    # Constant vectors, turned to the world frame once (n_world = R^T n_camera).
    a, b, c = (cam.rotation.T @ np.cross(*pair) for pair in ((r_0, r_v), (r_u, r_0), (r_u, r_v)))
    s = cols.astype(np.float32)
    s *= d_u
    s += rows.astype(np.float32) * d_v
    s += center
    planes = np.empty((3, count), np.float32)
    for axis in range(3):
        plane = planes[axis]
        np.multiply(np.float32(a[axis]), d_u, out=plane)
        plane += np.float32(b[axis]) * d_v
        plane += np.float32(c[axis]) * s
        np.negative(plane, out=plane)
    squared = np.square(planes[0])
    squared += np.square(planes[1])
    squared += np.square(planes[2])
    inverse_length = np.divide(np.float32(1.0), np.maximum(np.sqrt(squared, out=squared), np.float32(1e-30),
                                                           out=squared), out=squared)
    normals = np.empty((count, 3), np.float32) if out is None else out
    for axis in range(3):
        np.multiply(planes[axis], inverse_length, out=normals[:, axis])
    return normals
