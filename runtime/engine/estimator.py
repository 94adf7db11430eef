"""Depth estimators: what every estimator offers (:class:`Estimator`), its result (:class:`DepthResult`)
and the network's estimator (:class:`DepthEstimator`, an exported model with one session, reused).

* ``DepthEstimator(model_path).estimate(images, cams) -> DepthResult`` runs one reference view with
  its sources (arrays in memory).
* :class:`~m3vsnet.runtime.engine.planesweep.PlaneSweepEstimator`, the classical baseline, is the
  other :class:`Estimator`; :func:`~m3vsnet.runtime.engine.driver.infer_scene` runs either on a scene.

Camera conventions: :mod:`m3vsnet.runtime.geometry.cameras`.  Nothing here imports torch.
"""

from __future__ import annotations

import abc
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from m3vsnet.runtime.engine.inputs import network_inputs
from m3vsnet.runtime.engine.memory import (check_memory, choose_tile, default_tile, estimate_view_memory,
                                           memory_budget)
from m3vsnet.runtime.engine.model import DepthModel, ModelInfo
from m3vsnet.runtime.engine.tiling import DEFAULT_MARGIN
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.cameras import (DEPTH_SAMPLINGS, INVERSE_DEPTH_RATIO, Camera, depth_map_camera,
                                              principal_point_outliers)
from m3vsnet.runtime.geometry.constants import DEPTH_SCALE
from m3vsnet.runtime.geometry.preprocess import network_size, prepare_view
from m3vsnet.runtime.hashing import file_sha256

#: Number of views (reference included) used with a model whose number of views is dynamic.
DEFAULT_NUM_VIEWS = 3


@dataclass
class DepthResult:
    """One reference view's result, at 1/4 of the network input.

    ``camera`` is the depth map's camera (its depth line gives the hypotheses' range);
    ``image`` is the reference image as the network saw it (uint8 RGB, full network input size).
    """

    depth: np.ndarray
    confidence: np.ndarray
    camera: Camera
    depth_initial: np.ndarray
    image: np.ndarray
    depth_values: np.ndarray
    seconds: float
    tile: tuple[int, int] | None = None  # tile (w, h) in depth-map pixels of the staged path; None = untiled


def output_camera(cam: Camera, depth_values: np.ndarray, depth_scale: int = DEPTH_SCALE) -> Camera:
    """The depth map's camera, its depth line set to the hypotheses actually used."""
    near, far, num = float(depth_values[0]), float(depth_values[-1]), len(depth_values)
    return replace(depth_map_camera(cam, depth_scale), depth_min=near, depth_interval=(far - near) / (num - 1),
                   depth_num=num, depth_max=far)



def checked_sampling(depth_sampling: str, inverse_depth: bool = False) -> str:
    """An estimator's depth sampling: ``inverse`` when the older ``inverse_depth`` flag is set, else
    ``depth_sampling`` (:class:`InputError` when it is none of :data:`DEPTH_SAMPLINGS`)."""
    if inverse_depth:
        return "inverse"
    if depth_sampling not in DEPTH_SAMPLINGS:
        raise InputError(f"depth sampling must be one of {', '.join(DEPTH_SAMPLINGS)}, not {depth_sampling!r}")
    return depth_sampling


def check_views(images, cams) -> list[np.ndarray]:
    """The views of :meth:`Estimator.estimate` checked as the commands check a scene's: images that are
    uint8 RGB arrays, a :class:`Camera` each, each camera of its image's size (a principal point in the
    image's central part, a focal length of its scale) and where the other views have theirs (an image
    resized after calibration).  Returns the images as arrays; :class:`InputError` naming the view."""
    images, cams = list(images), list(cams)
    if len(images) != len(cams):
        raise InputError(f"{len(images)} images but {len(cams)} cameras")
    arrays = []
    for i, (image, cam) in enumerate(zip(images, cams)):
        if isinstance(image, (str, bytes, os.PathLike)):
            raise InputError(f"images[{i}] is the path {os.fsdecode(image)!r}, not an image: give uint8 RGB "
                             f"(H, W, 3) arrays (m3vsnet.runtime.formats.images.read_image reads a file)")
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            shown = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise InputError(f"images[{i}] must be a uint8 RGB (H, W, 3) array, not {shown}")
        if not isinstance(cam, Camera):
            raise InputError(f"cams[{i}] is {type(cam).__name__}, not a Camera (m3vsnet.runtime.geometry.cameras; "
                             f"m3vsnet.runtime.formats.camfile.read_cam reads a cam file)")
        problems = cam.problems((image.shape[1], image.shape[0])) or cam.scale_problems((image.shape[1],
                                                                                           image.shape[0]))
        if problems:
            raise InputError(f"view {i} (images[{i}], cams[{i}]): {problems[0]}")
        arrays.append(image)
    sizes = {i: (cam, (image.shape[1], image.shape[0])) for i, (image, cam) in enumerate(zip(arrays, cams))}
    outliers = principal_point_outliers(sizes)
    if outliers:
        first = min(outliers)
        raise InputError(f"view {first} (images[{first}], cams[{first}]): {outliers[first]}")
    return arrays


