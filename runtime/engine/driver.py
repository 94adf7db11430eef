"""The scene driver: every reference view of a scene (any layout of :mod:`m3vsnet.runtime.layouts.scenes`) through an estimator, into a run folder.

:func:`infer_scene` plans the run (input size, views, sources, tiles), reconciles it with what the
run folder already holds (settings recorded by an earlier run, complete views, temporaries of an
interrupted one), then runs the views; the folder's layout is :mod:`m3vsnet.runtime.formats.runfolder`.
Nothing here imports torch.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from m3vsnet.runtime.engine.estimator import DEFAULT_NUM_VIEWS, DepthEstimator, Estimator
from m3vsnet.runtime.engine.memory import GIB, memory_budget, peak_rss
from m3vsnet.runtime.engine.stopping import finishing_view
from m3vsnet.runtime.engine.tiling import DEFAULT_MARGIN
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.pairfile import format_pairs
from m3vsnet.runtime.formats.runfolder import remove_stale_temporaries, view_outputs, views_on_disk, write_view
from m3vsnet.runtime.geometry.cameras import Camera, describe_sampling
from m3vsnet.runtime.layouts.mvsnet import Scene
from m3vsnet.runtime.layouts.scenes import read_scene
from m3vsnet.runtime.runs.fingerprint import SceneFingerprints, outputs_record, view_changes
from m3vsnet.runtime.runs.ownership import RUN_KIND, FolderClaims
from m3vsnet.runtime.runs.records import SETTINGS_FILE, read_run_record, settings_differences, write_model_record

log = logging.getLogger("m3vsnet")


@dataclass
class InferOptions:
    """Options of :func:`infer_scene` (one per ``m3vsnet infer`` flag)."""

    model: str | os.PathLike | None = None
    num_views: int | None = None        # reference + sources; None = the model's, or 3 when dynamic
    depth_num: int | None = None        # checked against the model's D when given
    max_side: int | None = None
    depth_sampling: str = "auto"        # auto | linear | inverse (runtime.geometry.cameras.depth_sampling_of)
    inverse_depth: bool = False         # the older spelling of depth_sampling="inverse"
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
    masks: bool = True                  # keep depth inside the object masks a layout carries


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
                f"peak memory {self.peak_memory / GIB:.2f} GiB (budget {self.memory_budget / GIB:.1f} GiB) "
                f"-> {self.out_dir}")



def _common_size(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    return collections.Counter(sizes).most_common(1)[0][0]


def infer_scene(scene_dir: str | os.PathLike, out_dir: str | os.PathLike, options: InferOptions | None = None,
                estimator: Estimator | None = None, claims: FolderClaims | None = None) -> InferSummary:
    """Depth and confidence maps of every reference view of an MVSNet-layout scene, written to ``out_dir``.

    ``estimator`` (default: a :class:`DepthEstimator` of ``options.model``) may be any
    :class:`~m3vsnet.runtime.engine.estimator.Estimator`, e.g.
    :class:`m3vsnet.runtime.engine.planesweep.PlaneSweepEstimator` (the classical baseline).

    All views are brought to one network input size (the scene's most common image size, shrunk to
    ``max_side`` and floored to a multiple of 32).  Returns a summary with timings; ``resume`` skips
    views whose outputs are complete and whose inputs are unchanged.  This is :func:`plan_inference`
    (every check, nothing written) followed by :func:`run_inference`.
    """
    return run_inference(plan_inference(scene_dir, out_dir, options, estimator), claims)


@dataclass
class InferencePlan:
    """What :func:`plan_inference` decided: the scene, the estimator, each reference view's sources and the
    summary so far.  Nothing is written until :func:`run_inference`."""

    scene: Scene
    estimator: Estimator
    options: InferOptions
    sources: dict[int, list[int]]
    summary: InferSummary
    started: float

    def run_pairs(self) -> dict[int, list[tuple[int, float]]]:
        """The run's ``pair.txt``: every usable source of each reference view, best first, with its score
        (the network uses the first N-1; fusion checks consistency against up to ten)."""
        scores = {ref: dict(self.scene.pairs.get(ref, [])) for ref in self.sources}
        return {ref: [(src, scores[ref].get(src, 0.0)) for src in self.scene.sources(ref)] for ref in self.sources}


def plan_inference(scene_dir: str | os.PathLike, out_dir: str | os.PathLike, options: InferOptions | None = None,
                   estimator: Estimator | None = None) -> InferencePlan:
    """Load the scene and check the request against it and the model (views, sources, memory); writes nothing."""
    options = options or InferOptions()
    started = time.perf_counter()
    scene = read_scene(scene_dir, depth_line=options.depth_line)
    if estimator is None:
        estimator = make_estimator(options)
    summary, sources = plan_scene(scene, estimator, options, Path(out_dir))
    return InferencePlan(scene, estimator, options, sources, summary, started)


def make_estimator(options: InferOptions, model=None) -> DepthEstimator:
    """The :class:`DepthEstimator` the options ask for (``model``: a loaded ``DepthModel`` to use instead of
    loading ``options.model``)."""
    return DepthEstimator(options.model if model is None else model, options.threads, options.inverse_depth,
                          options.max_side, options.max_memory, options.resize_mode, options.tile, options.backend,
                          options.precision, options.depth_sampling)


def run_inference(plan: InferencePlan, claims: FolderClaims | None = None) -> InferSummary:
    """Run a plan into its run folder, claimed first (made, marked, locked: ``claims``, or a lock of its own
    for the run): reconciled with what the folder holds, then every view to do, each recorded as written."""
    summary, options = plan.summary, plan.options
    with contextlib.ExitStack() as stack:
        if claims is None:
            claims = stack.enter_context(FolderClaims())
        records, todo = open_run_folder(plan, claims)
        run_views(plan.scene, plan.estimator, plan.sources, todo, summary, options.progress, records, options.masks)
    summary.seconds_total = time.perf_counter() - plan.started
    summary.peak_memory = peak_rss()
    return summary


def open_run_folder(plan: InferencePlan, claims: FolderClaims) -> tuple["RunRecords", list[int]]:
    """The run folder claimed, reconciled with what it holds and made ready (:func:`prepare_run_folder`);
    returns its records and the views to compute (``plan.summary.views_skipped`` are the others).  The views
    may then run here (:func:`run_views`) or elsewhere, each recorded with :meth:`RunRecords.written`."""
    out_dir, summary, options = plan.summary.out_dir, plan.summary, plan.options
    claims.take(out_dir, RUN_KIND, "run folder")
    records = RunRecords(out_dir, summary.settings, view_inputs(plan))
    stale = reconcile_run_folder(records, plan.sources, summary, options.resume)
    prepare_run_folder(out_dir, plan, stale, records)
    todo = [ref for ref in plan.sources
            if not (options.resume and all(p.is_file() for p in view_outputs(out_dir, ref).values()))]
    summary.views_skipped = [ref for ref in plan.sources if ref not in todo]
    return records, todo


# --- plan ---------------------------------------------------------------------------------------
def plan_scene(scene: Scene, estimator: Estimator, options: InferOptions, out_dir: Path
               ) -> tuple[InferSummary, dict[int, list[int]]]:
    """The run's plan: its summary so far (input size, D, N, tile, budget, settings) and the sources
    of each reference view that runs.  :class:`InputError` when the request does not suit the model
    or the scene, or when a view cannot fit in the memory budget."""
    info = estimator.info
    log.info("model %s", info.describe())
    estimator.check_request(depth_num=options.depth_num, num_views=options.num_views)
    num_views = options.num_views or info.num_views or DEFAULT_NUM_VIEWS
    if options.num_views is None and info.num_views is None and 2 <= len(scene.views) < num_views:
        log.info("%s: %d views: each depth map from %d views (the default is %d)", scene.name, len(scene.views),
                 len(scene.views), num_views)
        num_views = len(scene.views)
    width, height = estimator.input_size(*_common_size([v.size for v in scene.views.values()]))
    if estimator.resize_mode == "crop":
        warn_cropped_views(scene, (width, height))
    summary = InferSummary(out_dir=out_dir, input_size=(width, height), depth_num=info.depth_num,
                           num_views=num_views, memory_budget=memory_budget(options.max_memory))
    summary.network = estimator.describe_run()
    if summary.network:
        log.info("%s: %s", scene.name, summary.network)
    plan = reference_sources(scene, options.views, num_views, info.num_views is not None, summary)
    summary.tile = estimator.plan_tile(width, height, num_views, scene.root)  # refuses what cannot fit
    summary.memory_budget = estimator.planned_budget or summary.memory_budget
    if summary.tile is not None:
        log.info("%s: the cost volume runs in tiles of %dx%d depth-map pixels (+%d of context) to fit %.1f GiB",
                 scene.root, *summary.tile, DEFAULT_MARGIN, summary.memory_budget / GIB)
    # What the depth maps are made with; views on disk made otherwise are never kept as they are.
    summary.settings = {**estimator.settings(), "num_views": num_views, "input_size": [width, height],
                        "depth_line": options.depth_line}
    log.info("%s: %s", scene.name, describe_sampling(estimator.depth_sampling, [scene.views[r].cam for r in plan]))
    masked = sum(1 for ref in plan if scene.views[ref].mask_path is not None)
    if masked:  # recorded only for scenes with masks: the runs of other scenes keep their settings
        summary.settings["masks"] = "used" if options.masks else "ignored"
        use = "depth is kept inside it (--no-masks to ignore the masks)" if options.masks else "ignored (--no-masks)"
        log.info("%s: %d of %d views carry an object mask: %s", scene.name, masked, len(plan), use)
    return summary, plan


#: The least share of a view's width and height the crop to the scene's input size keeps without a warning.
MIN_KEPT_SHARE = 0.9


def warn_cropped_views(scene: Scene, size: tuple[int, int]) -> list[int]:
    """Warn of the views that the crop to the scene's input ``size`` cuts down to a band (a portrait photo
    among landscape ones): their depth maps cover only that band.  Returns their ids."""
    cut = {}
    for view_id, view in scene.views.items():
        scale = max(size[0] / view.size[0], size[1] / view.size[1])
        kept = min(size[0] / (view.size[0] * scale), size[1] / (view.size[1] * scale))
        if kept < MIN_KEPT_SHARE:
            cut[view_id] = (view, kept)
    if cut:
        shown = "; ".join(f"view {i} ({view.image_path.name}, {view.size[0]}x{view.size[1]}): {100 * kept:.0f} %"
                          for i, (view, kept) in sorted(cut.items())[:5])
        log.warning("%s: %d view%s of another shape than the scene's %dx%d input %s cropped to a central band "
                    "(a depth map then covers only that band): %s%s; m3vsnet infer --resize keeps every view whole "
                    "(each axis scaled on its own)", scene.root, len(cut), "s" if len(cut) > 1 else "", *size,
                    "are" if len(cut) > 1 else "is", shown, "; ..." if len(cut) > 5 else "")
    return sorted(cut)


def reference_sources(scene: Scene, views: list[int] | None, num_views: int, fixed_views: bool,
                      summary: InferSummary) -> dict[int, list[int]]:
    """The sources of each reference view to run (``views``, default all), ``num_views - 1`` each; a
    view with fewer is skipped (recorded in ``summary``) unless the model takes any number of views
    (``fixed_views`` False) and it has at least one."""
    if num_views > len(scene.views):
        raise InputError(f"--views {num_views} asks for {num_views - 1} sources per depth map, but the scene has "
                         f"{len(scene.views)} views", scene.root)
    refs = views if views is not None else scene.view_ids
    unknown = [ref for ref in refs if ref not in scene.views]
    if unknown:
        raise InputError(f"views {unknown} are not in the scene", scene.root)
    plan: dict[int, list[int]] = {}
    for ref in refs:
        sources = scene.sources(ref, num_views - 1)
        if len(sources) < num_views - 1 and (fixed_views or not sources):
            log.warning("view %d has %d usable sources in pair.txt, %d needed: skipped", ref, len(sources),
                        num_views - 1)
            summary.views_without_sources.append(ref)
            continue
        plan[ref] = sources
    if not plan:
        raise InputError("no reference view has enough source views in pair.txt", scene.root / "pair.txt")
    return plan


# --- reconcile with the run folder ----------------------------------------------------------------
def view_inputs(plan: InferencePlan) -> dict[int, dict]:
    """Each reference view's inputs as they are now: the fingerprints of the image and cam files of the view
    and of the sources the network reads, and its line of the run's pair.txt (:mod:`..runs.fingerprint`)."""
    scene, fingerprints = plan.scene, SceneFingerprints(plan.scene.root)
    pairs = plan.run_pairs()
    inputs = {}
    for ref, sources in plan.sources.items():
        views = [scene.views[v] for v in [ref, *sources]]
        files = [path for view in views for path in (view.image_path, view.cam_path) if path is not None]
        if plan.options.masks and views[0].mask_path is not None:  # the mask its depth is kept inside
            files.append(views[0].mask_path)
        inputs[ref] = {"inputs": fingerprints.view_inputs(files), "pair": [list(entry) for entry in pairs[ref]]}
    return inputs


