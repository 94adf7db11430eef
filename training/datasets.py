"""Training datasets: the DTU training layout, MVSNet-layout scenes and the project's synthetic scenes.

Every dataset yields the contract dict (the cameras of docs/design.md, :mod:`m3vsnet.training.checkpoint`):

* ``images`` ``(N, 3, H, W)`` float32 RGB in [0, 1], view 0 is the reference;
* ``intrinsics`` ``(N, 3, 3)`` of the ``H x W`` input images; ``extrinsics`` ``(N, 4, 4)`` world-to-camera;
* ``depth_values`` ``(D,)`` the reference's depth hypotheses, spaced by the inference's rule
  (``depth_sampling``: :func:`m3vsnet.runtime.geometry.cameras.depth_sampling_of`);
* ``depth_gt`` ``(H/4, W/4)`` only where ground truth exists (0 = invalid).  It is for validation
  metrics only: the training loss never sees it.

Images are brought to the training size with :func:`m3vsnet.runtime.geometry.preprocess.prepare_view`
(scale to cover, centre crop; the camera changes with the pixels), or, with ``crop="random"``
(``TrainConfig.native_crop``), cut at their own scale by :func:`native_crops`: the network then
trains on windows with the texture scale of full-size inference at the cost of a small input.  Ground truth follows the
same change exactly: each pixel of the new 1/4 grid takes the nearest pixel of the old one
(:func:`resample_depth`), so invalid zeros never blend into valid depths.

Pseudo-labels (self-training, ``m3vsnet pseudo-label``) are cut the same way: a scenes dataset given
a labels folder adds ``label_depth`` and ``label_weight`` ``(H/4, W/4)`` (0 = no label) to every
sample, each label map resampled from its own camera (:data:`LABEL_LAYOUT`) onto the sample's depth
grid by :func:`resample_depth`, exactly like the ground truth.  The loss sees them; it never sees
``depth_gt``.
"""

from __future__ import annotations

import logging
import os
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, describe_sampling
from m3vsnet.runtime.layouts.dtu import (DTU_DEPTH_RANGE, DTU_TRAIN_SCANS, DTU_VAL_SCANS, DTUTrainingLayout, find_scans,
                                         is_dtu_training_layout, load_dtu_training)
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.geometry.preprocess import cover_view, crop_view, fit_max_side, prepare_view
from m3vsnet.runtime.layouts.mvsnet import Scene
from m3vsnet.runtime.layouts.scenes import find_scene_folders, read_scene

log = logging.getLogger("m3vsnet")

#: Depth-map scale of the network (the contract's H/4, W/4).
DEPTH_SCALE = 4
#: How :func:`make_sample` brings views to the training size: ``None`` = whole views resized
#: (:func:`prepare_view`); ``"random"`` / ``"centre"`` = a window at the images' own scale
#: (:func:`native_crops`), the reference's at a random place / at the centre.
CROP_MODES = (None, "random", "centre")
#: Where a view's pseudo-labels lie in a labels folder (``m3vsnet pseudo-label``): the sparse depth (0 = none),
#: its weight, and the camera of that grid (the depth-map camera of the image as the labelling network saw it).
LABEL_LAYOUT = {"depth": "{scene}/depth/{view:08d}.pfm", "weight": "{scene}/weight/{view:08d}.pfm",
                "cam": "{scene}/cams/{view:08d}_cam.txt"}


def label_paths(labels: str | os.PathLike, scene: str, view: int) -> dict[str, Path]:
    """The files of one view's pseudo-labels in a labels folder (:data:`LABEL_LAYOUT`)."""
    return {key: Path(labels) / pattern.format(scene=scene, view=view) for key, pattern in LABEL_LAYOUT.items()}


