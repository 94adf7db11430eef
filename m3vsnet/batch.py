"""The batch core of ``m3vsnet reconstruct``: its options, scenes, jobs, outcomes, planning, records and summary.

One scene is the composition of the stages, each of which also runs alone on files: structure from motion
(``runtime.sources.sfm``, plain image folders only) or COLMAP conversion (``runtime.sources.convert``),
inference (``runtime.engine.driver``, ``m3vsnet infer``), fusion (``fusion.fuse``, ``m3vsnet fuse``) and
evaluation (``fusion.metrics``).  :class:`SceneJob` runs them for one scene; the serial runner
(:mod:`m3vsnet.reconstruct`) and the Ray runner (:mod:`m3vsnet.cluster`) both drive it, from the same
:class:`ReconstructOptions`, and share the batch's planning (:func:`plan_batch`), records and summary.

Each scene writes ``OUT/SCENE/`` in the layout of docs/design.md ("Output layout").  A scene that fails is
reported and skipped; the others finish.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from m3vsnet.adaptation import adapt
from m3vsnet.fusion.cloud import FusedCloud
from m3vsnet.fusion.colmap_workspace import export_workspace
from m3vsnet.fusion.fuse import fit_geo_views, fuse_and_write, fusion_sources
from m3vsnet.fusion.mesh import MeshOptions, mesh_run, require_mesh_libs, sample_surface
from m3vsnet.fusion.metrics import dtu_metrics, evaluate_depth_dirs
from m3vsnet.fusion.options import FusionOptions, default_photometric, preset_options
from m3vsnet.fusion.report import write_index, write_run_report
from m3vsnet.runtime.cache import cache_dir
from m3vsnet.runtime.cli.argtypes import check_output_dir
from m3vsnet.runtime.engine.driver import InferOptions, InferSummary, plan_inference, run_inference
from m3vsnet.runtime.engine.memory import peak_rss
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.formats.runfolder import views_on_disk
from m3vsnet.runtime.runs.guard import check_output_folder
from m3vsnet.runtime.runs.ownership import BATCH_KIND, LOCK_FILE, RUN_KIND, FolderClaims, mark_folder
from m3vsnet.runtime.sources.inputs import classify, not_a_scene_reason, prepare_scene, scene_name
from m3vsnet.runtime.synthetic import POINT_SPACING, SCENE_VERSION, make_synthetic_scene
from m3vsnet.video_input import video_scene
from m3vsnet.shards import shard_of, shard_record

log = logging.getLogger("m3vsnet")

#: The built-in demo scene: seed and size (the bundled model was not trained on this seed).
DEMO_SEED = 1000
DEMO_KIND = "object"
DEMO_SIZE = (320, 256)
DEMO_VIEWS = 12
#: The demo's fusion confidence threshold where the model records none.  The unsupervised model's
#: probability volumes are flatter than a supervised MVSNet's, so DTU's 0.8 keeps far fewer points, at a
#: worse overall score.
DEMO_PHOTOMETRIC = 0.5
#: The record in a scene's run folder of the input it was made from (``{"input": absolute path, "kind"}``).
INPUT_RECORD = "input.json"


@dataclass(frozen=True)
class ReconstructOptions:
    """Every option of ``m3vsnet reconstruct`` but the choice of runner: made once from the command line
    (:mod:`m3vsnet.cli_reconstruct`) and given, as it is, to every scene's job (also in Ray tasks)."""

    inputs: tuple[Path, ...] = ()            #: scenes or folders of scenes; none: the built-in demo
    out: Path | None = None                  #: the batch folder (default ./m3vsnet-out or ./m3vsnet-demo)
    model: Path | None = None                #: ONNX model (default: the bundled model)
    num_views: int | None = None
    only: list[int] | None = None            #: reference views to compute (default: every view)
    max_side: int | None = None
    max_memory: float | None = None          #: GiB per view
    tile: int | None = None
    depth_sampling: str = "auto"             #: auto | linear | inverse (runtime.geometry.cameras.depth_sampling_of)
    no_masks: bool = False                   #: ignore the object masks a scene carries
    threads: int | None = None
    backend: str = "auto"
    precision: str = "auto"
    preset: str | None = None
    photometric: float | None = None
    geo_views: int | None = None
    voxel_size: float | None = None
    resume: bool = False
    overwrite: bool = False                  #: replace a scene folder that holds another input's results
    mesh: bool = False
    mesh_depth: int = 9
    colmap: bool = False
    shard: tuple[int, int] | None = None     #: ``(I, N)``: scenes I, I+N, I+2N, ... of the batch
    adapt: int = 0                           #: fine-tuning steps per scene (``--adapt``)
    adapt_minutes: float = 0.0
    adapt_from: Path | None = None
    quiet: bool = False
    frames: int = 60                         #: a video's keyframes at most (``--frames``)
    every: int | None = None                 #: a video's every K-th frame instead (``--every``)

    @property
    def demo(self) -> bool:
        return not self.inputs

    @property
    def adapting(self) -> bool:
        return bool(self.adapt or self.adapt_minutes)

    @property
    def out_root(self) -> Path:
        return self.out or Path("m3vsnet-demo" if self.demo else "m3vsnet-out")

    def fusion_options(self, demo: bool, run_dir: Path | None = None) -> FusionOptions:
        """The fusion options (validated: a bad combination fails before any scene starts).

        With neither ``--photometric`` nor ``--preset``, the confidence threshold is the one recorded for
        the model of ``run_dir`` (``RUN/model.json``), else the demo's or the preset's."""
        photometric = self.photometric
        if run_dir is not None:
            photometric = default_photometric(run_dir, self.preset, self.photometric)
        if photometric is None and self.preset is None and demo:
            photometric = DEMO_PHOTOMETRIC
        return preset_options(self.preset or "dtu", photometric=photometric, geo_views=self.geo_views,
                              voxel_size=self.voxel_size).validate()

    def infer_options(self, model) -> InferOptions:
        """The inference's options (:class:`InferOptions`) with ``model``."""
        return InferOptions(model=model, num_views=self.num_views, max_side=self.max_side,
                            depth_sampling=self.depth_sampling, resume=self.resume, views=self.only,
                            threads=self.threads, max_memory=self.max_memory, tile=self.tile,
                            progress=not self.quiet, backend=self.backend, precision=self.precision,
                            masks=not self.no_masks)