class RunRecords:
    """The run folder's ``settings.json``: the settings, and per written view what it was made from and
    what it wrote; rewritten (atomically) as each view completes."""

    def __init__(self, out_dir: Path, settings: dict, current: dict[int, dict]):
        self.out_dir, self.settings, self.current = out_dir, settings, current
        recorded = read_run_record(out_dir)
        self.recorded_settings = recorded.get("inference") if recorded else None
        self.recorded_views = {int(k): v for k, v in (recorded or {}).get("views", {}).items() if k.isdigit()}
        #: what else the folder's record holds (e.g. the ``source`` of a video's scene), kept as it is
        self.kept = {k: v for k, v in (recorded or {}).items() if k not in ("kind", "inference", "views")}
        self.views: dict[int, dict] = {}

    def keep(self, view_ids: list[int]) -> None:
        """Carry these views' records over from the folder's earlier run."""
        self.views.update({v: self.recorded_views[v] for v in view_ids if v in self.recorded_views})

    def written(self, view_id: int, outputs: dict | None = None) -> None:
        """Record a view just written: its inputs and the fingerprints of its outputs (``outputs``: as the
        process that wrote them fingerprinted them, :func:`outputs_record`; default: read here)."""
        if outputs is None:
            outputs = outputs_record(view_outputs(self.out_dir, view_id))
        self.views[view_id] = {**self.current[view_id], "outputs": outputs}
        self.save()

    def save(self) -> None:
        record = {**self.kept, "kind": RUN_KIND, "inference": self.settings,
                  "views": {str(v): self.views[v] for v in sorted(self.views)}}
        atomic_write_text(self.out_dir / SETTINGS_FILE, json.dumps(record, indent=1) + "\n")