def read_pseudo_label(labels: str | os.PathLike, scene: str, view: int) -> tuple[np.ndarray, np.ndarray, Camera] | None:
    """``(depth, weight, camera)`` of a view's pseudo-labels, or None when the view has none.

    :class:`InputError` (naming the file) when the files are there but do not fit each other.
    """
    paths = label_paths(labels, scene, view)
    if not paths["depth"].is_file():
        return None
    depth = read_pfm(paths["depth"])
    weight = read_pfm(paths["weight"]) if paths["weight"].is_file() else None
    if weight is None:
        raise InputError("pseudo-label depth has no weight map beside it", paths["weight"])
    if depth.ndim != 2 or weight.shape != depth.shape:
        raise InputError(f"pseudo-label weight {weight.shape} does not fit its depth {depth.shape}", paths["weight"])
    cam = read_cam(paths["cam"])
    valid = np.isfinite(depth) & (depth > 0) & np.isfinite(weight) & (weight > 0)
    return (np.where(valid, depth, 0).astype(np.float32), np.where(valid, weight, 0).astype(np.float32), cam)


def ranged_camera(cam: Camera, depth_min: float = 0.0, depth_max: float = 0.0) -> Camera:
    """``cam`` with ``depth_min`` / ``depth_max`` > 0 in place of its cam file's ends."""
    if depth_min <= 0 and depth_max <= 0:
        return cam
    near = float(depth_min) if depth_min > 0 else float(cam.depth_min)
    far = float(depth_max) if depth_max > 0 else cam.resolved_depth_max()
    if far <= near:
        raise InputError(f"depth range {near:g}..{far:g} is empty")
    return replace(cam, depth_min=near, depth_max=far, range_bound=None)  # the range given, not the layout's


def depth_hypotheses(cam: Camera, depth_num: int, depth_min: float = 0.0, depth_max: float = 0.0,
                     sampling: str = "auto") -> np.ndarray:
    """``depth_num`` hypotheses over the camera's range, by the same rule as inference
    (:meth:`Camera.depth_hypotheses`: ``sampling`` auto is inverse depth for wide ranges); ``depth_min`` /
    ``depth_max`` > 0 override the cam file's ends."""
    return ranged_camera(cam, depth_min, depth_max).depth_hypotheses(depth_num, sampling)