@dataclass
class SceneInput:
    """One scene of a batch: its name (its folder in the batch), what kind of input it is, and where it is."""

    name: str
    kind: str  # one of runtime.sources.inputs.INPUT_KINDS, or "demo"
    path: Path


@dataclass
class SceneOutcome:
    """How one scene went; ``error`` is set when it failed."""

    name: str
    kind: str
    status: str = "pending"  # done | failed | skipped
    views: int = 0
    points: int = 0
    seconds: float = 0.0
    error: str | None = None
    metrics: dict = field(default_factory=dict)


# --- the scenes ---------------------------------------------------------------------------------------
def written_version(scene: Path) -> int | None:
    """The version a synthetic scene was written with (``gt/scene.json``), None when there is none readable."""
    try:
        return int(json.loads((scene / "gt" / "scene.json").read_text()).get("version"))
    except (OSError, ValueError, TypeError, AttributeError):
        return None


def demo_scene(width: int = DEMO_SIZE[0], height: int = DEMO_SIZE[1]) -> Path:
    """The built-in demo scene, rendered into the cache on first use and reused afterwards."""
    path = cache_dir() / "demo" / f"{DEMO_KIND}-seed{DEMO_SEED}-{width}x{height}-{DEMO_VIEWS}views"
    if written_version(path) != SCENE_VERSION:  # none yet, or written by an earlier version of the renderer
        log.info("rendering the demo scene into %s", path)
        tmp = path.with_name(path.name + ".partial")
        make_synthetic_scene(tmp, DEMO_SEED, DEMO_KIND, width, height, DEMO_VIEWS, progress=True)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    return path