class Estimator(abc.ABC):
    """What :func:`~m3vsnet.runtime.engine.driver.infer_scene` needs of an estimator: its ``info`` (D,
    views, size multiple, depth scale), the request and memory checks, the settings a run records,
    and depth from prepared views.  Bringing views to the input size, the hypotheses and
    :meth:`estimate` are shared."""

    #: D, the number of views, the size multiple and the depth map's scale
    info: ModelInfo
    #: how the hypotheses are spaced (:data:`~m3vsnet.runtime.geometry.cameras.DEPTH_SAMPLINGS`; auto: by the range)
    depth_sampling: str = "auto"
    max_side: int | None = None
    resize_mode: str = "crop"
    #: the budget the last default plan was made in (:func:`default_tile`); None when it plans none
    planned_budget: int | None = None

    def describe_run(self) -> str:
        """What runs the estimator (engine, device, precision); empty when there is nothing to say."""
        return ""

    @abc.abstractmethod
    def settings(self) -> dict:
        """What decides this estimator's depth maps (a run records it; a resumed run compares it)."""

    @abc.abstractmethod
    def check_request(self, depth_num: int | None = None, num_views: int | None = None) -> None:
        """:class:`InputError` when ``depth_num`` or ``num_views`` do not suit the estimator."""

    @abc.abstractmethod
    def plan_tile(self, width: int, height: int, num_views: int, path=None) -> tuple[int, int] | None:
        """The tile ``(w, h)`` (depth-map pixels) a ``width x height`` input runs in (None = untiled);
        :class:`InputError` when the view cannot fit in the memory budget."""

    @abc.abstractmethod
    def estimate_prepared(self, images: list[np.ndarray], cams: list[Camera],
                          depth_values: np.ndarray | None = None) -> DepthResult:
        """Like :meth:`estimate` for views already at one input size (a multiple of the size multiple)."""

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """The network input size for an image of ``width x height`` (``max_side``, multiple of 32)."""
        return network_size(width, height, self.max_side, self.info.size_multiple)

    def prepare(self, image: np.ndarray, cam: Camera, size: tuple[int, int]) -> tuple[np.ndarray, Camera]:
        """One view brought to the network input ``size`` (width, height), camera adjusted."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"images must be uint8 RGB (H, W, 3) arrays, not {image.dtype} {image.shape}")
        return prepare_view(image, cam, size[0], size[1], self.resize_mode)

    @property
    def inverse_depth(self) -> bool:
        """Whether every view is sampled in inverse depth (``depth_sampling`` ``inverse``)."""
        return self.depth_sampling == "inverse"

    def sampling_settings(self) -> dict:
        """The depth sampling a run records: the mode and, for ``auto``, the rule's range ratio."""
        if self.depth_sampling != "auto":
            return {"depth_sampling": self.depth_sampling}
        return {"depth_sampling": "auto", "inverse_depth_ratio": INVERSE_DEPTH_RATIO}

    def depth_values(self, ref_cam: Camera) -> np.ndarray:
        """The model's D hypotheses over the reference camera's depth range, spaced by ``depth_sampling``."""
        return ref_cam.depth_hypotheses(self.info.depth_num, self.depth_sampling)

    def estimate(self, images: list[np.ndarray], cams: list[Camera], depth_values: np.ndarray | None = None,
                 size: tuple[int, int] | None = None) -> DepthResult:
        """Depth of ``images[0]`` from it and its sources ``images[1:]`` (uint8 RGB, any sizes).

        Views are brought to ``size`` (default: the reference's size, shrunk to ``max_side`` and floored
        to a multiple of 32) with their cameras; hypotheses come from the reference camera unless given.
        """
        images, cams = list(images), list(cams)
        if len(images) != len(cams):
            raise InputError(f"{len(images)} images but {len(cams)} cameras")
        self.check_request(num_views=len(images))
        images = check_views(images, cams)
        if size is None:
            height, width = images[0].shape[:2]
            size = self.input_size(width, height)
        prepared = [self.prepare(image, cam, size) for image, cam in zip(images, cams)]
        return self.estimate_prepared([p[0] for p in prepared], [p[1] for p in prepared], depth_values)


