"""``m3vsnet reconstruct``: scenes or image folders to depth maps and fused point clouds.

This is the composition of the stages, each of which also runs alone on files:
structure from motion (``runtime.sfm``, plain image folders only) or COLMAP conversion
(``runtime.colmap``), inference (``runtime.inference``, ``m3vsnet infer``), fusion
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
from dataclasses import asdict, dataclass, field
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
    kind: str  # "mvsnet" | "colmap" | "images" | "demo"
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
    for path in inputs:
        if not path.exists():
            raise InputError("input does not exist", path)
        if not path.is_dir():
            raise InputError("is a file; an input is a scene folder (MVSNet layout, COLMAP project, folder of "
                             "images) or a folder of scenes", path)
        kind = classify(path)
        if kind is not None:
            scenes.append(SceneInput(path.name, kind, path))
            continue
        inner = [SceneInput(p.name, k, p) for p in sorted(path.iterdir())
                 if not p.name.startswith(".") and (k := classify(p)) is not None]
        if not inner:
            raise InputError("neither a scene (MVSNet layout, COLMAP project, folder of images) "
                             "nor a folder of scenes", path)
        scenes.extend(inner)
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
    from m3vsnet.runtime.cli.argtypes import (existing_file, existing_path, int_range, nonnegative_float,
                                              nonnegative_int, output_dir, positive_float, positive_int)

    dtu = FusionOptions(**PRESETS["dtu"])
    parser.add_argument("inputs", nargs="*", type=existing_path, metavar="INPUT",
                        help="MVSNet-layout scenes, COLMAP projects, folders of images, or folders of these; "
                             "none: the built-in demo")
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
    parser.add_argument("--inverse-depth", action="store_true", help="sample depth hypotheses in inverse depth")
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
    parser.add_argument("--shard", type=parse_shard, metavar="I/N", help="run only scenes I, I+N, I+2N, ... of the batch")
    parser.add_argument("--adapt", type=nonnegative_int, metavar="STEPS", default=0,
                        help="first fine-tune the model on each scene's own views for this many steps, without "
                             "ground truth (m3vsnet adapt; needs the [train] extra)")
    parser.add_argument("--adapt-minutes", type=nonnegative_float, metavar="M", default=0.0,
                        help="fine-tune on each scene for this many minutes instead")
    parser.add_argument("--adapt-from", type=existing_file("checkpoint file"), metavar="CKPT",
                        help="checkpoint the adaptation starts from (default: the bundled model's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def evaluate_demo(cloud, scene_dir: Path, run_dir: Path, mesh=None) -> dict:
    """Accuracy and completeness of the demo's cloud (and mesh: points sampled on its surface as
    densely as the ground truth's) against the scene's exact ground truth."""
    from m3vsnet.fusion.metrics import dtu_metrics, evaluate_depth_dirs
    from m3vsnet.runtime.formats.ply import read_ply

    gt_cloud = read_ply(scene_dir / "gt" / "points.ply")
    cloud_metrics = dtu_metrics(cloud.points, gt_cloud.points, spacing=0.0, max_dist=20.0)
    depth_metrics = evaluate_depth_dirs(run_dir / "depth", scene_dir / "gt" / "depth_4")["pooled"]
    metrics = {"cloud": cloud_metrics.as_dict(), "depth": depth_metrics}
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


def reconstruct_scene(scene: SceneInput, out_root: Path, args: argparse.Namespace) -> SceneOutcome:
    """All stages for one scene; raises on failure (the batch loop reports it).

    With ``--resume`` every stage keeps what is complete and was made with the same settings: inference
    redoes the views whose model, D, views or input size changed (:func:`infer_scene`), fusion runs
    again when any view was computed or a fusion option changed, and a scene where nothing changed is
    skipped.
    """
    from m3vsnet.fusion.fuse import fuse_and_write
    from m3vsnet.fusion.report import write_run_report
    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
    from m3vsnet.runtime.sources.inputs import prepare_scene
    from m3vsnet.runtime.engine.memory import peak_rss

    outcome = SceneOutcome(scene.name, scene.kind)
    run_dir = out_root / scene.name
    report_path = run_dir / "report.json"
    previous = _previous_report(report_path) if args.resume else None
    started = time.perf_counter()
    times: dict[str, float] = {}
    if scene.kind in ("colmap", "images"):
        t0 = time.perf_counter()
        scene_dir = prepare_scene(scene.path, scene.kind, run_dir / "scene", args.resume, not args.quiet)
        times["sfm" if scene.kind == "images" else "convert"] = time.perf_counter() - t0
    else:
        scene_dir = scene.path

    model = args.model
    adaptation = None
    if args.adapt or args.adapt_minutes:
        from m3vsnet.training.adaptation import adapt

        t0 = time.perf_counter()
        adaptation = adapt(scene_dir, run_dir / "adapted" / "model.onnx", checkpoint=args.adapt_from,
                           steps=args.adapt, minutes=args.adapt_minutes, resume=args.resume, progress=not args.quiet)
        model = adaptation.model
        times["adapt"] = time.perf_counter() - t0
    elif model is None and scene.kind == "demo":
        from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH

        model = DEMO_MODEL_PATH
    t0 = time.perf_counter()
    infer_options = InferOptions(model=model, num_views=args.num_views, max_side=args.max_side,
                                 inverse_depth=args.inverse_depth, resume=args.resume, views=args.only,
                                 threads=args.threads, max_memory=args.max_memory, tile=args.tile,
                                 progress=not args.quiet, backend=args.backend, precision=args.precision)
    summary = infer_scene(scene_dir, run_dir, infer_options)
    times["infer"] = time.perf_counter() - t0
    log.info("%s: %s", scene.name, summary.format())

    preset = args.preset or "dtu"
    fusion_options = fusion_options_of(args, scene.kind == "demo", run_dir)
    fusion_settings = {"preset": preset, **fusion_options.settings()}
    views = sorted(summary.views_done + summary.views_skipped)
    outcome.views = len(views)
    if previous is not None and previous.get("complete") and (run_dir / "points.ply").is_file():
        before = previous.get("settings", {}).get("fusion")
        previous_views = sorted(previous.get("inference", {}).get("views_done", [])
                                + previous.get("inference", {}).get("views_skipped", []))
        meshed = not args.mesh or (run_dir / "mesh.ply").is_file()  # --mesh on a scene not meshed yet: redo it
        if not summary.views_done and previous_views == views and before == fusion_settings and meshed:
            outcome.status, outcome.points = "skipped", previous["points"]
            outcome.metrics = previous.get("metrics", {})
            return outcome
        if not summary.views_done and before is not None and before != fusion_settings:
            changed = [f"{k} {before.get(k)} -> {v}" for k, v in fusion_settings.items() if before.get(k) != v]
            log.info("%s: fusion settings changed (%s): fusing again, depth maps kept", scene.name,
                     "; ".join(changed))

    t0 = time.perf_counter()
    cloud, fusion_stats = fuse_and_write(run_dir, fusion_options, progress=not args.quiet, comment=f"preset={preset}")
    times["fuse"] = time.perf_counter() - t0

    mesh = None
    if args.mesh:
        from m3vsnet.fusion.mesh import MeshOptions, mesh_run

        t0 = time.perf_counter()
        mesh, _ = mesh_run(run_dir, MeshOptions(depth=args.mesh_depth, threads=args.threads or 0))
        times["mesh"] = time.perf_counter() - t0

    outcome.points = len(cloud)
    if scene.kind == "demo":
        t0 = time.perf_counter()
        outcome.metrics = evaluate_demo(cloud, scene_dir, run_dir, mesh)
        times["evaluate"] = time.perf_counter() - t0
    outcome.seconds = time.perf_counter() - started
    outcome.status = "done"
    report = {"complete": True, "status": "done", "scene": scene.name, "input": str(scene.path), "kind": scene.kind,
              "views": outcome.views, "points": outcome.points, "seconds": {k: round(v, 3) for k, v in times.items()},
              "seconds_total": round(outcome.seconds, 3), "peak_memory_bytes": peak_rss(),
              "memory_budget_bytes": summary.memory_budget,
              "settings": {"inference": summary.settings, "fusion": fusion_settings},
              "inference": summary.as_dict(), "fusion": {"preset": preset, **asdict(fusion_options), **fusion_stats},
              "metrics": outcome.metrics,
              "adaptation": adaptation.as_dict() if adaptation is not None else None}
    if mesh is not None:
        report["mesh"] = mesh.stats
    atomic_write_text(report_path, json.dumps(report, indent=1, default=str) + "\n")
    write_run_report(run_dir, mesh=mesh, cloud=cloud)
    return outcome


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


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.cli.argtypes import check_output_dir
    from m3vsnet.runtime.errors import InputError

    check_adapt_options(args)
    if args.mesh:  # before any work: without the [mesh] extra, one line says what to install
        from m3vsnet.fusion.mesh import MeshOptions, require_mesh_libs

        require_mesh_libs()
        MeshOptions(depth=args.mesh_depth).validate()
    demo = not args.inputs
    out_root = args.out or Path("m3vsnet-demo" if demo else "m3vsnet-out")
    check_output_dir(out_root, "--out")
    fusion_options_of(args, demo)  # a bad combination of fusion options fails here, before any work
    if demo:
        scenes = [SceneInput("demo", "demo", demo_scene())]
    else:
        scenes = find_scenes(args.inputs)
    if args.shard is not None:
        index, count = args.shard
        scenes = [s for i, s in enumerate(scenes) if i % count == index]
        log.info("shard %d/%d: %d scenes", index, count, len(scenes))
    for scene in scenes:
        if (out_root / scene.name).exists() and not (out_root / scene.name).is_dir():
            raise InputError(f"is a file, but scene {scene.name}'s outputs go into a folder of this name",
                             out_root / scene.name)

    outcomes = []
    for number, scene in enumerate(scenes, 1):
        log.info("[%d/%d] %s (%s)", number, len(scenes), scene.name, scene.kind)
        try:
            outcome = reconstruct_scene(scene, out_root, args)
        except InputError as err:
            if demo:
                raise
            log.error("%s: failed: %s", scene.name, err)
            outcome = SceneOutcome(scene.name, scene.kind, status="failed", error=str(err))
            write_failure_report(outcome, scene, out_root)
        outcomes.append(outcome)
    if out_root.is_dir():  # a batch whose every scene failed before writing anything leaves nothing behind
        write_batch_index(outcomes, out_root)
    print_summary(outcomes, out_root)
    if demo:
        print_demo(outcomes[0], out_root)
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:  # every failure is bad input (anything else is a bug and raises): exit status 2
        print(f"{len(failed)} of {len(outcomes)} scenes failed: {', '.join(o.name for o in failed)}", file=sys.stderr)
        return 2
    return 0