def find_scenes(inputs: list[Path]) -> list[SceneInput]:
    """Expand the command-line inputs into scenes: each input is a scene, or a folder of scenes.  Every
    scene gets a name of its own (:func:`distinct_names`)."""
    scenes: list[SceneInput] = []
    seen: set[str] = set()
    for path in inputs:
        if not path.exists():
            raise InputError("input does not exist", path)
        kind = classify(path)
        if not path.is_dir() and kind is None:
            raise InputError("is a file but not a video (mp4, mov, m4v, avi, mkv, webm); an input is a video, a "
                             "scene folder (MVSNet layout, IDR / NeuS, NeRF, COLMAP project, folder of images) or a "
                             "folder of these", path)
        if kind is not None:
            inner = [SceneInput(scene_name(path, kind), kind, path)]
        else:
            inner = [SceneInput(scene_name(p, k), k, p) for p in sorted(path.iterdir())
                     if not p.name.startswith(".") and (k := classify(p)) is not None]
        if not inner:
            raise InputError(not_a_scene_reason(path, "neither a scene (MVSNet layout, IDR / NeuS, NeRF, COLMAP "
                                                      "project, folder of images, video) nor a folder of scenes"), path)
        for scene in inner:  # the same scene named twice (or through a link) is one scene
            real = os.path.realpath(scene.path)
            if real not in seen:
                seen.add(real)
                scenes.append(scene)
    for scene, name in zip(scenes, distinct_names([s.path for s in scenes], [s.name for s in scenes])):
        scene.name = name
    return scenes


def distinct_names(paths: list[Path], names: list[str] | None = None) -> list[str]:
    """A folder name for each scene, no two alike: the scene folder's own name, or, where several scenes
    share it, that name preceded by as many of their parent folders as tell them apart (``x1/scan`` and
    ``x2/scan``: ``x1_scan`` and ``x2_scan``), with ``-2``, ``-3``, ... where even that does not."""
    parts = [Path(os.path.abspath(p)).parts for p in paths]
    names = [p.name for p in paths] if names is None else list(names)  # given: e.g. a video's name less its suffix
    depth = 1
    while len(set(names)) < len(names) and depth < max(len(p) for p in parts):
        depth += 1
        names = ["_".join(part[-depth:]).lstrip(os.sep) if names.count(name) > 1 else name
                 for part, name in zip(parts, names)]
    taken: set[str] = set()
    result = []
    for name in names:
        unique, number = name, 1
        while unique in taken:
            number += 1
            unique = f"{name}-{number}"
        taken.add(unique)
        result.append(unique)
    return result


def recorded_input(run_dir: Path) -> str | None:
    """The input a scene's run folder was made from (its :data:`INPUT_RECORD`), or None where it records none."""
    try:
        value = json.loads((run_dir / INPUT_RECORD).read_text(encoding="utf-8")).get("input")
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, str) else None


def other_input(scene: SceneInput, run_dir: Path) -> str | None:
    """The input recorded in ``run_dir`` when it is another than ``scene``'s (None: the same, or none)."""
    recorded = recorded_input(run_dir)
    if recorded is None or os.path.realpath(recorded) == os.path.realpath(scene.path):
        return None
    return recorded


def has_ground_truth(scene_dir: Path) -> bool:
    """Whether a scene carries exact ground truth as ``m3vsnet synth`` writes it (``gt/points.ply``, ``gt/depth_4``)."""
    return (scene_dir / "gt" / "points.ply").is_file() and (scene_dir / "gt" / "depth_4").is_dir()