class DepthEstimator(Estimator):
    """Depth maps from views in memory with an exported model (one session, reused).

    >>> est = DepthEstimator("model.onnx")                            # doctest: +SKIP
    >>> result = est.estimate([ref_rgb, src1_rgb, src2_rgb], [ref_cam, cam1, cam2])  # doctest: +SKIP
    """

    def __init__(self, model: str | os.PathLike | DepthModel | None = None, threads: int | None = None,
                 inverse_depth: bool = False, max_side: int | None = None, max_memory: float | None = None,
                 resize_mode: str = "crop", tile: int | None = None, backend: str = "auto",
                 precision: str = "auto", depth_sampling: str = "auto"):
        self.depth_sampling = checked_sampling(depth_sampling, inverse_depth)
        self.model = (model if isinstance(model, DepthModel)
                      else DepthModel(model, threads, backend=backend, precision=precision))
        self.info = self.model.info
        self.max_side = max_side
        self.max_memory = max_memory
        self.resize_mode = resize_mode
        if tile is not None and tile < 8:
            raise InputError(f"--tile must be at least 8 depth-map pixels, not {tile}")
        self.tile = tile
        #: the budget the last default plan (no ``max_memory``) was made in (:func:`default_tile`)
        self.planned_budget: int | None = None

    def describe_run(self) -> str:
        """What runs the network (engine, device, each stage's precision): :meth:`DepthModel.describe_run`."""
        return self.model.describe_run() if isinstance(self.model, DepthModel) else ""

    def check_request(self, depth_num: int | None = None, num_views: int | None = None) -> None:
        """:class:`InputError` when ``depth_num`` or ``num_views`` do not suit the model."""
        self.model.check_request(depth_num=depth_num, num_views=num_views)

    def settings(self) -> dict:
        """What decides this estimator's depth maps (a run records it; a resumed run compares it):
        the model file by path and content hash, D, the depth sampling and the resize mode."""
        return {"method": "model", "model": str(self.model.path), "model_sha256": file_sha256(self.model.path),
                "depth_num": self.info.depth_num, **self.sampling_settings(), "resize_mode": self.resize_mode}

    def plan_tile(self, width: int, height: int, num_views: int, path=None) -> tuple[int, int] | None:
        """The tile ``(w, h)`` (depth-map pixels) a ``width x height`` input runs in: the ``tile`` asked
        for (a square), else the least work within the memory budget (None = untiled).  :class:`InputError` (saying what
        would fit) when the view cannot fit, or, for a model without stages, when it does not fit whole."""
        if not self.model.has_stages:
            estimate = estimate_view_memory(width, height, self.info.depth_num, num_views, self.info.depth_scale)
            check_memory(estimate, memory_budget(self.max_memory), self.info.size_multiple, self.info.depth_scale,
                         path)
            return None
        if self.tile is not None:
            return (self.tile, self.tile)
        try:
            if self.max_memory is None:
                tile, self.planned_budget = default_tile(width, height, self.info.depth_num, num_views,
                                                         DEFAULT_MARGIN, self.info.depth_scale)
                return tile
            return choose_tile(width, height, self.info.depth_num, num_views, memory_budget(self.max_memory),
                               DEFAULT_MARGIN, self.info.depth_scale)
        except InputError as exc:
            raise InputError(exc.message, path) from None

    def estimate_prepared(self, images: list[np.ndarray], cams: list[Camera],
                          depth_values: np.ndarray | None = None) -> DepthResult:
        """Like :meth:`estimate` for views already at one network size (multiple of 32)."""
        height, width = images[0].shape[:2]
        tile = self.plan_tile(width, height, len(images))
        values = self.depth_values(cams[0]) if depth_values is None else np.asarray(depth_values, np.float32)
        self.model.check_request(depth_num=len(values))
        feeds = network_inputs(images, cams, values, self.info.image_mean, self.info.image_std,
                               self.info.depth_scale)
        start = time.perf_counter()
        out = self.model.run(**feeds, tile=tile)
        seconds = time.perf_counter() - start
        expected = (height // self.info.depth_scale, width // self.info.depth_scale)
        for name in ("depth", "confidence", "depth_initial"):
            shape = tuple(np.shape(out[name]))
            if shape != (1, *expected):
                raise InputError(f"the model's {name} output is {shape}, not (1, {expected[0]}, {expected[1]}) for a "
                                 f"{width}x{height} input: not an M3VSNet depth model", self.model.path)
        return DepthResult(depth=out["depth"][0], confidence=out["confidence"][0],
                           camera=output_camera(cams[0], values, self.info.depth_scale),
                           depth_initial=out["depth_initial"][0], image=images[0], depth_values=values,
                           seconds=seconds, tile=tile)

