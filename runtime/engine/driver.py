"""Depth maps with an exported model: a Python API on arrays and a scene-folder driver.

* :class:`DepthEstimator` runs one reference view with its sources (arrays in memory):
  ``DepthEstimator(model_path).estimate(images, cams) -> DepthResult``.
* :func:`infer_scene` runs every view of an MVSNet-layout scene and writes, atomically::

      OUT/images/{id:08d}.png        the reference image as the network saw it
      OUT/cams/{id:08d}_cam.txt      the camera of the depth map (1/4 of the network input)
      OUT/depth/{id:08d}.pfm         refined depth (1/4 of the network input)
      OUT/confidence/{id:08d}.pfm    probability mass around the depth
      OUT/preview/{id:08d}_depth.png, {id:08d}_confidence.png
      OUT/pair.txt                   the view selection used

Camera conventions: :mod:`m3vsnet.runtime.geometry.cameras`.  Nothing here imports torch.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, relative_projections
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import read_image, write_image
from m3vsnet.runtime.engine.memory import (check_memory, choose_tile, default_tile, estimate_view_memory, memory_budget,
                                    peak_rss)
from m3vsnet.runtime.engine.model import DepthModel
from m3vsnet.runtime.formats.pairfile import format_pairs
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.geometry.preprocess import network_size, prepare_view
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.engine.tiling import DEFAULT_MARGIN

log = logging.getLogger("m3vsnet")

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


def normalise_images(images: list[np.ndarray], mean, std) -> np.ndarray:
    """uint8 RGB ``(H, W, 3)`` images to the network input ``(1, N, 3, H, W)``: ``(x / 255 - mean) / std``."""
    stack = np.stack(images).astype(np.float32) / 255.0
    stack = (stack - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(stack.transpose(0, 3, 1, 2)[None])


def network_inputs(images: list[np.ndarray], cams: list[Camera], depth_values: np.ndarray, mean, std,
                   depth_scale: int = 4) -> dict[str, np.ndarray]:
    """The four network inputs for prepared views (reference first, all the same size)."""
    ref_map = depth_map_camera(cams[0], depth_scale)
    src_maps = [depth_map_camera(cam, depth_scale) for cam in cams[1:]]
    return {
        "images": normalise_images(images, mean, std),
        "proj_matrices": relative_projections(ref_map, src_maps)[None],
        "depth_values": np.asarray(depth_values, np.float32).reshape(1, -1),
        "inv_intrinsics": np.linalg.inv(ref_map.intrinsic).astype(np.float32)[None],
    }


def output_camera(cam: Camera, depth_values: np.ndarray, depth_scale: int = 4) -> Camera:
    """The depth map's camera, its depth line set to the hypotheses actually used."""
    near, far, num = float(depth_values[0]), float(depth_values[-1]), len(depth_values)
    return replace(depth_map_camera(cam, depth_scale), depth_min=near, depth_interval=(far - near) / (num - 1),
                   depth_num=num, depth_max=far)


#: The run's record of the model that made its depth maps (fusion reads its confidence threshold).
MODEL_RECORD = "model.json"


def write_model_record(out_dir: Path, info) -> None:
    """``RUN/model.json``: the model's file, D and its measured fusion confidence threshold (or null)."""
    path = getattr(info, "path", None)
    record = {"model": str(path) if path is not None else None, "depth_num": info.depth_num,
              "confidence_threshold": getattr(info, "confidence_threshold", None)}
    atomic_write_text(out_dir / MODEL_RECORD, json.dumps(record, indent=1) + "\n")


def model_confidence_threshold(run_dir: str | os.PathLike) -> float | None:
    """The confidence threshold recorded for the model of a run (None: none recorded, or no record)."""
    path = Path(run_dir) / MODEL_RECORD
    try:
        value = json.loads(path.read_text()).get("confidence_threshold")
    except (OSError, ValueError, AttributeError):
        return None
    return float(value) if isinstance(value, (int, float)) and 0.0 <= value <= 1.0 else None