def evaluate_ground_truth(cloud, scene_dir: Path, run_dir: Path, mesh=None) -> dict:
    """Accuracy and completeness of a cloud (and mesh: points sampled on its surface as densely as the
    ground truth's) against the scene's exact ground truth (:func:`has_ground_truth`), and its depth maps'
    errors where they are at the ground truth's size."""
    gt_cloud = read_ply(scene_dir / "gt" / "points.ply")
    cloud_metrics = dtu_metrics(cloud.points, gt_cloud.points, spacing=0.0, max_dist=20.0)
    metrics = {"cloud": cloud_metrics.as_dict()}
    try:
        metrics["depth"] = evaluate_depth_dirs(run_dir / "depth", scene_dir / "gt" / "depth_4")["pooled"]
    except InputError as err:  # e.g. depth maps of a shrunk input (--max-side): no pixel-wise comparison
        log.info("%s: depth maps not scored against gt/depth_4: %s", run_dir.name, err)
    if mesh is not None:
        samples = sample_surface(mesh, POINT_SPACING)
        metrics["mesh"] = dtu_metrics(samples, gt_cloud.points, spacing=0.0, max_dist=20.0).as_dict()
    return metrics


def _previous_report(path: Path) -> dict | None:
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) else None


# --- one scene ----------------------------------------------------------------------------------------
class SceneJob:
    """One scene of ``reconstruct``, stage by stage: input, adaptation, inference, fusion, mesh, scores, report.

    With ``--resume`` every stage keeps what is complete and was made with the same settings and inputs:
    inference redoes the views whose model, D, views, input size or input files changed
    (:func:`infer_scene`), fusion runs again when any view was computed or a fusion option changed, and a
    scene where nothing changed is skipped.  Nothing is written before the scene's checks pass; then the
    batch folder and the scene's run folder are claimed (made, marked, locked: ``claims``)."""

    def __init__(self, scene: SceneInput, out_root: Path, options: ReconstructOptions, claims: FolderClaims):
        self.scene, self.out_root, self.options, self.claims = scene, out_root, options, claims
        self.run_dir = out_root / scene.name
        self.times: dict[str, float] = {}
        self.outcome = SceneOutcome(scene.name, scene.kind)
        self.adaptation = None
        #: seconds the scene spent before this job (its views computed by other processes), counted in its time
        self.offset = 0.0

    def claim(self) -> None:
        """The batch folder and this scene's run folder, made, marked and locked (once), the run folder
        emptied first where it holds another input's results (``--overwrite``), and its input recorded."""
        self.claims.take(self.out_root, BATCH_KIND, "batch folder")
        replaced = self.options.overwrite and other_input(self.scene, self.run_dir)
        self.claims.take(self.run_dir, RUN_KIND, "scene's run folder")
        if replaced:  # emptied under this run's lock, then marked again
            log.warning("%s: replacing the results of %s (--overwrite)", self.run_dir, replaced)
            for entry in self.run_dir.iterdir():
                if entry.name != LOCK_FILE:
                    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
            mark_folder(self.run_dir, RUN_KIND)
        if recorded_input(self.run_dir) is None or replaced:
            record = {"input": os.path.abspath(self.scene.path), "kind": self.scene.kind}
            atomic_write_text(self.run_dir / INPUT_RECORD, json.dumps(record, indent=1) + "\n")

    def replace_other_input(self) -> None:
        """With ``--overwrite``, a run folder that holds another input's results is emptied and claimed for
        this scene first, before anything (the resume's report, the inference's plan) reads it."""
        if self.options.overwrite and other_input(self.scene, self.run_dir):
            self.claim()

    def timed(self, name: str, stage, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return stage(*args, **kwargs)
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0

    def run(self) -> SceneOutcome:
        """Every stage of the scene; raises on failure (the runner reports it)."""
        started = time.perf_counter()
        options = self.options
        self.replace_other_input()
        previous = _previous_report(self.run_dir / "report.json") if options.resume else None
        scene_dir = self.input_scene()
        model = self.model_for(scene_dir)
        summary = self.timed("infer", self.infer, scene_dir, model)
        log.info("%s: %s", self.scene.name, summary.format())
        fusion_options = options.fusion_options(self.scene.kind == "demo", self.run_dir)
        settings = {"preset": options.preset or "dtu", **fusion_options.settings()}
        self.outcome.views = len(summary.views_done + summary.views_skipped)
        if self.unchanged(previous, summary, settings):
            self.outcome.status, self.outcome.points = "skipped", previous["points"]
            self.outcome.metrics = previous.get("metrics", {})
            return self.outcome
        cloud, fusion = self.timed("fuse", self.fuse, fusion_options)
        mesh = self.timed("mesh", self.mesh) if options.mesh else None
        if options.colmap:
            self.timed("colmap", self.export_colmap, replace(fusion_options, geo_views=fusion["geo_views"]))
        self.outcome.points = len(cloud)
        if has_ground_truth(scene_dir):
            self.outcome.metrics = self.timed("evaluate", evaluate_ground_truth, cloud, scene_dir, self.run_dir, mesh)
        self.outcome.seconds = time.perf_counter() - started + self.offset
        self.outcome.status = "done"
        self.write_report(summary, settings, fusion, cloud, mesh)
        return self.outcome

    def input_scene(self) -> Path:
        """The MVSNet-layout scene: the input itself, or its conversion (COLMAP) or SfM (photos) in the run folder."""
        if self.scene.kind not in ("colmap", "images", "video"):
            return self.scene.path
        self.claim()
        if self.scene.kind == "video":  # keyframes, SfM, the report's strip, the source in settings.json
            return video_scene(self.scene.path, self.run_dir, self.options, self.times)
        stage = "sfm" if self.scene.kind == "images" else "convert"
        return self.timed(stage, prepare_scene, self.scene.path, self.scene.kind, self.run_dir / "scene",
                          self.options.resume, not self.options.quiet)

    def model_for(self, scene_dir: Path):
        """The model to infer with: ``--model``, the scene's adaptation (``--adapt``), the demo's, or the default."""
        options = self.options
        if options.adapting:
            self.claim()
            self.adaptation = self.timed("adapt", adapt, scene_dir, self.run_dir / "adapted" / "model.onnx",
                                         checkpoint=options.adapt_from, steps=options.adapt,
                                         minutes=options.adapt_minutes, max_side=options.max_side,
                                         depth_sampling=options.depth_sampling, resume=options.resume,
                                         progress=not options.quiet)
            return self.adaptation.model
        if options.model is None and self.scene.kind == "demo":
            return DEMO_MODEL_PATH
        return options.model

    def estimator_for(self, model):
        """The estimator that runs ``model`` (None: the inference makes one from its options)."""
        return None

    def infer(self, scene_dir: Path, model) -> InferSummary:
        """Plan the inference and check that fusion can use what it will make (both before anything is
        written), then claim the folders and run it."""
        plan = plan_inference(scene_dir, self.run_dir, self.options.infer_options(model), self.estimator_for(model))
        self.check_fusion(plan)
        self.claim()
        return run_inference(plan, self.claims)

    def check_fusion(self, plan) -> None:
        """:class:`InputError` now, not after the inference, when ``--geo-views`` asks more agreeing sources
        than the views will have depth maps for (a default is lowered instead, when the fusion runs)."""
        options = self.options.fusion_options(self.scene.kind == "demo")
        available = set(plan.sources) | set(views_on_disk(self.run_dir))
        sources = fusion_sources(plan.run_pairs(), available, options.num_sources)
        explicit = self.options.geo_views is not None
        if explicit or not any(sources.values()):
            fit_geo_views(sources, options, explicit=explicit, where=self.scene.path)

    def unchanged(self, previous: dict | None, summary: InferSummary, fusion_settings: dict) -> bool:
        """Whether a resumed scene is complete as it is: no view computed, the same views and fusion settings,
        and the mesh there when asked for.  Says why the fusion runs again when only its settings changed."""
        if previous is None or not previous.get("complete") or not (self.run_dir / "points.ply").is_file():
            return False
        before = previous.get("settings", {}).get("fusion")
        previous_views = sorted(previous.get("inference", {}).get("views_done", [])
                                + previous.get("inference", {}).get("views_skipped", []))
        views = sorted(summary.views_done + summary.views_skipped)
        meshed = not self.options.mesh or (self.run_dir / "mesh.ply").is_file()  # --mesh on a scene not meshed yet
        meshed = meshed and (not self.options.colmap or (self.run_dir / "colmap" / "fused.ply.vis").is_file())
        if not summary.views_done and previous_views == views and before == fusion_settings and meshed:
            return True
        if not summary.views_done and before is not None and before != fusion_settings:
            changed = [f"{k} {before.get(k)} -> {v}" for k, v in fusion_settings.items() if before.get(k) != v]
            log.info("%s: fusion settings changed (%s): fusing again, depth maps kept", self.scene.name,
                     "; ".join(changed))
        return False

    def fuse(self, options: FusionOptions) -> tuple[FusedCloud, dict]:
        """The fused cloud, and the fusion's record (options as used, with the statistics)."""
        preset = self.options.preset or "dtu"
        cloud, stats = fuse_and_write(self.run_dir, options, progress=not self.options.quiet,
                                      comment=f"preset={preset}", explicit_geo_views=self.options.geo_views is not None)
        used = replace(options, geo_views=stats["geo_views"])
        return cloud, {"preset": preset, **asdict(used), **stats}

    def export_colmap(self, options: FusionOptions) -> None:
        """``RUN/colmap``: the scene as a COLMAP dense workspace, fused with the run's own options."""
        export_workspace(self.run_dir, self.run_dir / "colmap", options, progress=not self.options.quiet)

    def mesh(self):
        mesh, _ = mesh_run(self.run_dir, MeshOptions(depth=self.options.mesh_depth))
        return mesh

    def write_report(self, summary: InferSummary, fusion_settings: dict, fusion: dict, cloud, mesh) -> None:
        """``report.json`` (complete: a resumed run may skip the scene) and ``report.html``."""
        o, scene = self.outcome, self.scene
        report = {"complete": True, "status": "done", "scene": scene.name, "input": str(scene.path),
                  "kind": scene.kind, "views": o.views, "points": o.points,
                  "seconds": {k: round(v, 3) for k, v in self.times.items()}, "seconds_total": round(o.seconds, 3),
                  "peak_memory_bytes": peak_rss(), "memory_budget_bytes": summary.memory_budget,
                  "settings": {"inference": summary.settings, "fusion": fusion_settings},
                  "inference": summary.as_dict(), "fusion": fusion, "metrics": o.metrics,
                  "adaptation": self.adaptation.as_dict() if self.adaptation is not None else None}
        if mesh is not None:
            report["mesh"] = mesh.stats
        atomic_write_text(self.run_dir / "report.json", json.dumps(report, indent=1, default=str) + "\n")
        write_run_report(self.run_dir, mesh=mesh, cloud=cloud)


# --- failures -----------------------------------------------------------------------------------------
def failure_reason(err: Exception) -> str:
    """One line for a scene's failure: bad input as it is, file-system faults with their file, anything
    else with its type (the traceback is logged with -v)."""
    if isinstance(err, InputError):
        return str(err)
    if isinstance(err, OSError) and err.strerror:
        return f"{err.filename}: {err.strerror}" if err.filename else err.strerror
    if isinstance(err, MemoryError):
        return "out of memory (try a smaller --max-memory budget or --max-side)"
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:300]}{'...' if len(text) > 300 else ''}"


