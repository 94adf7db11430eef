"""The classical baseline: plane-sweep stereo with a windowed NCC cost and winner-take-all (NumPy/OpenCV).

Over the same ``D`` fronto-parallel depth hypotheses as the network (:meth:`Camera.depth_hypotheses`
of the reference camera) and at the same grid (1/4 of the network input, the camera
:func:`~m3vsnet.runtime.geometry.cameras.depth_map_camera`), each source image is warped into the reference
by the homography its plane induces, and compared with the reference by a zero-mean normalised
cross-correlation over a ``window x window`` box (:func:`cv2.boxFilter`).

* Grid: the depth map's pixel ``(u, v)`` is the input's ``(s u, s v)`` (``s`` = ``scale``, 4 by
  default; the convention of :mod:`m3vsnet.runtime.geometry.cameras`), so the images are low-passed with a
  centred Gaussian (sigma ``0.5 sqrt(s^2 - 1)``) and sampled at every ``s``-th pixel: no
  half-pixel shift between image and camera.
* Homography of the plane at depth ``d``: with ``M = P_src inv(P_ref)``
  (:func:`~m3vsnet.runtime.geometry.cameras.relative_projections`), the reference pixel ``(u, v)`` at depth
  ``d`` maps to ``M (u d, v d, d, 1)``, i.e. ``H_d = M[:3, :3] + M[:3, 3] e_3^T / d``.
* Cost: per source the NCC of grey levels over the window, only where the whole window lands
  inside the source (elsewhere that source does not vote); aggregated over the sources by the mean,
  or by the mean of the best ``best_k`` (occlusion-robust).  A pixel that no source sees at a plane
  scores -1 there.
* Depth: winner-take-all over the planes, optionally refined below the plane spacing by the vertex
  of the parabola through the winner and its two neighbours.
* Confidence in [0, 1], so that the same fusion applies (its photometric threshold keeps pixels
  whose confidence is above it): by default (``confidence="ncc"``) the winner's aggregated NCC,
  clipped at 0; the classical "good match" test ``NCC > 0.8`` is then fusion's DTU threshold.
  ``confidence="softmax"`` is the network's kind instead: the scores become a distribution over
  the planes by a softmax with temperature ``temperature`` (``p_d ~ exp(ncc_d / T)``) and the
  confidence is its mass on the four planes around the winner (MVSNet's photometric confidence).
  On the synthetic scenes the NCC peak ranks right and wrong depths better than the softmax mass:
  neighbouring planes differ very little in NCC, so the mass over four planes says little about the match.

:class:`PlaneSweepEstimator` is an :class:`~m3vsnet.runtime.engine.estimator.Estimator`, as the network's
:class:`~m3vsnet.runtime.engine.estimator.DepthEstimator` is
(``estimate(images, cams) -> DepthResult``; views prepared the same way), so
:func:`~m3vsnet.runtime.engine.driver.infer_scene` runs it on a scene folder with the same outputs.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.engine.estimator import DepthResult, Estimator, checked_sampling, output_camera
from m3vsnet.runtime.engine.memory import GIB, memory_budget
from m3vsnet.runtime.engine.model import ModelInfo
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, relative_projections
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM, DEPTH_SCALE, SIZE_MULTIPLE

#: Default window side (pixels of the depth map) of the NCC (5 beat 7 and 9 on the synthetic scenes at 320x256).
DEFAULT_WINDOW = 5
#: Kinds of confidence (see the module docstring).
CONFIDENCE_KINDS = ("ncc", "softmax")
#: Default softmax temperature of the ``"softmax"`` confidence, in NCC units (NCC is in [-1, 1]).
DEFAULT_TEMPERATURE = 0.01
#: Variance (grey levels in [0, 1], squared) added under the NCC's square root: textureless windows
#: (std below ~1/100 of the range, ~2.5 grey levels) score near 0 instead of amplifying noise.
NCC_EPSILON = 1e-4
#: Planes summed around the winner for the confidence (MVSNet's photometric confidence uses 4).
CONFIDENCE_PLANES = 4
#: Score of a pixel no source sees at a plane.
UNSEEN_SCORE = -1.0


# --- building blocks ----------------------------------------------------------------------------
def downsample_to_grid(image: np.ndarray, factor: int) -> np.ndarray:
    """Grey levels in [0, 1] of ``image`` at every ``factor``-th pixel (rows/cols ``0, f, 2f, ...``),
    low-passed first by a centred Gaussian; shape ``(H // f, W // f)``.

    The result's pixel ``(u, v)`` is the input's ``(f u, f v)``, matching
    :func:`~m3vsnet.runtime.geometry.cameras.depth_map_camera`.
    """
    image = np.asarray(image)
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    grey = grey.astype(np.float32) / (255.0 if image.dtype == np.uint8 else 1.0)
    height, width = grey.shape[0] // factor, grey.shape[1] // factor
    if factor > 1:
        grey = cv2.GaussianBlur(grey, (0, 0), 0.5 * math.sqrt(factor * factor - 1), borderType=cv2.BORDER_REFLECT)
    return np.ascontiguousarray(grey[::factor, ::factor][:height, :width])


def plane_homography(relative: np.ndarray, depth: float) -> np.ndarray:
    """The 3x3 homography from reference pixels to source pixels induced by the fronto-parallel plane
    ``z = depth`` of the reference camera; ``relative`` is ``P_src @ inv(P_ref)`` (4x4)."""
    relative = np.asarray(relative, dtype=np.float64)
    homography = relative[:3, :3].copy()
    homography[:, 2] += relative[:3, 3] / depth
    return homography


class WindowStats:
    """Box-window means of an image and of its square (the reference side of the NCC)."""

    def __init__(self, image: np.ndarray, window: int):
        self.window = window
        self.image = image
        self.mean = box_mean(image, window)
        self.var = np.maximum(box_mean(image * image, window) - self.mean * self.mean, 0.0)


def box_mean(image: np.ndarray, window: int) -> np.ndarray:
    """Mean over the centred ``window x window`` box (reflected at the borders)."""
    return cv2.boxFilter(image, cv2.CV_32F, (window, window), normalize=True, borderType=cv2.BORDER_REFLECT)


def ncc(reference: WindowStats, warped: np.ndarray) -> np.ndarray:
    """Zero-mean NCC over the window between the reference and a warped source (same shape), in [-1, 1]."""
    window = reference.window
    mean = box_mean(warped, window)
    var = np.maximum(box_mean(warped * warped, window) - mean * mean, 0.0)
    cov = box_mean(reference.image * warped, window) - reference.mean * mean
    return cov / np.sqrt((reference.var + NCC_EPSILON) * (var + NCC_EPSILON))


def pixel_grids(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The column and row coordinates (float64) of every pixel of a ``(height, width)`` grid."""
    height, width = shape
    return np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))