class DepthEstimator:
    """Depth maps from views in memory with an exported model (one session, reused).

    >>> est = DepthEstimator("model.onnx")                            # doctest: +SKIP
    >>> result = est.estimate([ref_rgb, src1_rgb, src2_rgb], [ref_cam, cam1, cam2])  # doctest: +SKIP
    """

    def __init__(self, model: str | os.PathLike | DepthModel | None = None, threads: int | None = None,
                 inverse_depth: bool = False, max_side: int | None = None, max_memory: float | None = None,
                 resize_mode: str = "crop", tile: int | None = None, backend: str = "auto",
                 precision: str = "auto"):
        self.model = (model if isinstance(model, DepthModel)
                      else DepthModel(model, threads, backend=backend, precision=precision))
        self.info = self.model.info
        self.inverse_depth = inverse_depth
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
                "depth_num": self.info.depth_num, "inverse_depth": self.inverse_depth,
                "resize_mode": self.resize_mode}

    def input_size(self, width: int, height: int) -> tuple[int, int]:
        """The network input size for an image of ``width x height`` (``max_side``, multiple of 32)."""
        return network_size(width, height, self.max_side, self.info.size_multiple)

    def prepare(self, image: np.ndarray, cam: Camera, size: tuple[int, int]) -> tuple[np.ndarray, Camera]:
        """One view brought to the network input ``size`` (width, height), camera adjusted."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"images must be uint8 RGB (H, W, 3) arrays, not {image.dtype} {image.shape}")
        return prepare_view(image, cam, size[0], size[1], self.resize_mode)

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

    def depth_values(self, ref_cam: Camera) -> np.ndarray:
        """The model's D hypotheses over the reference camera's depth range."""
        return ref_cam.depth_hypotheses(self.info.depth_num, self.inverse_depth)

    def estimate(self, images: list[np.ndarray], cams: list[Camera], depth_values: np.ndarray | None = None,
                 size: tuple[int, int] | None = None) -> DepthResult:
        """Depth of ``images[0]`` from it and its sources ``images[1:]`` (uint8 RGB, any sizes).

        Views are brought to ``size`` (default: the reference's size, shrunk to ``max_side`` and floored
        to a multiple of 32) with their cameras; hypotheses come from the reference camera unless given.
        """
        if len(images) != len(cams):
            raise InputError(f"{len(images)} images but {len(cams)} cameras")
        self.check_request(num_views=len(images))
        if size is None:
            height, width = np.asarray(images[0]).shape[:2]
            size = self.input_size(width, height)
        prepared = [self.prepare(image, cam, size) for image, cam in zip(images, cams)]
        return self.estimate_prepared([p[0] for p in prepared], [p[1] for p in prepared], depth_values)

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


# --- scene driver -----------------------------------------------------------------------------
@dataclass
class InferOptions:
    """Options of :func:`infer_scene` (one per ``m3vsnet infer`` flag)."""

    model: str | os.PathLike | None = None
    num_views: int | None = None        # reference + sources; None = the model's, or 3 when dynamic
    depth_num: int | None = None        # checked against the model's D when given
    max_side: int | None = None
    inverse_depth: bool = False
    resume: bool = False
    views: list[int] | None = None      # reference views to run (default: all with sources)
    threads: int | None = None
    max_memory: float | None = None     # GiB
    tile: int | None = None             # tile side in depth-map pixels; None = chosen from the memory budget
    depth_line: str = "auto"
    resize_mode: str = "crop"
    progress: bool = True
    backend: str = "auto"               # see m3vsnet.runtime.engine.backends
    precision: str = "auto"


@dataclass
class InferSummary:
    """What :func:`infer_scene` did, with timings in seconds and peak memory in bytes."""

    out_dir: Path
    views_done: list[int] = field(default_factory=list)
    views_skipped: list[int] = field(default_factory=list)
    views_without_sources: list[int] = field(default_factory=list)
    input_size: tuple[int, int] = (0, 0)
    depth_num: int = 0
    num_views: int = 0
    seconds_total: float = 0.0
    seconds_network: float = 0.0
    seconds_read: float = 0.0
    seconds_write: float = 0.0
    peak_memory: int = 0
    memory_budget: int = 0               # bytes a view may use (--max-memory, else the default budget)
    tile: tuple[int, int] | None = None  # tile (w, h) of the network's cost volume (None = untiled)
    redone: str | None = None            # why views complete on disk were computed again (changed settings)
    settings: dict = field(default_factory=dict)  # what the depth maps were made with (settings.json)
    network: str = ""                    # what ran the network (engine, precisions)

    @property
    def seconds_per_view(self) -> float:
        return self.seconds_network / len(self.views_done) if self.views_done else 0.0

    def as_dict(self) -> dict:
        return {"out_dir": str(self.out_dir), "views_done": self.views_done, "views_skipped": self.views_skipped,
                "views_without_sources": self.views_without_sources, "input_size": list(self.input_size),
                "depth_num": self.depth_num, "num_views": self.num_views,
                "seconds_total": round(self.seconds_total, 3), "seconds_network": round(self.seconds_network, 3),
                "seconds_read": round(self.seconds_read, 3), "seconds_write": round(self.seconds_write, 3),
                "seconds_per_view": round(self.seconds_per_view, 3), "peak_memory_bytes": self.peak_memory,
                "memory_budget_bytes": self.memory_budget, "tile": list(self.tile) if self.tile else None,
                "redone": self.redone, "network": self.network}

    def format(self) -> str:
        width, height = self.input_size
        return (f"{len(self.views_done)} views done, {len(self.views_skipped)} skipped (complete)"
                + (f", {len(self.views_without_sources)} without sources" if self.views_without_sources else "")
                + f"; input {width}x{height}, D={self.depth_num}, N={self.num_views}"
                + (f", tiles of {self.tile[0]}x{self.tile[1]}" if self.tile else "") + "; "
                f"{self.seconds_per_view:.2f} s/view in the network, total {self.seconds_total:.1f} s "
                f"(read {self.seconds_read:.1f}, network {self.seconds_network:.1f}, write {self.seconds_write:.1f}); "
                f"peak memory {self.peak_memory / 1024 ** 3:.2f} GiB (budget {self.memory_budget / 1024 ** 3:.1f} GiB) "
                f"-> {self.out_dir}")


def view_outputs(out_dir: Path, view_id: int) -> dict[str, Path]:
    """The files one reference view writes (all of them exist once the view is complete)."""
    name = f"{view_id:08d}"
    return {"image": out_dir / "images" / f"{name}.png", "cam": out_dir / "cams" / f"{name}_cam.txt",
            "confidence": out_dir / "confidence" / f"{name}.pfm",
            "preview_depth": out_dir / "preview" / f"{name}_depth.png",
            "preview_confidence": out_dir / "preview" / f"{name}_confidence.png",
            "depth": out_dir / "depth" / f"{name}.pfm"}


#: The file beside a run's outputs recording what its depth maps were made with.
SETTINGS_FILE = "settings.json"
#: The run's output subfolders (where interrupted writes may have left hidden temporary files).
OUTPUT_FOLDERS = ("images", "cams", "depth", "confidence", "preview")


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's content (a model of a few MB hashes in milliseconds)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_settings(out_dir: Path) -> dict | None:
    """The inference settings a run folder records (None when it records none or the file is unreadable)."""
    try:
        recorded = json.loads((out_dir / SETTINGS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return recorded.get("inference") if isinstance(recorded, dict) else None


def settings_differences(old: dict, new: dict) -> list[str]:
    """``"key old -> new"`` for every setting that differs (the model by content, not only by path)."""
    differences = []
    for key in sorted(set(old) | set(new)):
        if key == "model" and old.get("model_sha256") == new.get("model_sha256"):
            continue  # the same model file, moved or copied
        if old.get(key) != new.get(key):
            before, after = old.get(key), new.get(key)
            if key == "model_sha256":
                before, after = str(before)[:12], str(after)[:12]
            if isinstance(before, list):
                before = "x".join(map(str, before))
            if isinstance(after, list):
                after = "x".join(map(str, after))
            differences.append(f"{key} {before} -> {after}")
    return differences


def complete_views(out_dir: Path) -> list[int]:
    """Ids of the views whose every output exists in a run folder."""
    depth_dir = out_dir / "depth"
    if not depth_dir.is_dir():
        return []
    ids = sorted(int(p.stem) for p in depth_dir.glob("*.pfm") if p.stem.isdigit() and not p.name.startswith("."))
    return [i for i in ids if all(p.is_file() for p in view_outputs(out_dir, i).values())]


def remove_stale_temporaries(out_dir: Path) -> int:
    """Remove the hidden temporary files an interrupted run (kill -9) left in a run's folders; returns
    how many.  Only names of :func:`m3vsnet.runtime.formats.atomic.atomic_path`'s form (``.NAME.XXXX.ext``)."""
    removed = 0
    for folder in (out_dir, *(out_dir / name for name in OUTPUT_FOLDERS)):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if path.name.startswith(".") and path.name.count(".") >= 3 and path.is_file():
                path.unlink()
                removed += 1
    return removed