def reconcile_run_folder(records: RunRecords, plan: dict[int, list[int]], summary: InferSummary, resume: bool
                         ) -> list[int]:
    """The views on disk that must be computed again: all of them when the run folder records other
    settings (``summary.redone`` says which); else those whose inputs, pair line or outputs changed since
    they were written, or that have no record.  :class:`InputError` when such views lie outside the plan
    (they could neither be kept nor redone).  The views kept keep their records."""
    out_dir = records.out_dir
    on_disk = views_on_disk(out_dir)
    if not on_disk:
        return []
    if records.recorded_settings is not None:
        differences = settings_differences(records.recorded_settings, summary.settings)
        if differences:
            outside = [v for v in on_disk if v not in plan]
            if outside:
                raise InputError(f"views {outside} were made with other settings ({'; '.join(differences)}); "
                                 f"run every view again (no --only) or give another --out", out_dir)
            summary.redone = "; ".join(differences)
            if resume:
                log.warning("%s: made with other settings (%s): every view is computed again", out_dir,
                            summary.redone)
            return on_disk
    reasons = {}
    for view_id in on_disk:
        current = records.current.get(view_id)
        if current is None:  # not in this run's plan: its record stands as it is unless it has none
            reason = None if view_id in records.recorded_views else "no record of what it was made from"
        else:
            reason = view_changes(records.recorded_views.get(view_id), current["inputs"], current["pair"],
                                  view_outputs(out_dir, view_id))
        if reason:
            reasons[view_id] = reason
    outside = sorted(v for v in reasons if v not in plan)
    if outside:
        raise InputError(f"views {outside} are out of date ({reasons[outside[0]]}) but not to be run; run them "
                         f"again (include them in --only, or no --only) or give another --out", out_dir)
    records.keep([v for v in on_disk if v not in reasons])
    if reasons and resume:
        shown = "; ".join(f"view {v} ({r})" for v, r in sorted(reasons.items())[:5])
        log.warning("%s: %d view%s computed again: %s%s", out_dir, len(reasons), "s" if len(reasons) > 1 else "",
                    shown, "; ..." if len(reasons) > 5 else "")
        summary.redone = "; ".join(f"view {v}: {r}" for v, r in sorted(reasons.items()))
    return sorted(reasons)


