"""``m3vsnet reconstruct``: scenes or image folders to depth maps and fused point clouds.

This is the composition of the stages, each of which also runs alone on files:
structure from motion (``runtime.sources.sfm``, plain image folders only) or COLMAP conversion
(``runtime.sources.convert``), inference (``runtime.engine.driver``, ``m3vsnet infer``), fusion
(``fusion.fuse``, ``m3vsnet fuse``) and evaluation (``fusion.metrics``).

With no input it runs the built-in demo: a synthetic scene (made once, then reused from the
cache), reconstructed with the bundled model, fused, and scored against its exact ground truth.

Each scene writes ``OUT/SCENE/`` in the layout of DESIGN.md ("Outputs of a reconstruction").
A scene that fails is reported and skipped; the others finish.  ``--resume`` redoes nothing
complete; ``--shard I/N`` takes every N-th scene so a batch can be split across machines.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

log = logging.getLogger("m3vsnet")

#: The built-in demo scene: seed and size (the bundled model was not trained on this seed).
DEMO_SEED = 1000
DEMO_KIND = "object"
DEMO_SIZE = (320, 256)
DEMO_VIEWS = 12
#: The demo's fusion confidence threshold.  The unsupervised model's probability volumes are flatter
#: than a supervised MVSNet's, so DTU's 0.8 keeps a third of what 0.5 keeps, at a worse overall
#: score (measured on the demo: overall 3.13 mm at 0.8, 2.31 mm at 0.5).
DEMO_PHOTOMETRIC = 0.5


@dataclass
class SceneInput:
    """One scene of a batch: its name, what kind of input it is, and where it is."""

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


def demo_scene(width: int = DEMO_SIZE[0], height: int = DEMO_SIZE[1]) -> Path:
    """The built-in demo scene, rendered into the cache on first use and reused afterwards."""
    from m3vsnet.runtime.cache import cache_dir
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    path = cache_dir() / "demo" / f"{DEMO_KIND}-seed{DEMO_SEED}-{width}x{height}-{DEMO_VIEWS}views"
    if not (path / "gt" / "scene.json").is_file():
        log.info("rendering the demo scene into %s", path)
        tmp = path.with_name(path.name + ".partial")
        make_synthetic_scene(tmp, DEMO_SEED, DEMO_KIND, width, height, DEMO_VIEWS, progress=True)
        if path.exists():
            import shutil

            shutil.rmtree(path)
        os.replace(tmp, path)
    return path


def find_scenes(inputs: list[Path]) -> list[SceneInput]:
    """Expand the command-line inputs into scenes: each input is a scene, or a folder of scenes."""
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.sources.inputs import classify

    scenes: list[SceneInput] = []
    seen: set[str] = set()
    for path in inputs:
        if not path.exists():
            raise InputError("input does not exist", path)
        if not path.is_dir():
            raise InputError("is a file; an input is a scene folder (MVSNet layout, IDR / NeuS, NeRF, COLMAP "
                             "project, folder of images) or a folder of scenes", path)
        kind = classify(path)
        if kind is not None:
            inner = [SceneInput(path.name, kind, path)]
        else:
            inner = [SceneInput(p.name, k, p) for p in sorted(path.iterdir())
                     if not p.name.startswith(".") and (k := classify(p)) is not None]
        if not inner:
            raise InputError("neither a scene (MVSNet layout, IDR / NeuS, NeRF, COLMAP project, folder of "
                             "images) nor a folder of scenes", path)
        for scene in inner:  # the same scene named twice (or through a link) is one scene
            real = os.path.realpath(scene.path)
            if real not in seen:
                seen.add(real)
                scenes.append(scene)
    names = [s.name for s in scenes]
    for scene in scenes:  # two inputs of the same name must not write into one folder
        if names.count(scene.name) > 1:
            scene.name = f"{scene.path.parent.name}_{scene.name}"
    return scenes


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"I/N"`` to ``(I, N)`` with ``0 <= I < N``."""
    if text is None:
        return None
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard takes I/N, e.g. 0/4, not {text!r}") from None
    if not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, not {text!r}")
    return index, count


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.fusion.cli_fuse import add_threshold_arguments
    from m3vsnet.fusion.fuse import PRESETS, FusionOptions
    from m3vsnet.runtime.engine.backends import add_backend_arguments
    from m3vsnet.runtime.cli.infer import view_list
    from m3vsnet.runtime.cli.argtypes import (add_depth_sampling_arguments, existing_file, existing_path, int_range,
                                              nonnegative_float, nonnegative_int, output_dir, positive_float,
                                              positive_int)

    dtu = FusionOptions(**PRESETS["dtu"])
    parser.add_argument("inputs", nargs="*", type=existing_path, metavar="INPUT",
                        help="scenes (MVSNet layout, IDR / NeuS, NeRF transforms.json), COLMAP projects, folders of images, or folders "
                             "of these; none: the built-in demo")
    parser.add_argument("--out", type=output_dir,
                        help="output folder (default ./m3vsnet-out, or ./m3vsnet-demo for the demo)")
    parser.add_argument("--model", type=existing_file("ONNX model file"),
                        help="ONNX model (default: the bundled model)")
    parser.add_argument("--views", type=int_range(2), dest="num_views", metavar="N",
                        help="views per depth map, reference and sources together (default: the model's, or 3); "
                             "--only limits which of the scene's views are reference views")
    parser.add_argument("--only", type=view_list, metavar="IDS",
                        help="comma-separated reference view ids to compute (default: every view)")
    parser.add_argument("--max-side", type=int_range(32), metavar="S",
                        help="shrink images so the longer side is at most S pixels (at least 32)")
    parser.add_argument("--max-memory", type=positive_float, metavar="GIB",
                        help="memory budget per view in GiB (default: half of the available memory, at most "
                             "4 GiB); the cost volume is processed in tiles that fit it")
    parser.add_argument("--tile", type=int_range(8), metavar="PIXELS",
                        help="tile side in depth-map pixels (default: the largest that fits the memory budget)")
    add_depth_sampling_arguments(parser)
    parser.add_argument("--threads", type=positive_int, help="onnxruntime threads (default: physical cores)")
    add_backend_arguments(parser)
    add_threshold_arguments(parser)
    parser.add_argument("--geo-views", type=int_range(0, dtu.num_sources),
                        help=f"fusion: sources that must agree (default: the preset's, dtu {dtu.geo_views})")
    parser.add_argument("--voxel", type=positive_float, dest="voxel_size",
                        help="thin the fused cloud to this voxel size (default: off)")
    parser.add_argument("--resume", action="store_true",
                        help="keep what is complete and was made with the same settings; redo what the changed "
                             "settings change (fusion only, or inference too)")
    parser.add_argument("--mesh", action="store_true",
                        help="also mesh each fused cloud (OUT/SCENE/mesh.ply, screened Poisson; needs the [mesh] extra)")
    parser.add_argument("--mesh-depth", type=int_range(4, 14), default=9, help="Poisson octree depth of --mesh (default 9)")
    parser.add_argument("--colmap", action="store_true",
                        help="also write each scene as a COLMAP dense workspace in OUT/SCENE/colmap (m3vsnet export-colmap)")
    parser.add_argument("--shard", type=parse_shard, metavar="I/N", help="run only scenes I, I+N, I+2N, ... of the batch")
    parser.add_argument("--adapt", type=nonnegative_int, metavar="STEPS", default=0,
                        help="first fine-tune the model on each scene's own views for this many steps, without "
                             "ground truth (m3vsnet adapt; needs the [train] extra)")
    parser.add_argument("--adapt-minutes", type=nonnegative_float, metavar="M", default=0.0,
                        help="fine-tune on each scene for this many minutes instead")
    parser.add_argument("--adapt-from", type=existing_file("checkpoint file"), metavar="CKPT",
                        help="checkpoint the adaptation starts from (default: the bundled model's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    from m3vsnet.cluster import add_arguments as add_cluster_arguments

    add_cluster_arguments(parser)


def has_ground_truth(scene_dir: Path) -> bool:
    """Whether a scene carries exact ground truth as ``m3vsnet synth`` writes it (``gt/points.ply``, ``gt/depth_4``)."""
    return (scene_dir / "gt" / "points.ply").is_file() and (scene_dir / "gt" / "depth_4").is_dir()


def evaluate_ground_truth(cloud, scene_dir: Path, run_dir: Path, mesh=None) -> dict:
    """Accuracy and completeness of a cloud (and mesh: points sampled on its surface as densely as the
    ground truth's) against the scene's exact ground truth (:func:`has_ground_truth`), and its depth maps'
    errors where they are at the ground truth's size."""
    from m3vsnet.fusion.metrics import dtu_metrics, evaluate_depth_dirs
    from m3vsnet.runtime.formats.ply import read_ply
    from m3vsnet.runtime.errors import InputError

    gt_cloud = read_ply(scene_dir / "gt" / "points.ply")
    cloud_metrics = dtu_metrics(cloud.points, gt_cloud.points, spacing=0.0, max_dist=20.0)
    metrics = {"cloud": cloud_metrics.as_dict()}
    try:
        metrics["depth"] = evaluate_depth_dirs(run_dir / "depth", scene_dir / "gt" / "depth_4")["pooled"]
    except InputError as err:  # e.g. depth maps of a shrunk input (--max-side): no pixel-wise comparison
        log.info("%s: depth maps not scored against gt/depth_4: %s", run_dir.name, err)
    if mesh is not None:
        from m3vsnet.fusion.mesh import sample_surface
        from m3vsnet.runtime.synthetic import POINT_SPACING

        samples = sample_surface(mesh, POINT_SPACING)
        metrics["mesh"] = dtu_metrics(samples, gt_cloud.points, spacing=0.0, max_dist=20.0).as_dict()
    return metrics


def fusion_options_of(args: argparse.Namespace, demo: bool, run_dir: Path | None = None):
    """The fusion options of the run (validated: a bad combination fails before any scene starts).

    With neither ``--photometric`` nor ``--preset``, the confidence threshold is the one recorded for
    the model of ``run_dir`` (``RUN/model.json``), else the demo's or the preset's."""
    from m3vsnet.fusion.fuse import default_photometric, preset_options

    photometric = args.photometric if run_dir is None else default_photometric(run_dir, args.preset, args.photometric)
    if photometric is None and args.preset is None and demo:
        photometric = DEMO_PHOTOMETRIC
    return preset_options(args.preset or "dtu", photometric=photometric, geo_views=args.geo_views,
                          voxel_size=args.voxel_size).validate()


def _previous_report(path: Path) -> dict | None:
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) else None


