"""The scene driver: every reference view of an MVSNet-layout scene through an estimator, into a run folder.

:func:`infer_scene` plans the run (input size, views, sources, tiles), reconciles it with what the
run folder already holds (settings recorded by an earlier run, complete views, temporaries of an
interrupted one), then runs the views; the folder's layout is :mod:`m3vsnet.runtime.formats.runfolder`.
Nothing here imports torch.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m3vsnet.runtime.engine.estimator import DEFAULT_NUM_VIEWS, DepthEstimator, Estimator
from m3vsnet.runtime.engine.memory import GIB, memory_budget, peak_rss
from m3vsnet.runtime.engine.tiling import DEFAULT_MARGIN
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pairfile import format_pairs
from m3vsnet.runtime.formats.runfolder import (SETTINGS_FILE, complete_views, read_settings, remove_stale_temporaries,
                                               settings_differences, view_outputs, write_model_record, write_view)
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.layouts.mvsnet import Scene, load_scene

log = logging.getLogger("m3vsnet")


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
                f"peak memory {self.peak_memory / GIB:.2f} GiB (budget {self.memory_budget / GIB:.1f} GiB) "
                f"-> {self.out_dir}")



def _common_size(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    return collections.Counter(sizes).most_common(1)[0][0]


def infer_scene(scene_dir: str | os.PathLike, out_dir: str | os.PathLike, options: InferOptions | None = None,
                estimator: Estimator | None = None) -> InferSummary:
    """Depth and confidence maps of every reference view of an MVSNet-layout scene, written to ``out_dir``.

    ``estimator`` (default: a :class:`DepthEstimator` of ``options.model``) may be any
    :class:`~m3vsnet.runtime.engine.estimator.Estimator`, e.g.
    :class:`m3vsnet.runtime.engine.planesweep.PlaneSweepEstimator` (the classical baseline).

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
    summary, plan = plan_scene(scene, estimator, options, out_dir)
    stale = reconcile_run_folder(out_dir, plan, summary, options.resume)
    prepare_run_folder(out_dir, scene, plan, stale, summary.settings, estimator.info)
    todo = [ref for ref in plan
            if not (options.resume and all(p.is_file() for p in view_outputs(out_dir, ref).values()))]
    summary.views_skipped = [ref for ref in plan if ref not in todo]
    run_views(scene, estimator, plan, todo, summary, options.progress)
    summary.seconds_total = time.perf_counter() - start
    summary.peak_memory = peak_rss()
    return summary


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
    width, height = estimator.input_size(*_common_size([v.size for v in scene.views.values()]))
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
    return summary, plan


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
def reconcile_run_folder(out_dir: Path, plan: dict[int, list[int]], summary: InferSummary, resume: bool
                         ) -> list[int]:
    """The views on disk that must be computed again: all of them when the run folder records other
    settings (``summary.redone`` says which), none otherwise.  :class:`InputError` when views made
    with other settings lie outside the plan (they could neither be kept nor redone)."""
    on_disk = complete_views(out_dir)
    recorded = read_settings(out_dir)
    if on_disk and recorded is not None:
        differences = settings_differences(recorded, summary.settings)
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
    elif on_disk and resume:
        log.warning("%s: no %s records what its %d views were made with; they are kept as they are", out_dir,
                    SETTINGS_FILE, len(on_disk))
    return []


def prepare_run_folder(out_dir: Path, scene: Scene, plan: dict[int, list[int]], stale: list[int], settings: dict,
                       info) -> None:
    """Make the run folder ready: temporaries of an interrupted run removed, ``stale`` views no longer
    complete, the settings, the model record and the run's pair.txt written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    removed = remove_stale_temporaries(out_dir)
    if removed:
        log.info("%s: removed %d temporary files of an interrupted run", out_dir, removed)
    for view_id in stale:  # a view made with the old settings must not look complete once they are recorded
        view_outputs(out_dir, view_id)["depth"].unlink()
    atomic_write_text(out_dir / SETTINGS_FILE, json.dumps({"inference": settings}, indent=1) + "\n")
    write_model_record(out_dir, info)
    # The run's pair.txt keeps every usable source, best first: the network used the first N-1,
    # fusion checks consistency against up to ten of them.
    scores = {ref: dict(scene.pairs.get(ref, [])) for ref in plan}
    atomic_write_text(out_dir / "pair.txt",
                      format_pairs({ref: [(src, scores[ref].get(src, 0.0)) for src in scene.sources(ref)]
                                    for ref in plan}))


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
        item = self.estimator.prepare(read_image(view.image_path), view.cam, self.size)
        self.cache[view_id] = item
        if len(self.cache) > self.keep:
            self.cache.popitem(last=False)
        return item


def run_views(scene: Scene, estimator: Estimator, plan: dict[int, list[int]], todo: list[int],
              summary: InferSummary, progress: bool) -> None:
    """Estimate and write each view of ``todo`` with its planned sources; timings go to ``summary``."""
    prepared = _PreparedViews(scene, estimator, summary.input_size, 2 * summary.num_views + 4)
    bar = _progress(len(todo), progress and bool(todo), scene.name)
    try:
        for ref in todo:
            t0 = time.perf_counter()
            views = [prepared(v) for v in [ref] + plan[ref]]
            t1 = time.perf_counter()
            result = estimator.estimate_prepared([v[0] for v in views], [v[1] for v in views])
            t2 = time.perf_counter()
            write_view(summary.out_dir, ref, result)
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
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a base dependency
        return _NoProgress()
    return tqdm(total=total, desc=f"infer {name}", unit="view", file=sys.stderr, dynamic_ncols=True)
