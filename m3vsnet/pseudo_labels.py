"""Multi-view-consistent pseudo-labels for self-training (``m3vsnet pseudo-label``, :mod:`m3vsnet.cli_pseudo_label`).

For every view of every scene of ``DATA`` (an MVSNet-layout scene or a folder of them, the training
data of ``m3vsnet train``), the depth map is computed at the training scale (the images at their own
size, floored to a multiple of 32, the depth at 1/4 of that) by the exported model through the
torch-free runtime (OpenVINO bf16 where available, :mod:`m3vsnet.runtime.engine.driver`), by the
classical plane sweep (``--method planesweep``), or by both (``--method both``: kept only where the
two agree).  Each depth map is then filtered against its sources from ``pair.txt`` by fusion's
geometric check (:func:`m3vsnet.fusion.consistency.filter_depth_map`): a pixel becomes a label when
it is consistent (reprojection under ``--geo-pixel`` pixels, relative depth under ``--geo-depth``)
with at least ``--geo-views`` of its ``--sources`` sources and its confidence is above
``--photometric``.  The label is the fused depth there (``--label fused``, the default: the mean of the
view's own depth and the agreeing sources' reprojected depths, so that an error one view makes and
its neighbours do not is averaged down) or the view's own depth (``--label reference``: exact depth
in, exact labels out); its weight is the share of the checked sources that agree, times the model's
confidence at the pixel where a confidence map exists (``--no-confidence-weight`` leaves it out).
``--method both`` keeps the model's label only where the plane sweep's label agrees within
``--agree-depth`` (default: the filter's own ``--geo-depth``).

The labels folder (read by ``m3vsnet train --pseudo-labels LABELS``, ``training.datasets.LABEL_LAYOUT``)::

    LABELS/pseudo_labels.json             what made them: model file, its SHA-256, its checkpoint, thresholds
    LABELS/summary.json                   per scene and view: pixels, labels kept, their share and mean weight
    LABELS/SCENE/depth/{id:08d}.pfm       sparse label depth (0 = no label), 1/4 of the labelling input
    LABELS/SCENE/weight/{id:08d}.pfm      the label's weight in (0, 1] (0 = no label)
    LABELS/SCENE/cams/{id:08d}_cam.txt    the camera of that grid
    LABELS/SCENE/infer_{model,planesweep}/  the full depth maps the labels came from (an ``m3vsnet infer`` run)

``--model`` takes an exported ONNX model or a training checkpoint (``.pt``: exported first, at
``--depth-num``, into ``LABELS/model_d{D}.onnx``; needs the ``[train]`` extra).  ``--resume``
continues an interrupted run made with the same settings (the inference resumes view by view, the
labels scene by scene).  Nothing here reads ground truth.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from m3vsnet import __version__
from m3vsnet.fusion.consistency import FilterWorkspace, ProjectedCamera, filter_depth_map
from m3vsnet.fusion.loading import load_run
from m3vsnet.fusion.options import FusionOptions, check_consistency_thresholds
from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
from m3vsnet.runtime.engine.estimator import DepthEstimator
from m3vsnet.runtime.engine.model import resolve_model_path
from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.pairfile import select_sources
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.layouts.scenes import find_scene_folders
from m3vsnet.runtime.hashing import file_sha256
from m3vsnet.runtime.runs.guard import check_output_folder
from m3vsnet.runtime.runs.ownership import LABELS_KIND

log = logging.getLogger("m3vsnet")

METHODS = ("model", "planesweep", "both")
LABEL_KINDS = ("fused", "reference")
RECORD_NAME = "pseudo_labels.json"
SUMMARY_NAME = "summary.json"
SCENE_SUMMARY = "labels.json"


@dataclass
class LabelOptions:
    """How labels are made (everything here is recorded and compared on ``--resume``)."""

    method: str = "model"        #: model | planesweep | both
    num_views: int = 3           #: views per depth map, reference included (the network's N)
    depth_num: int = 192         #: D of the export of a checkpoint, and of the plane sweep
    photometric: float = 0.0     #: keep pixels whose confidence is strictly above this (0: geometry only)
    geo_pixel: float = 1.0       #: reprojection error limit, pixels of the depth map
    geo_depth: float = 0.005     #: relative depth error limit (half of DTU fusion's 0.01: labels more accurate)
    geo_views: int = 3           #: sources that must agree (K)
    num_sources: int = 10        #: sources checked per view, best first from pair.txt
    #: ``both``: the model's and the plane sweep's labels within this relative depth (None: ``geo_depth``)
    agree_depth: float | None = None
    max_side: int | None = None  #: shrink the images to this longer side first (None: their own scale)
    depth_sampling: str = "auto"  #: spacing of the hypotheses (runtime.geometry.cameras.depth_sampling_of)
    label: str = "fused"         #: fused (mean of the consistent views' depths) | reference (the view's own)
    confidence_weight: bool = True  #: the weight also times the confidence where a confidence map exists

    @property
    def agreement(self) -> float:
        """The relative depth within which ``both`` takes the two labels to agree."""
        return self.geo_depth if self.agree_depth is None else self.agree_depth

    def validate(self) -> "LabelOptions":
        if self.method not in METHODS:
            raise InputError(f"--method must be one of {', '.join(METHODS)}, not {self.method!r}")
        check_consistency_thresholds(self.photometric, self.geo_pixel, self.geo_depth)
        if self.label not in LABEL_KINDS:
            raise InputError(f"--label must be one of {', '.join(LABEL_KINDS)}, not {self.label!r}")
        if self.agree_depth is not None and not (self.agree_depth > 0 and np.isfinite(self.agree_depth)):
            raise InputError(f"--agree-depth must be positive, not {self.agree_depth:g}")
        if self.geo_views < 1 or self.num_sources < 1:
            raise InputError("--geo-views and --sources must be at least 1")
        if self.geo_views > self.num_sources:
            raise InputError(f"--geo-views {self.geo_views} cannot exceed --sources {self.num_sources}")
        if self.num_views < 2:
            raise InputError(f"--views must be at least 2, not {self.num_views}")
        return self


# --- one view --------------------------------------------------------------------------------------
def view_labels(ref_depth: np.ndarray, ref_cam, sources: list, confidence: np.ndarray | None,
                options: LabelOptions, workspace=None) -> tuple[np.ndarray, np.ndarray]:
    """The label depth and weight ``(H, W)`` (0 = no label) of one depth map against its sources.

    ``sources``: ``(depth, camera of that depth map)`` per source (cameras or ``ProjectedCamera``).
    A pixel is labelled where :func:`~m3vsnet.fusion.consistency.filter_depth_map` keeps it (at least
    ``geo_views`` agreeing sources); its depth is the fused depth of the agreeing views (``label`` fused)
    or the view's own, its weight the agreeing share times the confidence (``confidence_weight``).
    """
    shape = ref_depth.shape
    if len(sources) < options.geo_views:
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    result = filter_depth_map(ref_depth, ref_cam, sources, confidence if options.photometric > 0 else None,
                              photometric=options.photometric, geo_pixel=options.geo_pixel,
                              geo_depth=options.geo_depth, geo_views=options.geo_views, workspace=workspace)
    depth = np.zeros(shape[0] * shape[1], np.float32)
    if options.label == "fused":
        depth[result.kept_index] = result.kept_depth
    else:
        depth[result.kept_index] = np.asarray(ref_depth, np.float32).reshape(-1)[result.kept_index]
    depth = depth.reshape(shape)
    weight = np.zeros(shape[0] * shape[1], np.float32)
    agreeing = result.candidate_views[np.searchsorted(result.candidate_index, result.kept_index)]
    weight[result.kept_index] = agreeing.astype(np.float32) / len(sources)
    if options.confidence_weight and confidence is not None:
        weight[result.kept_index] *= np.clip(np.asarray(confidence, np.float32).reshape(-1)[result.kept_index], 0, 1)
    return depth, weight.reshape(shape)


def labels_from_run(run_dir: str | os.PathLike, scene_out: str | os.PathLike, options: LabelOptions,
                    progress=None) -> dict[int, tuple[np.ndarray, np.ndarray, object]]:
    """Labels of every view of an inference run folder (``depth/``, ``cams/``, ``pair.txt``,
    ``confidence/``): ``{view id: (label depth, weight, camera of the depth map)}``."""
    views, pairs = load_run(run_dir, FusionOptions(photometric=options.photometric, geo_views=0))
    projected = {view_id: ProjectedCamera.of(view.camera) for view_id, view in views.items()}
    workspace = FilterWorkspace()
    out = {}
    for ref_id, ref in views.items():
        source_ids = select_sources(pairs, ref_id, options.num_sources, set(views))
        depth, weight = view_labels(ref.depth, projected[ref_id], [(views[s].depth, projected[s]) for s in source_ids],
                                    ref.confidence, options, workspace)
        out[ref_id] = (depth, weight, ref.camera)
        if progress is not None:
            progress.update(1)
    return out


def combine_labels(model: tuple[np.ndarray, np.ndarray], sweep: tuple[np.ndarray, np.ndarray],
                   agree_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """``both``: the model's labels where the plane sweep's label agrees within ``agree_depth`` (relative);
    the weight is the smaller of the two."""
    (depth_m, weight_m), (depth_p, weight_p) = model, sweep
    with np.errstate(invalid="ignore", divide="ignore"):
        agree = (depth_m > 0) & (depth_p > 0) & (np.abs(depth_m - depth_p) < agree_depth * depth_m)
    return np.where(agree, depth_m, 0).astype(np.float32), np.where(agree, np.minimum(weight_m, weight_p), 0).astype(
        np.float32)


def write_view_labels(scene_out: Path, view_id: int, depth: np.ndarray, weight: np.ndarray, camera) -> dict:
    """Write one view's labels (atomically; the depth last) and return its summary row."""
    name = f"{view_id:08d}"
    for folder in ("depth", "weight", "cams"):
        (scene_out / folder).mkdir(parents=True, exist_ok=True)
    write_cam(scene_out / "cams" / f"{name}_cam.txt", camera)
    write_pfm(scene_out / "weight" / f"{name}.pfm", weight.astype(np.float32))
    write_pfm(scene_out / "depth" / f"{name}.pfm", depth.astype(np.float32))
    kept = int(np.count_nonzero(depth > 0))
    return {"pixels": int(depth.size), "kept": kept, "fraction": round(kept / max(depth.size, 1), 5),
            "mean_weight": round(float(weight[depth > 0].mean()) if kept else 0.0, 4)}