def reconstruct_scene(scene: SceneInput, out_root: Path, args: argparse.Namespace,
                      claims: "FolderClaims | None" = None) -> SceneOutcome:
    """All stages for one scene; raises on failure (the batch loop reports it).

    With ``--resume`` every stage keeps what is complete and was made with the same settings and inputs:
    inference redoes the views whose model, D, views, input size or input files changed
    (:func:`infer_scene`), fusion runs again when any view was computed or a fusion option changed, and a
    scene where nothing changed is skipped.  Nothing is written before the scene's checks pass; then the
    batch folder and the scene's run folder are claimed (made, marked, locked: ``claims``).
    """
    from m3vsnet.runtime.formats.ownership import FolderClaims

    if claims is None:
        with FolderClaims() as own:
            return reconstruct_scene(scene, out_root, args, own)
    job = SceneJob(scene, out_root / scene.name, args, claims, out_root)
    try:
        return job.run()
    finally:
        claims.release(job.run_dir)


class SceneJob:
    """One scene of ``reconstruct``, stage by stage: input, adaptation, inference, fusion, mesh, scores, report."""

    def __init__(self, scene: SceneInput, run_dir: Path, args: argparse.Namespace, claims, out_root: Path):
        self.scene, self.run_dir, self.args, self.claims, self.out_root = scene, run_dir, args, claims, out_root
        self.times: dict[str, float] = {}
        self.outcome = SceneOutcome(scene.name, scene.kind)
        self.adaptation = None
        #: seconds the scene spent before this job (its views computed by other processes), counted in its time
        self.offset = 0.0

    def claim(self) -> None:
        """The batch folder and this scene's run folder, made, marked and locked (once)."""
        from m3vsnet.runtime.formats.ownership import BATCH_KIND, RUN_KIND

        self.claims.take(self.out_root, BATCH_KIND, "batch folder")
        self.claims.take(self.run_dir, RUN_KIND, "scene's run folder")

    def timed(self, name: str, stage, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return stage(*args, **kwargs)
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0

    def run(self) -> SceneOutcome:
        started = time.perf_counter()
        previous = _previous_report(self.run_dir / "report.json") if self.args.resume else None
        scene_dir = self.input_scene()
        model = self.model_for(scene_dir)
        summary = self.timed("infer", self.infer, scene_dir, model)
        log.info("%s: %s", self.scene.name, summary.format())
        fusion_options = fusion_options_of(self.args, self.scene.kind == "demo", self.run_dir)
        settings = {"preset": self.args.preset or "dtu", **fusion_options.settings()}
        self.outcome.views = len(summary.views_done + summary.views_skipped)
        if self.unchanged(previous, summary, settings):
            self.outcome.status, self.outcome.points = "skipped", previous["points"]
            self.outcome.metrics = previous.get("metrics", {})
            return self.outcome
        cloud, fusion = self.timed("fuse", self.fuse, fusion_options)
        mesh = self.timed("mesh", self.mesh) if self.args.mesh else None
        if self.args.colmap:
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
        from m3vsnet.runtime.sources.inputs import prepare_scene

        if self.scene.kind not in ("colmap", "images"):
            return self.scene.path
        self.claim()
        stage = "sfm" if self.scene.kind == "images" else "convert"
        return self.timed(stage, prepare_scene, self.scene.path, self.scene.kind, self.run_dir / "scene",
                          self.args.resume, not self.args.quiet)

    def model_for(self, scene_dir: Path):
        """The model to infer with: ``--model``, the scene's adaptation (``--adapt``), the demo's, or the default."""
        args = self.args
        if args.adapt or args.adapt_minutes:
            from m3vsnet.adaptation import adapt

            self.claim()
            self.adaptation = self.timed("adapt", adapt, scene_dir, self.run_dir / "adapted" / "model.onnx",
                                         checkpoint=args.adapt_from, steps=args.adapt, minutes=args.adapt_minutes,
                                         max_side=args.max_side, depth_sampling=args.depth_sampling,
                                         resume=args.resume, progress=not args.quiet)
            return self.adaptation.model
        if args.model is None and self.scene.kind == "demo":
            from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH

            return DEMO_MODEL_PATH
        return args.model

    def infer_options(self, model):
        """The inference's options (:class:`InferOptions`) from the command's."""
        from m3vsnet.runtime.engine.driver import InferOptions

        args = self.args
        return InferOptions(model=model, num_views=args.num_views, max_side=args.max_side,
                            depth_sampling=args.depth_sampling, resume=args.resume, views=args.only,
                            threads=args.threads, max_memory=args.max_memory, tile=args.tile,
                            progress=not args.quiet, backend=args.backend, precision=args.precision)

    def estimator_for(self, model):
        """The estimator that runs ``model`` (None: the inference makes one from its options)."""
        return None

    def infer(self, scene_dir: Path, model):
        """Plan the inference and check that fusion can use what it will make (both before anything is
        written), then claim the folders and run it."""
        from m3vsnet.runtime.engine.driver import plan_inference, run_inference

        plan = plan_inference(scene_dir, self.run_dir, self.infer_options(model), self.estimator_for(model))
        self.check_fusion(plan)
        self.claim()
        return run_inference(plan, self.claims)

    def check_fusion(self, plan) -> None:
        """:class:`InputError` now, not after the inference, when ``--geo-views`` asks more agreeing sources
        than the views will have depth maps for (a default is lowered instead, when the fusion runs)."""
        from m3vsnet.fusion.fuse import fit_geo_views, fusion_sources
        from m3vsnet.runtime.formats.runfolder import views_on_disk

        options = fusion_options_of(self.args, self.scene.kind == "demo")
        available = set(plan.sources) | set(views_on_disk(self.run_dir))
        sources = fusion_sources(plan.run_pairs(), available, options.num_sources)
        if self.args.geo_views is not None or not any(sources.values()):
            fit_geo_views(sources, options, explicit=self.args.geo_views is not None, where=self.scene.path)

    def unchanged(self, previous: dict | None, summary, fusion_settings: dict) -> bool:
        """Whether a resumed scene is complete as it is: no view computed, the same views and fusion settings,
        and the mesh there when asked for.  Says why the fusion runs again when only its settings changed."""
        if previous is None or not previous.get("complete") or not (self.run_dir / "points.ply").is_file():
            return False
        before = previous.get("settings", {}).get("fusion")
        previous_views = sorted(previous.get("inference", {}).get("views_done", [])
                                + previous.get("inference", {}).get("views_skipped", []))
        views = sorted(summary.views_done + summary.views_skipped)
        meshed = not self.args.mesh or (self.run_dir / "mesh.ply").is_file()  # --mesh on a scene not meshed yet
        meshed = meshed and (not self.args.colmap or (self.run_dir / "colmap" / "fused.ply.vis").is_file())
        if not summary.views_done and previous_views == views and before == fusion_settings and meshed:
            return True
        if not summary.views_done and before is not None and before != fusion_settings:
            changed = [f"{k} {before.get(k)} -> {v}" for k, v in fusion_settings.items() if before.get(k) != v]
            log.info("%s: fusion settings changed (%s): fusing again, depth maps kept", self.scene.name,
                     "; ".join(changed))
        return False

    def fuse(self, options):
        """The fused cloud, and the fusion's record (options as used, with the statistics)."""
        from m3vsnet.fusion.fuse import fuse_and_write

        preset = self.args.preset or "dtu"
        cloud, stats = fuse_and_write(self.run_dir, options, progress=not self.args.quiet, comment=f"preset={preset}",
                                      explicit_geo_views=self.args.geo_views is not None)
        used = replace(options, geo_views=stats["geo_views"])
        return cloud, {"preset": preset, **asdict(used), **stats}

    def export_colmap(self, options) -> None:
        """``RUN/colmap``: the scene as a COLMAP dense workspace, fused with the run's own options."""
        from m3vsnet.fusion.colmap_workspace import export_workspace

        export_workspace(self.run_dir, self.run_dir / "colmap", options, progress=not self.args.quiet)

    def mesh(self):
        from m3vsnet.fusion.mesh import MeshOptions, mesh_run

        mesh, _ = mesh_run(self.run_dir, MeshOptions(depth=self.args.mesh_depth))
        return mesh

    def write_report(self, summary, fusion_settings: dict, fusion: dict, cloud, mesh) -> None:
        """``report.json`` (complete: a resumed run may skip the scene) and ``report.html``."""
        from m3vsnet.fusion.report import write_run_report
        from m3vsnet.runtime.formats.atomic import atomic_write_text
        from m3vsnet.runtime.engine.memory import peak_rss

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


def write_failure_report(outcome: SceneOutcome, scene: SceneInput, out_root: Path) -> None:
    """``report.json`` of a failed scene: not complete, with the reason (a resumed run retries it)."""
    from m3vsnet.runtime.formats.atomic import atomic_write_text

    run_dir = out_root / scene.name
    if not run_dir.is_dir():
        return
    report = {"complete": False, "status": "failed", "scene": scene.name, "input": str(scene.path),
              "kind": scene.kind, "error": outcome.error}
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=1) + "\n")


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