def warp_source(source: np.ndarray, homography: np.ndarray, shape: tuple[int, int], window: int,
                pixels: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``source`` resampled (bilinear) at ``homography @ (u, v, 1)`` for every reference pixel, and a mask
    of the pixels whose whole window lands inside the source, in front of it.  ``pixels`` = the
    reference's ``(cols, rows)`` float64 grids (:func:`pixel_grids`), made here when not given."""
    height, width = shape
    warped = cv2.warpPerspective(source, homography, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REPLICATE)
    cols, rows = pixels if pixels is not None else pixel_grids(shape)
    z = homography[2, 0] * cols + homography[2, 1] * rows + homography[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (homography[0, 0] * cols + homography[0, 1] * rows + homography[0, 2]) / z
        v = (homography[1, 0] * cols + homography[1, 1] * rows + homography[1, 2]) / z
    src_h, src_w = source.shape
    inside = (z > 0) & (u >= 0) & (u <= src_w - 1) & (v >= 0) & (v <= src_h - 1)
    # The whole window inside: the window's minimum of the mask (an erosion).
    inside = cv2.erode(inside.astype(np.uint8), np.ones((window, window), np.uint8),
                       borderType=cv2.BORDER_REPLICATE).astype(bool)
    return warped, inside


def aggregate_scores(scores: np.ndarray, seen: np.ndarray, best_k: int | None) -> np.ndarray:
    """Per-pixel score over sources ``(S, H, W)`` where ``seen``: the mean, or the mean of the best ``best_k``
    seen ones (fewer when fewer see the pixel); :data:`UNSEEN_SCORE` where no source sees it."""
    count = seen.sum(axis=0)
    masked = np.where(seen, scores, np.nan)
    if best_k is None or best_k >= scores.shape[0]:
        with np.errstate(invalid="ignore"):
            total = np.nansum(masked, axis=0)
        out = total / np.maximum(count, 1)
    else:
        ordered = -np.sort(-np.where(seen, scores, -np.inf), axis=0)[:best_k]  # best first
        used = np.minimum(count, best_k)
        ordered = np.where(np.arange(best_k)[:, None, None] < used[None], ordered, 0.0)
        out = ordered.sum(axis=0) / np.maximum(used, 1)
    return np.where(count > 0, out, UNSEEN_SCORE).astype(np.float32)


def winner_take_all(scores: np.ndarray, depth_values: np.ndarray, refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the best plane per pixel (``scores`` ``(D, H, W)``, higher is better) and the winner's index.

    ``refine`` moves the depth to the vertex of the parabola through the winner and its neighbours
    (at most half a plane spacing, only where the parabola has a maximum)."""
    best = np.argmax(scores, axis=0)
    values = np.asarray(depth_values, dtype=np.float64)
    depth = values[best]
    if refine and len(values) >= 3:
        inner = np.clip(best, 1, len(values) - 2)
        rows, cols = np.indices(best.shape)
        left, centre, right = (scores[inner + k, rows, cols].astype(np.float64) for k in (-1, 0, 1))
        curvature = left - 2 * centre + right
        with np.errstate(divide="ignore", invalid="ignore"):
            offset = np.where(curvature < 0, 0.5 * (left - right) / curvature, 0.0)
        offset = np.clip(np.nan_to_num(offset), -0.5, 0.5)
        interior = (best >= 1) & (best <= len(values) - 2)
        step = np.where(offset >= 0, values[inner + 1] - values[inner],
                        values[inner] - values[inner - 1])
        depth = np.where(interior, values[inner] + offset * step, depth)
    return depth.astype(np.float32), best


def softmax_confidence(scores: np.ndarray, best: np.ndarray, temperature: float,
                       planes: int = CONFIDENCE_PLANES) -> np.ndarray:
    """Probability mass of ``softmax(scores / temperature)`` over the ``planes`` planes around ``best``
    (``scores`` ``(D, H, W)``), in [0, 1]: the network's photometric confidence, for a cost volume."""
    logits = scores.astype(np.float64) / temperature
    logits -= logits.max(axis=0, keepdims=True)
    prob = np.exp(logits)
    prob /= prob.sum(axis=0, keepdims=True)
    depth_num = scores.shape[0]
    cumulative = np.concatenate([np.zeros((1,) + prob.shape[1:]), np.cumsum(prob, axis=0)])
    # Planes best - (planes-1)//2 ... best + planes//2, shifted to stay inside 0..D-1.
    low = np.clip(best - (planes - 1) // 2, 0, max(depth_num - planes, 0))
    high = np.minimum(low + planes, depth_num)
    rows, cols = np.indices(best.shape)
    return np.clip(cumulative[high, rows, cols] - cumulative[low, rows, cols], 0.0, 1.0).astype(np.float32)


def plane_sweep(ref_image: np.ndarray, ref_cam: Camera, src_images: list[np.ndarray], src_cams: list[Camera],
                depth_values: np.ndarray, window: int = DEFAULT_WINDOW, best_k: int | None = None
                ) -> np.ndarray:
    """Aggregated NCC scores ``(D, H, W)`` (higher is better) for grey images at the grid of their cameras.

    Images are float grey ``(H, W)`` in [0, 1] whose pixel ``(u, v)`` is their camera's ``(u, v)``.
    """
    shape = ref_image.shape
    reference = WindowStats(ref_image.astype(np.float32), window)
    relatives = relative_projections(ref_cam, src_cams).astype(np.float64)
    scores = np.empty((len(depth_values),) + shape, np.float32)
    per_source = np.empty((len(src_images),) + shape, np.float32)
    seen = np.empty((len(src_images),) + shape, bool)
    pixels = pixel_grids(shape)
    for index, depth in enumerate(np.asarray(depth_values, dtype=np.float64)):
        for s, (image, relative) in enumerate(zip(src_images, relatives)):
            warped, inside = warp_source(image, plane_homography(relative, depth), shape, window, pixels)
            per_source[s] = ncc(reference, warped)
            seen[s] = inside
        scores[index] = aggregate_scores(per_source, seen, best_k)
    return scores


# --- the estimator ------------------------------------------------------------------------------
class PlaneSweepEstimator(Estimator):
    """Depth maps by plane sweep + NCC + winner-take-all, an :class:`Estimator` like the network's.

    ``depth_num`` hypotheses over the reference camera's range (the network's ``D``); views are
    prepared to the same input size as the network's (a multiple of ``size_multiple``) and the depth
    map is at ``1 / scale`` of it (the network's 1/4 by default).

    >>> est = PlaneSweepEstimator(depth_num=192)                                     # doctest: +SKIP
    >>> result = est.estimate([ref_rgb, src1_rgb, src2_rgb], [ref_cam, cam1, cam2])  # doctest: +SKIP
    """

    def __init__(self, depth_num: int = DEFAULT_DEPTH_NUM, window: int = DEFAULT_WINDOW, best_k: int | None = None,
                 refine: bool = True, confidence: str = "ncc", temperature: float = DEFAULT_TEMPERATURE,
                 scale: int = DEPTH_SCALE,
                 inverse_depth: bool = False, max_side: int | None = None, max_memory: float | None = None,
                 resize_mode: str = "crop", size_multiple: int = SIZE_MULTIPLE, depth_sampling: str = "auto"):
        if depth_num < 2:
            raise InputError(f"the number of depth hypotheses must be at least 2, not {depth_num}")
        if window < 1 or window % 2 == 0:
            raise InputError(f"the NCC window must be an odd number of pixels, not {window}")
        if best_k is not None and best_k < 1:
            raise InputError(f"best_k must be at least 1, not {best_k}")
        if confidence not in CONFIDENCE_KINDS:
            raise InputError(f"confidence must be one of {', '.join(CONFIDENCE_KINDS)}, not {confidence!r}")
        if temperature <= 0:
            raise InputError(f"the confidence temperature must be positive, not {temperature:g}")
        if scale < 1 or size_multiple % scale:
            raise InputError(f"scale {scale} must be a positive divisor of the size multiple {size_multiple}")
        self.model = None
        self.info = ModelInfo(path=Path("plane-sweep"), depth_num=depth_num, num_views=None,
                              image_mean=(0.0, 0.0, 0.0), image_std=(1.0, 1.0, 1.0), size_multiple=size_multiple,
                              depth_scale=scale, feature=f"plane sweep, NCC {window}x{window}", normal_depth=False,
                              checkpoint="none (classical baseline)")
        self.window = window
        self.best_k = best_k
        self.refine = refine
        self.confidence = confidence
        self.temperature = temperature
        self.depth_sampling = checked_sampling(depth_sampling, inverse_depth)
        self.max_side = max_side
        self.max_memory = max_memory
        self.resize_mode = resize_mode

    def settings(self) -> dict:
        """What decides the baseline's depth maps (recorded by a run, compared on resume)."""
        return {"method": "planesweep", "depth_num": self.info.depth_num, "window": self.window,
                "best_k": self.best_k, "refine": self.refine, "confidence": self.confidence,
                "temperature": self.temperature, "scale": self.info.depth_scale,
                **self.sampling_settings(), "resize_mode": self.resize_mode}

    def check_request(self, depth_num: int | None = None, num_views: int | None = None) -> None:
        """:class:`InputError` when fewer than 2 views are asked for (any ``depth_num`` is set at construction)."""
        if depth_num is not None and depth_num != self.info.depth_num:
            raise InputError(f"this plane sweep was set up with D={self.info.depth_num}, not D={depth_num}")
        if num_views is not None and num_views < 2:
            raise InputError(f"at least 2 views (reference + 1 source) are needed, not {num_views}")

    def memory_bytes(self, width: int, height: int, num_views: int) -> int:
        """Bytes the sweep of one view holds: the score volume and its float64 softmax, plus per-source planes."""
        pixels = (width // self.info.depth_scale) * (height // self.info.depth_scale)
        return pixels * (self.info.depth_num * (4 + 3 * 8) + num_views * 64) + width * height * num_views * 8

    def check_memory(self, width: int, height: int, num_views: int, path=None) -> None:
        """:class:`InputError` when one view's sweep would not fit in the memory budget."""
        need, budget = self.memory_bytes(width, height, num_views), memory_budget(self.max_memory)
        if need > budget:
            raise InputError(f"a {width}x{height} plane sweep with D={self.info.depth_num} needs about "
                             f"{need / GIB:.1f} GiB but only {budget / GIB:.1f} GiB may be used; "
                             "use --max-side or fewer depth hypotheses", path)

    def plan_tile(self, width: int, height: int, num_views: int, path=None) -> None:
        """The sweep runs untiled: only the memory check (:class:`InputError` when it cannot fit)."""
        self.check_memory(width, height, num_views, path)
        return None

    def estimate_prepared(self, images: list[np.ndarray], cams: list[Camera],
                          depth_values: np.ndarray | None = None) -> DepthResult:
        """Like :meth:`Estimator.estimate_prepared`: views at one input size, reference first."""
        if len(images) < 2:
            raise InputError(f"at least 2 views (reference + 1 source) are needed, not {len(images)}")
        height, width = images[0].shape[:2]
        self.check_memory(width, height, len(images))
        values = self.depth_values(cams[0]) if depth_values is None else np.asarray(depth_values, np.float32)
        scale = self.info.depth_scale
        start = time.perf_counter()
        greys = [downsample_to_grid(image, scale) for image in images]
        grid_cams = [depth_map_camera(cam, scale) for cam in cams]
        scores = plane_sweep(greys[0], grid_cams[0], greys[1:], grid_cams[1:], values, self.window, self.best_k)
        depth, best = winner_take_all(scores, values, self.refine)
        if self.confidence == "softmax":
            confidence = softmax_confidence(scores, best, self.temperature)
        else:
            confidence = np.clip(np.take_along_axis(scores, best[None], axis=0)[0], 0.0, 1.0)
        seconds = time.perf_counter() - start
        winner_depth = np.asarray(values, np.float32)[best]
        return DepthResult(depth=depth, confidence=confidence, camera=output_camera(cams[0], values, scale),
                           depth_initial=winner_depth, image=images[0], depth_values=values, seconds=seconds)