# --- a folder of scenes ----------------------------------------------------------------------------
def find_label_scenes(data: Path) -> list[Path]:
    """``data`` itself if it is a scene (any layout training reads), else its sub-folders that are (the
    training rule)."""
    return find_scene_folders(data)


def resolve_model(model: Path | None, out: Path, depth_num: int, exporter: str = "auto") -> tuple[Path, dict]:
    """The ONNX model to label with (a checkpoint is exported first, by ``exporter``) and what to record of it."""
    record: dict = {}
    if model is not None and model.suffix.lower() in (".pt", ".pth", ".ckpt"):
        if not model.is_file():
            raise InputError("checkpoint file does not exist", model)
        checkpoint_sha = file_sha256(model)
        onnx_path = out / f"model_d{depth_num}.onnx"
        stamp = out / f"model_d{depth_num}.json"
        done = json.loads(stamp.read_text()) if stamp.is_file() and onnx_path.is_file() else {}
        if done.get("checkpoint_sha256") != checkpoint_sha:
            from m3vsnet.export.onnx_export import export_checkpoint

            log.info("exporting %s at D=%d to %s", model, depth_num, onnx_path)
            out.mkdir(parents=True, exist_ok=True)
            export_checkpoint(model, onnx_path, depth_num, exporter=exporter, int8=False)
            atomic_write_text(stamp, json.dumps({"checkpoint": str(model), "checkpoint_sha256": checkpoint_sha}) + "\n")
        record.update(checkpoint=str(model), checkpoint_sha256=checkpoint_sha)
        model = onnx_path
    path = resolve_model_path(model)
    record.update(model=str(path), model_sha256=file_sha256(path))
    return path, record