def write_batch_index(outcomes: list[SceneOutcome], out_root: Path) -> Path:
    """``OUT/index.html``: the batch's scenes with links to their reports."""
    from m3vsnet.fusion.report import write_index

    return write_index(out_root, [{"name": o.name, "kind": o.kind, "status": o.status, "views": o.views,
                                   "points": o.points, "seconds": round(o.seconds, 1),
                                   "overall": o.metrics.get("cloud", {}).get("overall"), "note": o.error,
                                   "report": (out_root / o.name / "report.html").is_file()} for o in outcomes])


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


def check_adapt_options(args: argparse.Namespace) -> None:
    """``--adapt`` needs torch and a checkpoint to start from (not an ONNX ``--model``): said before any work."""
    import importlib.util

    from m3vsnet.runtime.errors import InputError

    if not (args.adapt or args.adapt_minutes):
        if args.adapt_from is not None:
            raise InputError("--adapt-from is the starting point of --adapt STEPS or --adapt-minutes M; give one")
        return
    if args.model is not None:
        raise InputError("--adapt fine-tunes a checkpoint (--adapt-from CKPT, default the bundled model's) and "
                         "reconstructs with the result; it cannot start from an ONNX --model")
    try:
        has_torch = importlib.util.find_spec("torch") is not None
    except ImportError:
        has_torch = False
    if not has_torch:
        raise InputError("--adapt trains, which needs PyTorch: pip install torch==2.13.0 (the CPU build), then "
                         "pip install 'm3vsnet[train]'")


