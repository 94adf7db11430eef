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

from m3vsnet.runtime.layouts.colmap import INVALID_POINT3D, ColmapCamera, ColmapImage, ColmapModel
from m3vsnet.runtime.sources.undistort import UNDISTORTABLE_MODELS

#: The view-selection recipe of MVSNet's colmap2mvsnet.
THETA0_DEG = 5.0
SIGMA1_DEG = 1.0
SIGMA2_DEG = 10.0


def observed_points(model: ColmapModel, image: ColmapImage, index: dict[int, int] | None = None) -> np.ndarray:
    """Rows into ``model.points`` of the 3D points ``image`` observes (each once)."""
    index = model.point_index() if index is None else index
    rows = {index[pid] for pid in image.point3d_ids.tolist() if pid != INVALID_POINT3D and pid in index}
    return np.array(sorted(rows), dtype=np.int64)


def depth_range(depths: np.ndarray, margin: float = 0.25, low: float = 1.0, high: float = 99.0
                ) -> tuple[float, float] | None:
    """``(depth_min, depth_max)`` from the ``low``/``high`` percentiles of positive depths,
    widened to ``p_low * (1 - margin)`` and ``p_high * (1 + margin)``; ``None`` without depths."""
    depths = np.asarray(depths, dtype=np.float64)
    depths = depths[np.isfinite(depths) & (depths > 0)]
    if depths.size == 0:
        return None
    near, far = np.percentile(depths, [low, high])
    near, far = near * (1 - margin), far * (1 + margin)
    if far <= near:
        far = near * (1 + 2 * max(margin, 0.01))
    return float(near), float(far)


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


def triangulation_score(ray_a: np.ndarray, ray_b: np.ndarray, theta0: float = THETA0_DEG,
                        sigma1: float = SIGMA1_DEG, sigma2: float = SIGMA2_DEG) -> float:
    """MVSNet's view-selection score of shared points seen along rays ``(P, 3)`` from two cameras:
    the sum of ``exp(-(theta - theta0)^2 / (2 sigma^2))`` over the points' triangulation angles
    (degrees), ``sigma1`` below ``theta0`` and ``sigma2`` above; zero-length rays are left out."""
    norms = np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1)
    ok = norms > 0
    cos = np.clip(np.sum(ray_a * ray_b, axis=1)[ok] / norms[ok], -1.0, 1.0)
    theta = np.degrees(np.arccos(cos))
    sigma = np.where(theta <= theta0, sigma1, sigma2)
    return float(np.sum(np.exp(-((theta - theta0) ** 2) / (2 * sigma ** 2))))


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