def prepare_run_folder(out_dir: Path, plan: InferencePlan, stale: list[int], records: RunRecords) -> None:
    """Make the run folder ready: temporaries of an interrupted run removed, ``stale`` views no longer
    complete, the settings with the kept views' records, the model record and the run's pair.txt written."""
    removed = remove_stale_temporaries(out_dir)
    if removed:
        log.info("%s: removed %d temporary files of an interrupted run", out_dir, removed)
    for view_id in stale:  # a stale view must not look complete once the new settings are recorded
        view_outputs(out_dir, view_id)["depth"].unlink(missing_ok=True)
    records.save()
    write_model_record(out_dir, plan.estimator.info)
    atomic_write_text(out_dir / "pair.txt", format_pairs(plan.run_pairs()))


# --- run ------------------------------------------------------------------------------------------
class _PreparedViews:
    """Views brought to the input size, the most recent few kept (a view is the source of its neighbours)."""

    def __init__(self, scene: Scene, estimator: Estimator, size: tuple[int, int], keep: int):
        self.scene, self.estimator, self.size, self.keep = scene, estimator, size, keep
        self.cache: collections.OrderedDict[int, tuple[np.ndarray, Camera]] = collections.OrderedDict()

    def __call__(self, view_id: int) -> tuple[np.ndarray, Camera]:
        if view_id in self.cache:
            self.cache.move_to_end(view_id)
            return self.cache[view_id]
        view = self.scene.views[view_id]
        item = self.estimator.prepare(view.read_image(), view.cam, self.size)
        self.cache[view_id] = item
        if len(self.cache) > self.keep:
            self.cache.popitem(last=False)
        return item