def plan_batch(args: argparse.Namespace) -> tuple[Path, list[SceneInput]]:
    """The output folder and the scenes of the run, with every check that needs no scene's work done first:
    options, inputs, and the output guards (:func:`m3vsnet.runtime.sources.guard.check_output_folder`)."""
    from m3vsnet.runtime.cli.argtypes import check_output_dir
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.formats.ownership import BATCH_KIND, RUN_KIND
    from m3vsnet.runtime.sources.guard import check_output_folder

    check_adapt_options(args)
    if args.mesh:  # before any work: without the [mesh] extra, one line says what to install
        from m3vsnet.fusion.mesh import MeshOptions, require_mesh_libs

        require_mesh_libs()
        MeshOptions(depth=args.mesh_depth).validate()
    demo = not args.inputs
    out_root = args.out or Path("m3vsnet-demo" if demo else "m3vsnet-out")
    check_output_dir(out_root, "--out")
    fusion_options_of(args, demo)  # a bad combination of fusion options fails here, before any work
    scenes = [SceneInput("demo", "demo", demo_scene())] if demo else find_scenes(args.inputs)
    if args.shard is not None:
        index, count = args.shard
        scenes = [s for i, s in enumerate(scenes) if i % count == index]
        log.info("shard %d/%d: %d scenes", index, count, len(scenes))
    check_output_folder(out_root, BATCH_KIND, [s.path for s in scenes])
    for scene in scenes:
        run_dir = out_root / scene.name
        if run_dir.exists() and not run_dir.is_dir():
            raise InputError(f"is a file, but scene {scene.name}'s outputs go into a folder of this name", run_dir)
        check_output_folder(run_dir, RUN_KIND, [scene.path], option=f"--out's folder for scene {scene.name}")
    return out_root, scenes


