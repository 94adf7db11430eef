"""Evaluation metrics: depth maps against ground-truth depth, point clouds the DTU and the Tanks and
Temples way.  Distances are in scene units (millimetres for DTU).

Depth maps (:func:`depth_map_metrics`): over the pixels with valid ground truth (finite, > 0),
``within[t]`` is the share whose prediction is within ``t`` (a missing prediction counts as a
miss), ``coverage`` the share that has a prediction, and the mean and median absolute errors are
over pixels valid in both.

DTU (:func:`dtu_metrics`, after the official MATLAB protocol): both clouds are thinned to a spacing
(random order; each kept point removes its neighbours within the spacing); accuracy is the mean
distance from reconstructed points (inside the observability mask) to the ground truth,
completeness the mean distance from ground-truth points (above the plane) to the reconstruction,
both ignoring distances above ``max_dist``; overall is their mean.

Tanks and Temples (:func:`tanks_metrics`): precision is the share of reconstructed points within
``threshold`` of the ground truth, recall the share of ground-truth points within ``threshold`` of
the reconstruction, F-score their harmonic mean.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.pfm import read_pfm

DEFAULT_DEPTH_THRESHOLDS = (2.0, 4.0, 8.0)


# --- depth maps ---------------------------------------------------------------------------------
@dataclass
class DepthCounts:
    """Sums over pixels, so that views can be pooled before dividing."""

    gt_pixels: int
    predicted: int
    within: dict[float, int]
    errors: np.ndarray  #: absolute errors of the pixels valid in both

    def summary(self) -> dict:
        """Shares, mean and median as a JSON-ready dict."""
        gt = max(self.gt_pixels, 1)
        return {
            "gt_pixels": int(self.gt_pixels),
            "coverage": self.predicted / gt,
            "within": {f"{t:g}": count / gt for t, count in self.within.items()},
            "mean_abs_error": float(self.errors.mean()) if self.errors.size else float("nan"),
            "median_abs_error": float(np.median(self.errors)) if self.errors.size else float("nan"),
        }


def depth_map_counts(prediction: np.ndarray, ground_truth: np.ndarray,
                     thresholds: tuple[float, ...] = DEFAULT_DEPTH_THRESHOLDS,
                     mask: np.ndarray | None = None) -> DepthCounts:
    """Counts behind :func:`depth_map_metrics` for one depth map (``mask`` narrows the evaluated pixels)."""
    prediction = np.asarray(prediction, dtype=np.float64)
    ground_truth = np.asarray(ground_truth, dtype=np.float64)
    if prediction.shape != ground_truth.shape:
        raise ValueError(f"prediction {prediction.shape} and ground truth {ground_truth.shape} differ in shape")
    gt_valid = np.isfinite(ground_truth) & (ground_truth > 0)
    if mask is not None:
        gt_valid &= mask
    both = gt_valid & np.isfinite(prediction) & (prediction > 0)
    errors = np.abs(prediction[both] - ground_truth[both])
    return DepthCounts(int(gt_valid.sum()), int(both.sum()),
                       {float(t): int((errors < t).sum()) for t in thresholds}, errors)


def pool_depth_counts(counts: list[DepthCounts]) -> DepthCounts:
    """Pool the counts of several views (pixel-weighted)."""
    thresholds = counts[0].within.keys() if counts else ()
    return DepthCounts(sum(c.gt_pixels for c in counts), sum(c.predicted for c in counts),
                       {t: sum(c.within[t] for c in counts) for t in thresholds},
                       np.concatenate([c.errors for c in counts]) if counts else np.zeros(0))


def depth_map_metrics(prediction: np.ndarray, ground_truth: np.ndarray,
                      thresholds: tuple[float, ...] = DEFAULT_DEPTH_THRESHOLDS,
                      mask: np.ndarray | None = None) -> dict:
    """Share within each absolute error, coverage, mean and median absolute error of one depth map."""
    return depth_map_counts(prediction, ground_truth, thresholds, mask).summary()


def evaluate_depth_dirs(depth_dir: Path, gt_dir: Path,
                        thresholds: tuple[float, ...] = DEFAULT_DEPTH_THRESHOLDS) -> dict:
    """Metrics of every ground-truth depth map in ``gt_dir`` against the same-named prediction in
    ``depth_dir``: ``{"pooled": summary over all pixels, "per_view": {name: summary}}``."""
    for folder in (depth_dir, gt_dir):
        if not folder.is_dir():
            raise InputError("depth folder does not exist", folder)
    gt_files = sorted(p for p in gt_dir.glob("*.pfm") if not p.name.startswith("."))
    if not gt_files:
        raise InputError("no ground-truth depth maps (*.pfm)", gt_dir)
    counts, per_view = [], {}
    for gt_path in gt_files:
        pred_path = depth_dir / gt_path.name
        if not pred_path.is_file():
            raise InputError(f"no prediction for the ground truth {gt_path.name}", pred_path)
        gt, pred = read_pfm(gt_path), read_pfm(pred_path)
        if pred.shape != gt.shape:
            raise InputError(f"depth map is {pred.shape[::-1]} (WxH), its ground truth {gt.shape[::-1]}", pred_path)
        view_counts = depth_map_counts(pred, gt, tuple(thresholds))
        counts.append(view_counts)
        per_view[gt_path.stem] = view_counts.summary()
    return {"pooled": pool_depth_counts(counts).summary(), "per_view": per_view}


# --- point clouds -------------------------------------------------------------------------------
def thin_to_spacing(points: np.ndarray, spacing: float, seed: int = 0) -> np.ndarray:
    """Indices of points kept by the DTU reduction: in random order, each point still present removes
    all others within ``spacing`` of it.  Returns indices sorted ascending."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if spacing <= 0 or len(points) == 0:
        return np.arange(len(points))
    order = np.random.default_rng(seed).permutation(len(points))
    tree = cKDTree(points)
    removed = np.zeros(len(points), dtype=bool)
    kept = []
    chunk = 65536
    for start in range(0, len(order), chunk):
        block = order[start:start + chunk]
        block = block[~removed[block]]
        # Neighbour lists of a whole block in one call (they do not change as points are removed).
        neighbours = tree.query_ball_point(points[block], spacing, return_sorted=False)
        for index, near in zip(block.tolist(), neighbours):
            if removed[index]:
                continue
            kept.append(index)
            removed[near] = True
    return np.sort(np.asarray(kept, dtype=np.int64))