def write_failure_report(outcome: SceneOutcome, scene: SceneInput, out_root: Path) -> None:
    """``report.json`` of a failed scene: not complete, with the reason (a resumed run retries it)."""
    run_dir = out_root / scene.name
    if not run_dir.is_dir():
        return
    report = {"complete": False, "status": "failed", "scene": scene.name, "input": str(scene.path),
              "kind": scene.kind, "error": outcome.error}
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=1) + "\n")


def failed_outcome(scene: SceneInput, out_root: Path, err: Exception) -> SceneOutcome:
    """A failed scene's outcome with its reason (:func:`failure_reason`), logged, and its failure report."""
    log.debug("%s: failed", scene.name, exc_info=err)
    outcome = SceneOutcome(scene.name, scene.kind, status="failed", error=failure_reason(err))
    log.error("%s: failed: %s", scene.name, outcome.error)
    try:
        write_failure_report(outcome, scene, out_root)
    except OSError as report_err:  # e.g. the disk that failed the scene is still full
        log.warning("%s: the failure report could not be written: %s", scene.name, failure_reason(report_err))
    return outcome


# --- the batch ----------------------------------------------------------------------------------------
def check_adapt_options(options: ReconstructOptions) -> None:
    """``--adapt`` needs torch and a checkpoint to start from (not an ONNX ``--model``): said before any work."""
    if not options.adapting:
        if options.adapt_from is not None:
            raise InputError("--adapt-from is the starting point of --adapt STEPS or --adapt-minutes M; give one")
        return
    if options.model is not None:
        raise InputError("--adapt fine-tunes a checkpoint (--adapt-from CKPT, default the bundled model's) and "
                         "reconstructs with the result; it cannot start from an ONNX --model")
    try:
        has_torch = importlib.util.find_spec("torch") is not None
    except ImportError:
        has_torch = False
    if not has_torch:
        raise InputError("--adapt trains, which needs PyTorch: pip install torch==2.13.0 (the CPU build), then "
                         "pip install 'm3vsnet[train]'")