def failure_reason(err: Exception) -> str:
    """One line for a scene's failure: bad input as it is, file-system faults with their file, anything
    else with its type (the traceback is logged with -v)."""
    from m3vsnet.runtime.errors import InputError

    if isinstance(err, InputError):
        return str(err)
    if isinstance(err, OSError) and err.strerror:
        return f"{err.filename}: {err.strerror}" if err.filename else err.strerror
    if isinstance(err, MemoryError):
        return "out of memory (try a smaller --max-memory budget or --max-side)"
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:300]}{'...' if len(text) > 300 else ''}"


def run_batch(scenes: list[SceneInput], out_root: Path, args: argparse.Namespace, demo: bool,
              claims) -> list[SceneOutcome]:
    """Every scene in turn; a scene that fails (bad input, a full disk, memory, an engine error) is
    reported with its reason and the batch goes on."""
    from m3vsnet.runtime.formats.ownership import FolderLocked

    outcomes = []
    for number, scene in enumerate(scenes, 1):
        log.info("[%d/%d] %s (%s)", number, len(scenes), scene.name, scene.kind)
        try:
            outcome = reconstruct_scene(scene, out_root, args, claims)
        except Exception as err:  # noqa: BLE001 - one scene's fault must not stop the batch
            if demo or (isinstance(err, FolderLocked) and err.folder == out_root):  # another run has the batch
                raise
            outcome = failed_outcome(scene, out_root, err)
        outcomes.append(outcome)
    return outcomes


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


