"""What the layouts that carry no depth range and no view selection share: both come from a bound of the
scene (a sphere or a box that holds what the cameras look at) and, where the layout has them, sparse points.

* **Depth range** of a view from a bound: the distances along the view's axis (camera z) to the bound's
  near and far sides, the near one clipped positive (:data:`NEAR_FRACTION` of the far one) when the camera
  sits inside the bound (:func:`sphere_depth_range`, :func:`box_depth_range`).
* A bound that a camera looks at from outside (:func:`outside_bound`) is an object's: its range is wide
  because the camera stands near the bound, not because the scene is deep, and the views' cameras say so
  (``Camera.range_bound``: ``--depth-sampling auto`` samples them linearly).
* **Sources**: MVSNet's triangulation-angle score (:mod:`m3vsnet.runtime.geometry.selection`) summed over
  sample points of the bound (a regular grid inside it, :func:`sphere_samples`, :func:`box_samples`) or
  over the layout's sparse points, each point counted for a pair of views when it projects inside both
  images in front of both cameras (:func:`point_view_selection`).
"""

from __future__ import annotations

import numpy as np

from m3vsnet.runtime.formats.pairfile import Pairs
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.geometry.selection import triangulation_score

#: Where the near end of a depth range is clipped when the camera is inside the bound (share of the far end).
NEAR_FRACTION = 0.01
#: Sample points per axis of the grid a bound's view selection counts over.
GRID_SIDE = 24
#: Sources kept per view (as COLMAP conversion keeps them).
MAX_SOURCES = 10


def sphere_depth_range(cam: Camera, centre: np.ndarray, radius: float) -> tuple[float, float] | None:
    """``(near, far)`` of a sphere along the camera's axis; None when it lies wholly behind the camera."""
    depth = float((cam.rotation @ np.asarray(centre, np.float64) + cam.translation)[2])
    return _clipped(depth - radius, depth + radius)


def box_depth_range(cam: Camera, low: np.ndarray, high: np.ndarray) -> tuple[float, float] | None:
    """``(near, far)`` of an axis-aligned box ``low..high`` along the camera's axis (its corners' depths);
    None when it lies wholly behind the camera."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
    depths = (corners @ cam.rotation.T + cam.translation)[:, 2]
    return _clipped(float(depths.min()), float(depths.max()))


def outside_bound(point: np.ndarray, box: tuple[np.ndarray, np.ndarray] | None = None,
                  sphere: tuple[np.ndarray, float] | None = None) -> bool:
    """Whether ``point`` (a camera centre) lies outside the ``box`` ``(low, high)`` or the ``sphere``
    ``(centre, radius)``: a camera that looks at the bound from outside (an object inside it), not one the
    bounded scene surrounds."""
    point = np.asarray(point, np.float64)
    if box is not None:
        return bool(np.any(point < np.asarray(box[0])) or np.any(point > np.asarray(box[1])))
    centre, radius = sphere
    return float(np.linalg.norm(point - np.asarray(centre, np.float64))) > radius


def box_coverage(cam: Camera, size: tuple[int, int], low: np.ndarray, high: np.ndarray) -> float:
    """How much of a ``(width, height)`` image the box ``low..high`` fills: the larger share of the image's
    width or height its projected corners span, clipped to the image (0: out of view; 1 when a corner lies
    behind the camera, which then stands inside or beside the box)."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
    pixels, depth = cam.project(corners)
    if np.any(depth <= 0):
        return 1.0
    width, height = size
    xs = np.clip(pixels[:, 0], 0, width)
    ys = np.clip(pixels[:, 1], 0, height)
    return float(max((xs.max() - xs.min()) / width, (ys.max() - ys.min()) / height))


def _clipped(near: float, far: float) -> tuple[float, float] | None:
    if not far > 0:
        return None
    return max(near, NEAR_FRACTION * far), far


def sphere_samples(centre: np.ndarray, radius: float, side: int = GRID_SIDE) -> np.ndarray:
    """The points of a regular ``side``-per-axis grid over the sphere's cube that lie inside the sphere."""
    axis = (np.arange(side) + 0.5) / side * 2 - 1
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.asarray(centre, np.float64) + radius * grid[np.linalg.norm(grid, axis=1) <= 1]


def box_samples(low: np.ndarray, high: np.ndarray, side: int = GRID_SIDE) -> np.ndarray:
    """The points of a regular ``side``-per-axis grid inside the box ``low..high``."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    axis = (np.arange(side) + 0.5) / side
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return low + grid * (high - low)


def visible(cam: Camera, size: tuple[int, int], points: np.ndarray) -> np.ndarray:
    """Which points project inside the ``(width, height)`` image, in front of the camera (boolean ``(P,)``)."""
    pixels, depth = cam.project(points)
    width, height = size
    with np.errstate(invalid="ignore"):
        return ((depth > 0) & (pixels[:, 0] >= -0.5) & (pixels[:, 0] <= width - 0.5)
                & (pixels[:, 1] >= -0.5) & (pixels[:, 1] <= height - 0.5))


def point_view_selection(cams: dict[int, Camera], sizes: dict[int, tuple[int, int]], points: np.ndarray,
                         max_sources: int = MAX_SOURCES) -> Pairs:
    """pair.txt entries: for each view, the others ranked by MVSNet's score summed over the points both
    see (:func:`visible`), best first, at most ``max_sources``, those with a zero score left out."""
    seen = {i: visible(cam, sizes[i], points) for i, cam in cams.items()}
    pairs: Pairs = {}
    for ref, cam in cams.items():
        scores = []
        for src, src_cam in cams.items():
            both = seen[ref] & seen[src]
            if src == ref or not both.any():
                continue
            score = triangulation_score(cam.center - points[both], src_cam.center - points[both])
            if score > 0:
                scores.append((src, score))
        scores.sort(key=lambda item: -item[1])
        pairs[ref] = scores[:max_sources]
    return pairs