def check_scene_folder(scene: SceneInput, out_root: Path, options: ReconstructOptions) -> None:
    """A scene's run folder may be written: not a file, no user's data (the output guard), and not the
    results of another input of the same name, unless ``--overwrite``."""
    run_dir = out_root / scene.name
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"is a file, but scene {scene.name}'s outputs go into a folder of this name", run_dir)
    check_output_folder(run_dir, RUN_KIND, [scene.path], option=f"--out's folder for scene {scene.name}")
    other = other_input(scene, run_dir)
    if other is not None and not options.overwrite:
        raise InputError(f"holds the results of {other}, not of {os.path.abspath(scene.path)} (this run's input of "
                         f"the same name); give another --out, or --overwrite to replace them", run_dir)


def plan_batch(options: ReconstructOptions) -> tuple[Path, list[SceneInput], dict]:
    """The output folder and the scenes of the run, with every check that needs no scene's work done first:
    options, inputs, and the output guards (:func:`m3vsnet.runtime.runs.guard.check_output_folder`); and what
    the batch record says of the whole batch (:func:`m3vsnet.shards.shard_record`: every scene, the settings)."""
    check_adapt_options(options)
    if options.mesh:  # before any work: without the [mesh] extra, one line says what to install
        require_mesh_libs()
        MeshOptions(depth=options.mesh_depth).validate()
    out_root = options.out_root
    check_output_dir(out_root, "--out")
    options.fusion_options(options.demo)  # a bad combination of fusion options fails here, before any work
    everyone = [SceneInput("demo", "demo", demo_scene())] if options.demo else find_scenes(list(options.inputs))
    scenes = shard_of(everyone, options.shard)  # of the sorted scenes: the same whatever the inputs' order
    if options.shard is not None:
        log.info("shard %d/%d: %d scenes", *options.shard, len(scenes))
    check_output_folder(out_root, BATCH_KIND, [s.path for s in scenes])
    for scene in scenes:
        check_scene_folder(scene, out_root, options)
    return out_root, scenes, shard_record(everyone, options)