def write_batch_record(outcomes: list[SceneOutcome], out_root: Path, shard: tuple[int, int] | None = None) -> None:
    """``OUT/batch.json``: the batch folder's marker, the shard it is (``[I, N]``, or null) and its scenes'
    outcomes (one row each)."""
    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.formats.ownership import BATCH_KIND

    record = {"kind": BATCH_KIND, "shard": list(shard) if shard else None, "scenes": [asdict(o) for o in outcomes]}
    atomic_write_text(out_root / "batch.json", json.dumps(record, indent=1, default=str) + "\n")


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.formats.ownership import BATCH_KIND, FolderClaims

    if args.ray is not None or args.merge is not None:  # a batch on a Ray cluster, or merging shards' batches
        from m3vsnet import cluster

        return cluster.run(args)
    demo = not args.inputs
    out_root, scenes = plan_batch(args)
    with FolderClaims() as claims:
        if out_root.is_dir():  # an existing batch folder is locked before any work (a second run stops here)
            claims.take(out_root, BATCH_KIND, "batch folder")
        outcomes = run_batch(scenes, out_root, args, demo, claims)
        if out_root.is_dir():  # a batch whose every scene failed its checks leaves nothing behind
            write_batch_record(outcomes, out_root, args.shard)
            write_batch_index(outcomes, out_root)
    return finish_batch(outcomes, out_root, demo)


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