def nearest_distances(queries: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest target point (inf when there is no target)."""
    from scipy.spatial import cKDTree

    if len(targets) == 0:
        return np.full(len(queries), np.inf)
    if len(queries) == 0:
        return np.zeros(0)
    return cKDTree(np.asarray(targets, dtype=np.float64)).query(np.asarray(queries, dtype=np.float64), k=1)[0]


@dataclass
class CloudMetrics:
    accuracy: float
    completeness: float
    overall: float
    accuracy_median: float
    completeness_median: float
    reconstruction_points: int
    ground_truth_points: int
    accuracy_inliers: int     #: reconstructed points evaluated (inside the mask, distance under max_dist)
    completeness_inliers: int

    def as_dict(self) -> dict:
        return asdict(self)


ObservabilityMask = np.ndarray | Callable[[np.ndarray], np.ndarray]


def _mean_below(distances: np.ndarray, max_dist: float | None) -> tuple[float, float, int]:
    if max_dist is not None:
        distances = distances[distances <= max_dist]
    if distances.size == 0:
        return float("nan"), float("nan"), 0
    return float(distances.mean()), float(np.median(distances)), int(distances.size)


def dtu_metrics(reconstruction: np.ndarray, ground_truth: np.ndarray, spacing: float = 0.2,
                max_dist: float | None = 20.0, observability: ObservabilityMask | None = None,
                plane: np.ndarray | None = None, seed: int = 0) -> CloudMetrics:
    """Accuracy, completeness and overall in the DTU way (see the module docstring).

    ``observability`` is a bool per reconstructed point (before thinning) or a function of points
    ``(N, 3) -> bool (N,)``; ``plane`` ``(a, b, c, d)`` keeps ground-truth points with
    ``a x + b y + c z + d > 0``.  ``spacing=0`` skips the thinning.
    """
    reconstruction = np.asarray(reconstruction, dtype=np.float64).reshape(-1, 3)
    ground_truth = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 3)
    recon_keep = thin_to_spacing(reconstruction, spacing, seed)
    gt_keep = thin_to_spacing(ground_truth, spacing, seed + 1)
    recon, gt = reconstruction[recon_keep], ground_truth[gt_keep]
    if observability is not None:
        inside = observability(recon) if callable(observability) else np.asarray(observability, bool)[recon_keep]
        recon_eval = recon[np.asarray(inside, dtype=bool)]
    else:
        recon_eval = recon
    if plane is not None:
        plane = np.asarray(plane, dtype=np.float64).reshape(4)
        gt_eval = gt[gt @ plane[:3] + plane[3] > 0]
    else:
        gt_eval = gt
    accuracy, accuracy_median, accuracy_count = _mean_below(nearest_distances(recon_eval, gt), max_dist)
    completeness, completeness_median, completeness_count = _mean_below(nearest_distances(gt_eval, recon), max_dist)
    return CloudMetrics(accuracy, completeness, (accuracy + completeness) / 2, accuracy_median, completeness_median,
                        len(recon), len(gt), accuracy_count, completeness_count)


@dataclass
class TanksMetrics:
    precision: float
    recall: float
    fscore: float
    threshold: float
    reconstruction_points: int
    ground_truth_points: int

    def as_dict(self) -> dict:
        return asdict(self)


def tanks_metrics(reconstruction: np.ndarray, ground_truth: np.ndarray, threshold: float,
                  spacing: float | None = None, seed: int = 0) -> TanksMetrics:
    """Precision, recall and F-score at ``threshold`` (optionally after thinning both to ``spacing``)."""
    reconstruction = np.asarray(reconstruction, dtype=np.float64).reshape(-1, 3)
    ground_truth = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 3)
    if spacing:
        reconstruction = reconstruction[thin_to_spacing(reconstruction, spacing, seed)]
        ground_truth = ground_truth[thin_to_spacing(ground_truth, spacing, seed + 1)]
    precision = float((nearest_distances(reconstruction, ground_truth) < threshold).mean()) if len(reconstruction) else 0.0
    recall = float((nearest_distances(ground_truth, reconstruction) < threshold).mean()) if len(ground_truth) else 0.0
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return TanksMetrics(precision, recall, fscore, float(threshold), len(reconstruction), len(ground_truth))


def point_errors(points: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """Per-point distance to the nearest ground-truth point (for error-coloured renders)."""
    return nearest_distances(points, ground_truth)