def write_batch_record(outcomes: list[SceneOutcome], out_root: Path, shard: tuple[int, int] | None = None,
                       batch: dict | None = None) -> None:
    """``OUT/batch.json``: the batch folder's marker, the shard it is (``[I, N]``, or null), its scenes'
    outcomes (one row each) and ``batch``: the whole batch's scene list and settings (:func:`plan_batch`)."""
    record = {"kind": BATCH_KIND, "shard": list(shard) if shard else None, **(batch or {}),
              "scenes": [asdict(o) for o in outcomes]}
    atomic_write_text(out_root / "batch.json", json.dumps(record, indent=1, default=str) + "\n")


def write_batch_index(outcomes: list[SceneOutcome], out_root: Path) -> Path:
    """``OUT/index.html``: the batch's scenes with links to their reports."""
    return write_index(out_root, [{"name": o.name, "kind": o.kind, "status": o.status, "views": o.views,
                                   "points": o.points, "seconds": round(o.seconds, 1),
                                   "overall": o.metrics.get("cloud", {}).get("overall"), "note": o.error,
                                   "report": (out_root / o.name / "report.html").is_file()} for o in outcomes])


# --- the summary --------------------------------------------------------------------------------------
def print_summary(outcomes: list[SceneOutcome], out_root: Path) -> None:
    """A table of the batch: one row per scene."""
    rows = [("scene", "kind", "status", "views", "points", "seconds", "note")]
    for o in outcomes:
        rows.append((o.name, o.kind, o.status, str(o.views), str(o.points), f"{o.seconds:.1f}", o.error or ""))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)) + "  " + row[-1])
    if out_root.is_dir():
        print(f"outputs in {out_root}")