def resample_depth(depth: np.ndarray, cam_from: Camera, cam_to: Camera, size_to: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resampling of a depth map between two cameras that differ only in K.

    ``depth`` lives on ``cam_from``'s pixel grid; the result ``(height, width)`` of ``size_to``
    on ``cam_to``'s (both are cameras *of the depth maps*).  Pixels that map outside are 0.
    """
    width, height = size_to
    k_from, k_to = cam_from.intrinsic, cam_to.intrinsic
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    # x = (u - cx') / fx' is the same normalised ray in both cameras.
    map_u = (u - k_to[0, 2]) / k_to[0, 0] * k_from[0, 0] + k_from[0, 2]
    map_v = (v - k_to[1, 2]) / k_to[1, 1] * k_from[1, 1] + k_from[1, 2]
    grid_u, grid_v = np.meshgrid(map_u.astype(np.float32), map_v.astype(np.float32))
    return cv2.remap(depth.astype(np.float32), grid_u, grid_v, interpolation=cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def seen_by_a_source(depth: np.ndarray, cam: Camera, sources: list[Camera], size: tuple[int, int]) -> np.ndarray:
    """bool ``(h, w)``: the pixels of ``depth`` (on ``cam``'s grid, 0 = none) whose point at that depth lies
    in front of at least one source camera and inside its ``size`` = ``(w, h)`` grid.

    A label no source window sees cannot be matched by the cost volume: the network can only guess
    there, and the label would teach it to.
    """
    rows, cols = np.nonzero(depth > 0)
    seen = np.zeros(depth.shape, bool)
    if not rows.size or not sources:
        return seen
    points = cam.unproject(np.stack([cols, rows], axis=1).astype(np.float64), depth[rows, cols])
    inside = np.zeros(rows.size, bool)
    width, height = size
    for source in sources:
        pixel, z = source.project(points)
        with np.errstate(invalid="ignore"):
            inside |= (z > 0) & (pixel[:, 0] > -0.5) & (pixel[:, 0] < width - 0.5) \
                & (pixel[:, 1] > -0.5) & (pixel[:, 1] < height - 0.5)
    seen[rows, cols] = inside
    return seen


def native_crops(images: list[np.ndarray], cams: list[Camera], width: int, height: int, depth: float,
                 origin: tuple[int, int] | None = None) -> list[tuple[np.ndarray, Camera]]:
    """``width x height`` windows of the views at their own scale (cameras follow), reference first.

    The reference's window has its top-left pixel at ``origin`` (default: centred), moved down to a
    multiple of :data:`DEPTH_SCALE` so that its depth grid is a sub-grid of the view's; each source's
    window is centred where the reference window's centre at depth ``depth`` projects (clamped to
    the image), so that the sources see what the reference crop sees.  A view smaller than the
    window is first scaled up to cover it.
    """
    views = [cover_view(image, cam, width, height, grow_only=True) for image, cam in zip(images, cams)]
    ref_image, ref_cam = views[0]
    h, w = ref_image.shape[:2]
    x0, y0 = origin if origin is not None else ((w - width) // 2, (h - height) // 2)
    x0, y0 = int(np.clip(x0, 0, w - width)), int(np.clip(y0, 0, h - height))
    # On the 1/4 grid: the window's depth grid is then a sub-grid of the view's, and labels and ground
    # truth made on the view's grid land on their own pixels (nearest resampling shifts nothing).
    x0, y0 = x0 - x0 % DEPTH_SCALE, y0 - y0 % DEPTH_SCALE
    centre = np.array([x0 + (width - 1) / 2, y0 + (height - 1) / 2])
    point = ref_cam.unproject(centre, np.asarray(depth))
    crops = [crop_view(ref_image, ref_cam, x0, y0, width, height)]
    for image, cam in views[1:]:
        h, w = image.shape[:2]
        pixel, z = cam.project(point)
        if not (z > 0 and np.all(np.isfinite(pixel))):
            pixel = np.array([(w - 1) / 2, (h - 1) / 2])
        sx = int(np.clip(round(pixel[0] - (width - 1) / 2), 0, w - width))
        sy = int(np.clip(round(pixel[1] - (height - 1) / 2), 0, h - height))
        crops.append(crop_view(image, cam, sx, sy, width, height))
    return crops


def make_sample(images: list[np.ndarray], cams: list[Camera], width: int, height: int, depth_num: int,
                depth_min: float = 0.0, depth_max: float = 0.0,
                depth_gt: tuple[np.ndarray, Camera] | None = None, crop: str | None = None,
                rng: np.random.Generator | None = None,
                labels: tuple[np.ndarray, np.ndarray, Camera] | tuple[()] | None = None,
                sampling: str = "auto", origin: tuple[int, int] | None = None,
                max_side: int = 0) -> dict[str, torch.Tensor]:
    """The contract dict of one sample from RGB uint8 images and their cameras (reference first).

    ``depth_gt`` = (depth map, the camera of that depth map) of the reference, if known.
    ``crop`` is one of :data:`CROP_MODES`; ``"random"`` draws the reference window from ``rng``.
    ``labels`` = (pseudo-label depth, weight, the camera of their grid) of the reference: cut like
    ``depth_gt`` into ``label_depth`` / ``label_weight`` (labels that no source window sees are dropped,
    :func:`seen_by_a_source`); ``()``: both all zero (a view without
    labels in a labelled dataset); None: no label keys.  ``sampling`` spaces the hypotheses
    (:func:`depth_hypotheses`); ``origin`` (with a ``crop``) places the reference window's top-left pixel there;
    ``max_side`` > 0 first shrinks the views to that longer side (the scale of inference with ``--max-side``).
    """
    hypotheses = depth_hypotheses(cams[0], depth_num, depth_min, depth_max, sampling)
    if max_side > 0:
        images, cams = zip(*[fit_max_side(image, cam, max_side) for image, cam in zip(images, cams)])
    if crop is None:
        prepared = [prepare_view(image, cam, width, height) for image, cam in zip(images, cams)]
    else:
        if origin is None and crop == "random":
            h, w = images[0].shape[:2]
            rng = rng if rng is not None else np.random.default_rng()
            origin = (int(rng.integers(0, max(w - width, 0) + 1)), int(rng.integers(0, max(h - height, 0) + 1)))
        middle = float(hypotheses[len(hypotheses) // 2])
        prepared = native_crops(images, cams, width, height, middle, origin)
    stack = np.stack([image for image, _ in prepared]).astype(np.float32) / 255.0
    sample = {
        "images": torch.from_numpy(np.ascontiguousarray(stack.transpose(0, 3, 1, 2))),
        "intrinsics": torch.from_numpy(np.stack([cam.intrinsic for _, cam in prepared]).astype(np.float32)),
        "extrinsics": torch.from_numpy(np.stack([cam.extrinsic for _, cam in prepared]).astype(np.float32)),
        "depth_values": torch.from_numpy(hypotheses),
    }
    if depth_gt is not None:
        depth, depth_cam = depth_gt
        target = depth_map_camera(prepared[0][1], DEPTH_SCALE)
        sample["depth_gt"] = torch.from_numpy(
            resample_depth(depth, depth_cam, target, (width // DEPTH_SCALE, height // DEPTH_SCALE)))
    if labels is not None:
        grid = (width // DEPTH_SCALE, height // DEPTH_SCALE)
        if labels:
            label_depth, label_weight, label_cam = labels
            target = depth_map_camera(prepared[0][1], DEPTH_SCALE)
            depth = resample_depth(label_depth, label_cam, target, grid)
            weight = resample_depth(label_weight, label_cam, target, grid)
            seen = seen_by_a_source(depth, target, [depth_map_camera(cam, DEPTH_SCALE) for _, cam in prepared[1:]],
                                    grid)
            sample["label_depth"] = torch.from_numpy(np.where(seen, depth, 0).astype(np.float32))
            sample["label_weight"] = torch.from_numpy(np.where(seen, weight, 0).astype(np.float32))
        else:
            sample["label_depth"] = torch.zeros(grid[1], grid[0])
            sample["label_weight"] = torch.zeros(grid[1], grid[0])
    return sample


class CroppingMixin:
    """The crop mode and its per-epoch random stream, shared by the datasets.

    The window of sample ``i`` in epoch ``e`` comes from ``default_rng([seed, e, i])``: the same
    on every worker and after ``--resume``; the training loop calls :meth:`set_epoch`.
    """

    crop: str | None = None
    crop_seed: int = 0
    epoch: int = 0
    depth_sampling: str = "auto"

    def reference_cameras(self) -> list[Camera]:
        """The reference camera of every sample, its depth range as the hypotheses span it."""
        raise NotImplementedError

    def describe_sampling(self) -> str:
        """How the hypotheses of the samples are spaced, in one line (:func:`describe_sampling`)."""
        return describe_sampling(self.depth_sampling, self.reference_cameras())

    def set_crop(self, crop: str | None, seed: int = 0) -> None:
        if crop not in CROP_MODES:
            raise ValueError(f"crop must be one of {CROP_MODES}, not {crop!r}")
        self.crop, self.crop_seed = crop, seed

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def crop_rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.crop_seed, self.epoch, index])


class DTUTrainingDataset(CroppingMixin, Dataset):
    """The DTU training layout: one sample per (scan, reference view, lighting).

    Every lighting is its own sample (7 per view by default); the sources are the reference's best
    ``num_views - 1`` views from ``Cameras/pair.txt`` under the same lighting.  The depth range
    defaults to the paper's 425..935 mm.
    """

    def __init__(self, root: str | os.PathLike, num_views: int = 3, depth_num: int = 192, width: int = 640,
                 height: int = 512, scans: list[int] | None = None, lightings: list[int] | tuple[int, ...] = range(7),
                 depth_min: float = 0.0, depth_max: float = 0.0, layout: DTUTrainingLayout | None = None,
                 depth_sampling: str = "auto", max_side: int = 0):
        self.layout = layout or load_dtu_training(root, scans, tuple(lightings))
        self.depth_sampling, self.max_side = depth_sampling, max_side
        self.num_views, self.depth_num, self.width, self.height = num_views, depth_num, width, height
        self.depth_min = depth_min if depth_min > 0 else DTU_DEPTH_RANGE[0]
        self.depth_max = depth_max if depth_max > 0 else DTU_DEPTH_RANGE[1]
        self.samples: list[tuple[int, int, int, list[int]]] = []
        for scan in self.layout.scans:
            for ref in self.layout.views:
                sources = self.layout.sources(ref, num_views - 1)
                if len(sources) < num_views - 1:
                    continue
                for light in self.layout.lightings:
                    self.samples.append((scan, ref, light, sources))
        if not self.samples:
            raise InputError(f"no view of the DTU layout has {num_views - 1} sources in pair.txt",
                             self.layout.root / "Cameras" / "pair.txt")

    def __len__(self) -> int:
        return len(self.samples)

    def describe(self, index: int) -> str:
        scan, ref, light, sources = self.samples[index]
        return f"scan{scan} view {ref} light {light} sources {sources}"

    def reference_cameras(self) -> list[Camera]:
        return [ranged_camera(self.layout.cameras[ref], self.depth_min, self.depth_max)
                for _, ref, _, _ in self.samples]

    def reference_size(self, index: int) -> tuple[int, int]:
        """``(width, height)`` of the reference image of sample ``index``."""
        scan, ref, light, _ = self.samples[index]
        height, width = self.layout.read_image(scan, ref, light).shape[:2]
        return shrunk_size((width, height), self.max_side)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.sample(index)

    def sample(self, index: int, origin: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """Sample ``index``, its reference window at ``origin`` (None: by the crop mode)."""
        scan, ref, light, sources = self.samples[index]
        views = [ref] + sources
        images = [self.layout.read_image(scan, view, light) for view in views]
        cams = [self.layout.cameras[view] for view in views]
        depth = self.layout.read_depth(scan, ref)
        gt = None if depth is None else (depth, depth_map_camera(cams[0], DEPTH_SCALE))
        return make_sample(images, cams, self.width, self.height, self.depth_num, self.depth_min, self.depth_max, gt,
                           self.crop, self.crop_rng(index), sampling=self.depth_sampling, origin=origin,
                           max_side=self.max_side)


def find_scenes(path: str | os.PathLike) -> list[Path]:
    """``path`` itself if it is a scene (any layout :func:`read_scene` reads: MVSNet, IDR / NeuS, NeRF), else
    its sub-folders that are (sorted)."""
    return find_scene_folders(path)


class MVSNetScenesDataset(CroppingMixin, Dataset):
    """Scenes (one, or a folder of them) of any layout :func:`read_scene` reads, each as it is (the MVSNet
    layout, IDR / NeuS, NeRF): one sample per reference view with enough sources.

    Views are brought to ``width x height`` (cameras adjusted); the hypotheses come from the
    reference's cam file (:func:`depth_hypotheses`).  Ground truth is read where a scene has
    ``gt/depth_4/{id:08d}.pfm`` (the project's synthetic scenes: the depth at
    ``depth_map_camera`` of the scene's camera); it is for validation metrics only.  With ``labels``
    (a folder of ``m3vsnet pseudo-label``), every sample carries its reference's pseudo-labels
    (:data:`LABEL_LAYOUT`, the scene's folder name as the key; all zero for a view without any).
    """

    def __init__(self, path: str | os.PathLike, num_views: int = 3, depth_num: int = 192, width: int = 640,
                 height: int = 512, depth_min: float = 0.0, depth_max: float = 0.0, require_gt: bool = False,
                 labels: str | os.PathLike | None = None, depth_sampling: str = "auto", max_side: int = 0):
        self.num_views, self.depth_num, self.width, self.height = num_views, depth_num, width, height
        self.depth_min, self.depth_max = depth_min, depth_max
        self.depth_sampling, self.max_side = depth_sampling, max_side
        self.labels = Path(labels) if labels else None
        if self.labels is not None and not self.labels.is_dir():
            raise InputError("pseudo-label folder does not exist", self.labels)
        self.scenes: list[Scene] = [read_scene(root) for root in find_scenes(path)]
        self.samples: list[tuple[int, int, list[int]]] = []
        skipped = 0
        for index, scene in enumerate(self.scenes):
            if require_gt and not (scene.root / "gt" / "depth_4").is_dir():
                raise InputError("synthetic scene has no gt/depth_4/ folder (make it with m3vsnet synth)", scene.root)
            for ref in scene.view_ids:
                sources = scene.sources(ref, num_views - 1)
                if len(sources) < num_views - 1:
                    skipped += 1
                    continue
                self.samples.append((index, ref, sources))
        if skipped:
            log.warning("%s: %d reference view(s) have fewer than %d sources in pair.txt and are not used",
                        path, skipped, num_views - 1)
        if not self.samples:
            raise InputError(f"no view has {num_views - 1} sources in pair.txt", path)

    def __len__(self) -> int:
        return len(self.samples)

    def describe(self, index: int) -> str:
        scene, ref, sources = self.samples[index]
        return f"{self.scenes[scene].name} view {ref} sources {sources}"

    def reference_cameras(self) -> list[Camera]:
        return [ranged_camera(self.scenes[scene].views[ref].cam, self.depth_min, self.depth_max)
                for scene, ref, _ in self.samples]

    def gt_path(self, scene: Scene, view: int) -> Path:
        return scene.root / "gt" / "depth_4" / f"{view:08d}.pfm"

    def reference_size(self, index: int) -> tuple[int, int]:
        """``(width, height)`` of the reference image of sample ``index``."""
        scene_index, ref, _ = self.samples[index]
        return shrunk_size(tuple(self.scenes[scene_index].views[ref].size), self.max_side)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.sample(index)

    def sample(self, index: int, origin: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """Sample ``index``, its reference window at ``origin`` (None: by the crop mode)."""
        scene_index, ref, sources = self.samples[index]
        scene = self.scenes[scene_index]
        views = [scene.views[v] for v in [ref] + sources]
        images = [view.read_image() for view in views]
        cams = [view.cam for view in views]
        gt = None
        gt_file = self.gt_path(scene, ref)
        if gt_file.is_file():
            depth = read_pfm(gt_file)
            width, height = views[0].size
            expected = (height // DEPTH_SCALE, width // DEPTH_SCALE)
            if depth.shape != expected:
                raise InputError(f"ground-truth depth must be {expected[1]}x{expected[0]} (1/4 of the image), "
                                 f"not {depth.shape[1] if depth.ndim > 1 else '?'}x{depth.shape[0]}", gt_file)
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
            gt = (depth, depth_map_camera(cams[0], DEPTH_SCALE))
        labels = None
        if self.labels is not None:
            labels = read_pseudo_label(self.labels, scene.name, ref) or ()
        return make_sample(images, cams, self.width, self.height, self.depth_num, self.depth_min, self.depth_max, gt,
                           self.crop, self.crop_rng(index), labels, self.depth_sampling, origin, self.max_side)


def shrunk_size(size: tuple[int, int], max_side: int) -> tuple[int, int]:
    """``(width, height)`` of an image of ``size`` after :func:`fit_max_side` (``max_side`` 0: as it is)."""
    width, height = size
    scale = max_side / max(width, height) if max_side > 0 else 1.0
    return (width, height) if scale >= 1 else (max(1, round(width * scale)), max(1, round(height * scale)))


def window_origins(size: tuple[int, int], window: tuple[int, int]) -> list[tuple[int, int]]:
    """Top-left pixels of the fewest ``window`` = ``(w, h)`` windows, evenly spread on the 1/4 grid, that
    cover an image of ``size`` = ``(width, height)`` (one window where the image is no larger)."""
    def starts(length: int, extent: int) -> list[int]:
        count = max(1, -(-length // extent))  # ceil
        last = max(length - extent, 0)
        spread = np.linspace(0, last, count) if count > 1 else np.zeros(1)
        return sorted({int(round(v)) - int(round(v)) % DEPTH_SCALE for v in spread} | {last - last % DEPTH_SCALE})

    return [(x, y) for y in starts(size[1], window[1]) for x in starts(size[0], window[0])]


class WindowGrid(Dataset):
    """Fixed windows that cover the whole of each reference image of the samples ``indices`` of a dataset
    cut at the images' own scale (:meth:`MVSNetScenesDataset.sample` at each of :func:`window_origins`):
    a validation that scores every part of the views, not only their centres or the training windows."""

    def __init__(self, dataset, indices: list[int]):
        self.dataset = dataset
        window = (dataset.width, dataset.height)
        self.items = [(index, origin) for index in indices
                      for origin in window_origins(dataset.reference_size(index), window)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        index, origin = self.items[item]
        return self.dataset.sample(index, origin)


def detect_data_kind(path: str | os.PathLike) -> str:
    """``dtu`` for the DTU training layout, ``synthetic`` when the scenes carry ``gt/``, else ``mvsnet``."""
    path = Path(path)
    if is_dtu_training_layout(path):
        return "dtu"
    scenes = find_scenes(path)
    if all((scene / "gt" / "depth_4").is_dir() for scene in scenes):
        return "synthetic"
    return "mvsnet"


def build_dataset(path: str | os.PathLike, kind: str, config, validation: bool = False) -> Dataset:
    """The dataset of ``path`` for a :class:`~m3vsnet.training.config.TrainConfig`.

    For the DTU layout, ``validation`` picks ``config.val_scans`` (else MVSNet's val split present)
    instead of ``config.scans`` (else MVSNet's train split present; all scans when none of them is).
    With ``config.native_crop`` the views are cut at their own scale (:func:`native_crops`): at a
    random place for training, at the centre for validation.  The training set (not validation)
    carries ``config.pseudo_labels`` when it names a folder.
    """
    if kind == "auto":
        kind = detect_data_kind(path)
    common = dict(num_views=config.num_views, depth_num=config.depth_num, width=config.width,
                  height=config.height, depth_min=config.depth_min, depth_max=config.depth_max,
                  depth_sampling=getattr(config, "depth_sampling", "auto"), max_side=getattr(config, "max_side", 0))
    labels = None if validation else (getattr(config, "pseudo_labels", "") or None)
    if kind == "dtu":
        present = find_scans(path)
        if validation:
            scans = list(config.val_scans) or [s for s in present if s in DTU_VAL_SCANS]
            if not scans:
                raise InputError("no DTU validation scans (MVSNet's val split) in this layout", path)
        else:
            scans = list(config.scans) or [s for s in present if s in DTU_TRAIN_SCANS] or present
        if labels:
            raise InputError("pseudo-labels are read for MVSNet-layout scenes, not the DTU training layout", path)
        dataset = DTUTrainingDataset(path, scans=scans, lightings=config.lightings, **common)
    elif kind in ("mvsnet", "synthetic"):
        dataset = MVSNetScenesDataset(path, require_gt=kind == "synthetic", labels=labels, **common)
    else:
        raise InputError(f"unknown data kind {kind!r}", path)
    if getattr(config, "native_crop", False):
        dataset.set_crop("centre" if validation else "random", config.seed)
    return dataset
