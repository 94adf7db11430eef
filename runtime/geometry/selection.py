"""MVSNet's view-selection score (the recipe of ``colmap2mvsnet``), shared by every layout that ranks
source views: the sum over shared points of ``exp(-(theta - theta0)^2 / (2 sigma^2))``, ``theta`` the
triangulation angle in degrees, ``sigma1`` for ``theta <= theta0`` and ``sigma2`` above."""

from __future__ import annotations

import numpy as np

#: The view-selection recipe of MVSNet's colmap2mvsnet.
THETA0_DEG = 5.0
SIGMA1_DEG = 1.0
SIGMA2_DEG = 10.0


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


def percentile_depth_range(depths: np.ndarray, margin: float = 0.25, low: float = 1.0, high: float = 99.0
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