def make_pseudo_labels(data: str | os.PathLike, out: str | os.PathLike, model: str | os.PathLike | None = None,
                       options: LabelOptions | None = None, resume: bool = False, progress: bool = True,
                       threads: int | None = None, backend: str = "auto", precision: str = "auto",
                       exporter: str = "auto") -> dict:
    """Labels for every view of every scene of ``data`` into ``out`` (see the module docstring); returns
    the summary (also written to ``out/summary.json``).  A checkpoint ``model`` is exported by ``exporter``."""
    options = (options or LabelOptions()).validate()
    data, out = Path(data), Path(out)
    scenes = find_label_scenes(data)
    check_output_folder(out, LABELS_KIND, [data, *scenes])  # never into (or over) a scene it reads
    record_path = out / RECORD_NAME
    if record_path.is_file() and not resume:
        raise InputError("holds pseudo-labels already: pass --resume to continue them, or give another --out", out)
    model_path, model_record = (None, {})
    if options.method in ("model", "both"):
        model_path, model_record = resolve_model(Path(model) if model is not None else None, out, options.depth_num,
                                                 exporter)
    settings = {"options": asdict(options), **{k: v for k, v in model_record.items() if k.endswith("sha256")}}
    if record_path.is_file():
        recorded = json.loads(record_path.read_text())
        if recorded.get("settings") != settings:
            raise InputError("holds pseudo-labels made with other settings or another model; give another --out", out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(record_path, json.dumps({
        "kind": LABELS_KIND, "settings": settings, **model_record, "data": str(data), "scenes": [s.name for s in scenes],
        "created": time.strftime("%Y-%m-%d %H:%M:%S"), "m3vsnet": __version__}, indent=1) + "\n")

    estimators = {}
    if options.method in ("model", "both"):
        estimators["model"] = DepthEstimator(model_path, threads, max_side=options.max_side, backend=backend,
                                             precision=precision, depth_sampling=options.depth_sampling)
        log.info("labelling with %s", estimators["model"].describe_run())
    if options.method in ("planesweep", "both"):
        estimators["planesweep"] = PlaneSweepEstimator(depth_num=options.depth_num, max_side=options.max_side,
                                                       depth_sampling=options.depth_sampling)
    summary: dict = {"scenes": {}}
    started = time.perf_counter()
    for scene in scenes:
        scene_out = out / scene.name
        scene_summary = scene_out / SCENE_SUMMARY
        if scene_summary.is_file():
            summary["scenes"][scene.name] = json.loads(scene_summary.read_text())
            continue
        per_method = {}
        for method, estimator in estimators.items():
            run_dir = scene_out / f"infer_{method}"
            infer_scene(scene, run_dir, InferOptions(num_views=options.num_views, resume=True, progress=progress,
                                                     max_side=options.max_side), estimator=estimator)
            per_method[method] = labels_from_run(run_dir, scene_out, options)
        first = next(iter(per_method.values()))
        views = {}
        for view_id in sorted(first):
            depth, weight, camera = first[view_id]
            if options.method == "both":
                sweep = per_method["planesweep"].get(view_id)
                if sweep is None:
                    depth, weight = np.zeros_like(depth), np.zeros_like(weight)
                else:
                    depth, weight = combine_labels((depth, weight), sweep[:2], options.agreement)
            views[str(view_id)] = write_view_labels(scene_out, view_id, depth, weight, camera)
        kept = sum(v["kept"] for v in views.values())
        pixels = sum(v["pixels"] for v in views.values())
        entry = {"views": views, "kept": kept, "pixels": pixels, "fraction": round(kept / max(pixels, 1), 5)}
        atomic_write_text(scene_summary, json.dumps(entry, indent=1) + "\n")
        summary["scenes"][scene.name] = entry
        log.info("%s: %d views, %.1f %% of the pixels labelled", scene.name, len(views), 100 * entry["fraction"])
    kept = sum(s["kept"] for s in summary["scenes"].values())
    pixels = sum(s["pixels"] for s in summary["scenes"].values())
    summary.update(kept=kept, pixels=pixels, fraction=round(kept / max(pixels, 1), 5),
                   views=sum(len(s["views"]) for s in summary["scenes"].values()),
                   seconds=round(time.perf_counter() - started, 1), **model_record, options=asdict(options))
    atomic_write_text(out / SUMMARY_NAME, json.dumps(summary, indent=1) + "\n")
    return summary