def print_demo(outcome: SceneOutcome, out_root: Path) -> None:
    """Where the demo's results are, and how good they are against the exact ground truth."""
    run_dir = out_root / outcome.name
    cloud = outcome.metrics.get("cloud", {})
    depth = outcome.metrics.get("depth", {})
    print(f"point cloud: {run_dir / 'points.ply'} ({outcome.points} points)")
    print(f"previews:    {run_dir / 'preview'}")
    print(f"report:      {run_dir / 'report.html'}")
    if cloud:
        print(f"accuracy {cloud['accuracy']:.3f} mm, completeness {cloud['completeness']:.3f} mm, "
              f"overall {cloud['overall']:.3f} mm (mean distances below 20 mm, against the exact ground truth)")
    mesh = outcome.metrics.get("mesh", {})
    if mesh:
        print(f"mesh:        {run_dir / 'mesh.ply'}: accuracy {mesh['accuracy']:.3f} mm, completeness "
              f"{mesh['completeness']:.3f} mm, overall {mesh['overall']:.3f} mm (points sampled on its surface)")
    if depth:
        shares = ", ".join(f"{100 * share:.1f}% within {t} mm" for t, share in depth["within"].items())
        print(f"depth maps:  {shares}; mean abs error {depth['mean_abs_error']:.2f} mm, "
              f"coverage {100 * depth['coverage']:.1f}%")


def print_scores(outcome: SceneOutcome) -> None:
    """A scene's scores against its ground truth, on two lines (:func:`evaluate_ground_truth`)."""
    cloud, depth = outcome.metrics["cloud"], outcome.metrics.get("depth", {})
    print(f"{outcome.name}: accuracy {cloud['accuracy']:.3f}, completeness {cloud['completeness']:.3f}, overall "
          f"{cloud['overall']:.3f} (mean distances in scene units, against the scene's ground truth)")
    if depth:
        shares = ", ".join(f"{100 * share:.1f}% within {t}" for t, share in depth["within"].items())
        print(f"{outcome.name}: depth maps {shares}; mean abs error {depth['mean_abs_error']:.2f}")


def finish_batch(outcomes: list[SceneOutcome], out_root: Path, demo: bool = False) -> int:
    """The summary table (and the demo's or the scenes' scores) printed; the exit status (2: a scene failed)."""
    print_summary(outcomes, out_root)
    if demo:
        print_demo(outcomes[0], out_root)
    for outcome in outcomes:
        if not demo and outcome.metrics.get("cloud"):
            print_scores(outcome)
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:  # each failure is the scene's own, with its reason: exit status 2
        print(f"{len(failed)} of {len(outcomes)} scenes failed: {', '.join(o.name for o in failed)}", file=sys.stderr)
        return 2
    return 0