def masked_result(result, mask: np.ndarray, estimator: Estimator, cam: Camera, size: tuple[int, int]):
    """``result`` with depth and confidence 0 (no depth) outside the view's object ``mask`` (RGB uint8 at the
    image's size): the mask brought to the input ``size`` as the image was, then to the depth map's size
    (a pixel is inside when at least half of the input pixels it covers are)."""
    prepared, _ = estimator.prepare(mask, cam, size)
    height, width = result.depth.shape
    inside = cv2.resize(prepared[..., 0], (width, height), interpolation=cv2.INTER_AREA) >= 128
    return replace(result, depth=np.where(inside, result.depth, 0.0).astype(result.depth.dtype),
                   confidence=np.where(inside, result.confidence, 0.0).astype(result.confidence.dtype))


def run_views(scene: Scene, estimator: Estimator, plan: dict[int, list[int]], todo: list[int],
              summary: InferSummary, progress: bool, records: RunRecords, masks: bool = True) -> None:
    """Estimate, write and record each view of ``todo`` with its planned sources; timings go to ``summary``;
    ``masks``: depth kept inside the object mask of a view that has one (:func:`masked_result`)."""
    prepared = _PreparedViews(scene, estimator, summary.input_size, 2 * summary.num_views + 4)
    bar = _progress(len(todo), progress and bool(todo), scene.name)
    try:
        for ref in todo:
            with finishing_view():  # a SIGTERM meanwhile stops the run once this view is written and recorded
                t0 = time.perf_counter()
                views = [prepared(v) for v in [ref] + plan[ref]]
                t1 = time.perf_counter()
                result = estimator.estimate_prepared([v[0] for v in views], [v[1] for v in views])
                view = scene.views[ref]
                if masks and view.mask_path is not None:
                    result = masked_result(result, view.read_mask(), estimator, view.cam, summary.input_size)
                t2 = time.perf_counter()
                write_view(summary.out_dir, ref, result)
                records.written(ref)
                t3 = time.perf_counter()
                summary.seconds_read += t1 - t0
                summary.seconds_network += t2 - t1
                summary.seconds_write += t3 - t2
                summary.views_done.append(ref)
                bar.update(1)
    finally:
        bar.close()


class _NoProgress:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, name: str):
    """A tqdm bar on stderr (views done, rate, ETA), or nothing."""
    if not enabled:
        return _NoProgress()
    return tqdm(total=total, desc=f"infer {name}", unit="view", file=sys.stderr, dynamic_ncols=True)