def colour_depth(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """An RGB picture of a depth map over ``near..far`` (OpenCV's turbo colormap; invalid pixels black)."""
    scaled = np.clip((depth - near) / max(far - near, 1e-12), 0, 1)
    picture = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    picture[~np.isfinite(depth) | (depth <= 0)] = 0
    return picture


def colour_confidence(confidence: np.ndarray) -> np.ndarray:
    """An RGB picture of a confidence map in [0, 1] (OpenCV's viridis colormap)."""
    scaled = (np.clip(np.nan_to_num(confidence), 0, 1) * 255).astype(np.uint8)
    return cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()


def write_view(out_dir: Path, view_id: int, result: DepthResult) -> None:
    """Write one view's outputs atomically, the depth map last (its presence marks a complete view)."""
    paths = view_outputs(out_dir, view_id)
    write_image(paths["image"], result.image)
    write_cam(paths["cam"], result.camera)
    write_pfm(paths["confidence"], result.confidence.astype(np.float32))
    write_image(paths["preview_depth"], colour_depth(result.depth, result.camera.depth_min,
                                                     result.camera.resolved_depth_max()))
    write_image(paths["preview_confidence"], colour_confidence(result.confidence))
    write_pfm(paths["depth"], result.depth.astype(np.float32))


def _common_size(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    return collections.Counter(sizes).most_common(1)[0][0]


def infer_scene(scene_dir: str | os.PathLike, out_dir: str | os.PathLike, options: InferOptions | None = None,
                estimator: DepthEstimator | None = None) -> InferSummary:
    """Depth and confidence maps of every reference view of an MVSNet-layout scene, written to ``out_dir``.

    ``estimator`` (default: a :class:`DepthEstimator` of ``options.model``) may be any estimator with
    its interface, e.g. :class:`m3vsnet.runtime.engine.planesweep.PlaneSweepEstimator` (the classical baseline).

    All views are brought to one network input size (the scene's most common image size, shrunk to
    ``max_side`` and floored to a multiple of 32).  Returns a summary with timings; ``resume`` skips
    views whose outputs are complete.
    """
    options = options or InferOptions()
    start = time.perf_counter()
    out_dir = Path(out_dir)
    scene = load_scene(scene_dir, depth_line=options.depth_line)
    if estimator is None:
        estimator = DepthEstimator(options.model, options.threads, options.inverse_depth, options.max_side,
                                   options.max_memory, options.resize_mode, options.tile, options.backend,
                                   options.precision)
    info = estimator.info
    if hasattr(info, "describe"):
        log.info("model %s", info.describe())
    estimator.check_request(depth_num=options.depth_num, num_views=options.num_views)
    num_views = options.num_views or info.num_views or DEFAULT_NUM_VIEWS
    width, height = estimator.input_size(*_common_size([v.size for v in scene.views.values()]))
    summary = InferSummary(out_dir=out_dir, input_size=(width, height), depth_num=info.depth_num,
                           num_views=num_views, memory_budget=memory_budget(options.max_memory))
    summary.network = estimator.describe_run() if hasattr(estimator, "describe_run") else ""
    if summary.network:
        log.info("%s: %s", scene.name, summary.network)

    if num_views > len(scene.views):
        raise InputError(f"--views {num_views} asks for {num_views - 1} sources per depth map, but the scene has "
                         f"{len(scene.views)} views", scene.root)
    refs = options.views if options.views is not None else scene.view_ids
    unknown = [ref for ref in refs if ref not in scene.views]
    if unknown:
        raise InputError(f"views {unknown} are not in the scene", scene.root)
    plan: dict[int, list[int]] = {}
    for ref in refs:
        sources = scene.sources(ref, num_views - 1)
        if len(sources) < num_views - 1 and (info.num_views is not None or not sources):
            log.warning("view %d has %d usable sources in pair.txt, %d needed: skipped", ref, len(sources),
                        num_views - 1)
            summary.views_without_sources.append(ref)
            continue
        plan[ref] = sources
    if not plan:
        raise InputError("no reference view has enough source views in pair.txt", scene.root / "pair.txt")
    summary.tile = estimator.plan_tile(width, height, num_views, scene.root)  # refuses what cannot fit
    # the plane-sweep estimator plans no default budget of its own
    summary.memory_budget = getattr(estimator, "planned_budget", None) or summary.memory_budget
    if summary.tile is not None:
        log.info("%s: the cost volume runs in tiles of %dx%d depth-map pixels (+%d of context) to fit %.1f GiB",
                 scene.root, *summary.tile, DEFAULT_MARGIN, summary.memory_budget / 1024 ** 3)

    # What the depth maps are made with; views on disk made otherwise are never kept as they are.
    settings = {**estimator.settings(), "num_views": num_views, "input_size": [width, height],
                "depth_line": options.depth_line}
    summary.settings = settings
    on_disk = complete_views(out_dir)
    recorded = read_settings(out_dir)
    stale: list[int] = []
    if on_disk and recorded is not None:
        differences = settings_differences(recorded, settings)
        if differences:
            stale = on_disk
            outside = [v for v in on_disk if v not in plan]
            if outside:
                raise InputError(f"views {outside} were made with other settings ({'; '.join(differences)}); "
                                 f"run every view again (no --only) or give another --out", out_dir)
            summary.redone = "; ".join(differences)
            if options.resume:
                log.warning("%s: made with other settings (%s): every view is computed again", out_dir,
                            summary.redone)
    elif on_disk and options.resume:
        log.warning("%s: no %s records what its %d views were made with; they are kept as they are", out_dir,
                    SETTINGS_FILE, len(on_disk))

    # The run's pair.txt keeps every usable source, best first: the network used the first N-1,
    # fusion checks consistency against up to ten of them.
    out_dir.mkdir(parents=True, exist_ok=True)
    removed = remove_stale_temporaries(out_dir)
    if removed:
        log.info("%s: removed %d temporary files of an interrupted run", out_dir, removed)
    for view_id in stale:  # a view made with the old settings must not look complete once they are recorded
        view_outputs(out_dir, view_id)["depth"].unlink()
    atomic_write_text(out_dir / SETTINGS_FILE, json.dumps({"inference": settings}, indent=1) + "\n")
    write_model_record(out_dir, info)
    scores = {ref: dict(scene.pairs.get(ref, [])) for ref in plan}
    atomic_write_text(out_dir / "pair.txt",
                      format_pairs({ref: [(src, scores[ref].get(src, 0.0)) for src in scene.sources(ref)]
                                    for ref in plan}))

    cache: collections.OrderedDict[int, tuple[np.ndarray, Camera]] = collections.OrderedDict()

    def prepared(view_id: int) -> tuple[np.ndarray, Camera]:
        if view_id in cache:
            cache.move_to_end(view_id)
            return cache[view_id]
        view = scene.views[view_id]
        item = estimator.prepare(read_image(view.image_path), view.cam, (width, height))
        cache[view_id] = item
        if len(cache) > 2 * num_views + 4:
            cache.popitem(last=False)
        return item

    todo = [ref for ref in plan
            if not (options.resume and all(p.is_file() for p in view_outputs(out_dir, ref).values()))]
    summary.views_skipped = [ref for ref in plan if ref not in todo]
    progress = _progress(len(todo), options.progress and bool(todo), scene.name)
    try:
        for ref in todo:
            t0 = time.perf_counter()
            views = [prepared(v) for v in [ref] + plan[ref]]
            t1 = time.perf_counter()
            result = estimator.estimate_prepared([v[0] for v in views], [v[1] for v in views])
            t2 = time.perf_counter()
            write_view(out_dir, ref, result)
            t3 = time.perf_counter()
            summary.seconds_read += t1 - t0
            summary.seconds_network += t2 - t1
            summary.seconds_write += t3 - t2
            summary.views_done.append(ref)
            progress.update(1)
    finally:
        progress.close()
    summary.seconds_total = time.perf_counter() - start
    summary.peak_memory = peak_rss()
    return summary


class _NoProgress:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, name: str):
    """A tqdm bar on stderr (views done, rate, ETA), or nothing."""
    if not enabled:
        return _NoProgress()
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a base dependency
        return _NoProgress()
    return tqdm(total=total, desc=f"infer {name}", unit="view", file=sys.stderr, dynamic_ncols=True)
