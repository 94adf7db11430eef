"""What a converted COLMAP scene is made of: each view's depth range from the sparse points it observes,
and source views ranked by MVSNet's triangulation-angle score (the recipe of ``colmap2mvsnet``):

* each view's depth range is the 1st..99th percentile of the depths of the sparse points it
  observes, widened by a margin (:func:`depth_range`);
* source views are ranked by a triangulation-angle score summed over shared points,
  ``exp(-(theta - theta0)^2 / (2 sigma^2))`` with ``sigma1`` for ``theta <= theta0`` and
  ``sigma2`` above (:func:`view_selection_scores`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The score and the percentile rule live in geometry (every layout shares them); re-exported here.
from m3vsnet.runtime.geometry.selection import (SIGMA1_DEG, SIGMA2_DEG, THETA0_DEG,  # noqa: F401
                                                triangulation_score)
from m3vsnet.runtime.geometry.selection import percentile_depth_range as depth_range
from m3vsnet.runtime.layouts.colmap import INVALID_POINT3D, ColmapCamera, ColmapImage, ColmapModel
from m3vsnet.runtime.sources.undistort import UNDISTORTABLE_MODELS


def observed_points(model: ColmapModel, image: ColmapImage, index: dict[int, int] | None = None) -> np.ndarray:
    """Rows into ``model.points`` of the 3D points ``image`` observes (each once)."""
    index = model.point_index() if index is None else index
    rows = {index[pid] for pid in image.point3d_ids.tolist() if pid != INVALID_POINT3D and pid in index}
    return np.array(sorted(rows), dtype=np.int64)


def view_selection_scores(model: ColmapModel, image_ids: list[int], theta0: float = THETA0_DEG,
                          sigma1: float = SIGMA1_DEG, sigma2: float = SIGMA2_DEG) -> np.ndarray:
    """``(N, N)`` symmetric scores: for each pair of images, the sum over their shared 3D points
    of ``exp(-(theta - theta0)^2 / (2 sigma^2))``, ``theta`` the triangulation angle in degrees,
    ``sigma = sigma1`` for ``theta <= theta0`` else ``sigma2`` (MVSNet's colmap2mvsnet)."""
    index = model.point_index()
    xyz = model.points.xyz
    rows = [observed_points(model, model.images[i], index) for i in image_ids]
    centers = [model.images[i].center for i in image_ids]
    count = len(image_ids)
    scores = np.zeros((count, count))
    for a in range(count):
        for b in range(a + 1, count):
            shared = np.intersect1d(rows[a], rows[b], assume_unique=True)
            if shared.size == 0:
                continue
            scores[a, b] = scores[b, a] = triangulation_score(centers[a] - xyz[shared], centers[b] - xyz[shared],
                                                              theta0, sigma1, sigma2)
    return scores


@dataclass
class PlannedView:
    """One view of the converted scene."""

    view_id: int
    image: ColmapImage
    camera: ColmapCamera
    num_points: int
    depth_range: tuple[float, float] | None
    sources: list[tuple[int, float]]  # every view sharing points, best first (view id, score)
    problems: list[str] = field(default_factory=list)


def plan_views(model: ColmapModel, margin: float = 0.25) -> list[PlannedView]:
    """Views of the converted scene, in image-name order: depth range and ranked sources of each."""
    ordered = sorted(model.images.values(), key=lambda im: (im.name, im.image_id))
    ids = [im.image_id for im in ordered]
    index = model.point_index()
    scores = view_selection_scores(model, ids)
    views = []
    for view_id, image in enumerate(ordered):
        rows = observed_points(model, image, index)
        depths = (model.points.xyz[rows] @ image.rotation.T + image.tvec)[:, 2] if rows.size else np.zeros(0)
        rng = depth_range(depths, margin)
        problems = []
        if rows.size == 0:
            problems.append("observes no 3D points (no depth range)")
        elif rng is None:
            problems.append("all its 3D points are behind the camera")
        order = [j for j in np.argsort(-scores[view_id], kind="stable") if j != view_id and scores[view_id, j] > 0]
        sources = [(int(j), float(scores[view_id, j])) for j in order]
        camera = model.cameras[image.camera_id]
        if camera.model not in UNDISTORTABLE_MODELS:
            problems.append(f"camera model {camera.model} cannot be undistorted here")
        views.append(PlannedView(view_id, image, camera, int(rows.size), rng, sources, problems))
    return views
