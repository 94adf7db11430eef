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


def classify(path: Path) -> str | None:
    """What kind of scene ``path`` is: "mvsnet", "colmap", "images" or ``None``."""
    from m3vsnet.runtime.colmap import is_colmap_project
    from m3vsnet.runtime.images import is_image_file
    from m3vsnet.runtime.scene import is_mvsnet_scene

    if not path.is_dir():
        return None
    if is_mvsnet_scene(path):
        return "mvsnet"
    if is_colmap_project(path):
        return "colmap"
    if sum(1 for p in path.iterdir() if is_image_file(p)) >= 2:
        return "images"
    return None


def find_scenes(inputs: list[Path]) -> list[SceneInput]:
    """Expand the command-line inputs into scenes: each input is a scene, or a folder of scenes."""
    from m3vsnet.runtime.errors import InputError

    scenes: list[SceneInput] = []
    for path in inputs:
        if not path.exists():
            raise InputError("input does not exist", path)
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
    parser.add_argument("inputs", nargs="*", type=Path, metavar="INPUT",
                        help="MVSNet-layout scenes, COLMAP projects, folders of images, or folders of these; "
                             "none: the built-in demo")
    parser.add_argument("--out", type=Path, help="output folder (default ./m3vsnet-out, or ./m3vsnet-demo for the demo)")
    parser.add_argument("--model", type=Path, help="ONNX model (default: the bundled model)")
    parser.add_argument("--views", type=int, dest="num_views", help="views per depth map, reference included "
                        "(default: the model's, or 3)")
    parser.add_argument("--max-side", type=int, help="shrink images so the longer side is at most this")
    parser.add_argument("--max-memory", type=float, metavar="GIB",
                        help="memory budget per view in GiB (the cost volume is processed in tiles that fit it)")
    parser.add_argument("--tile", type=int, metavar="PIXELS",
                        help="tile side in depth-map pixels (default: the largest that fits the memory budget)")
    parser.add_argument("--inverse-depth", action="store_true", help="sample depth hypotheses in inverse depth")
    parser.add_argument("--threads", type=int, help="onnxruntime threads (default: physical cores)")
    parser.add_argument("--preset", default=None, help="fusion preset (dtu, tanks, eth3d, generic; default dtu)")
    parser.add_argument("--photometric", type=float, help="fusion confidence threshold")
    parser.add_argument("--geo-views", type=int, help="fusion: sources that must agree")
    parser.add_argument("--voxel", type=float, dest="voxel_size", help="thin the fused cloud to this voxel size")
    parser.add_argument("--mesh", action="store_true",
                        help="also mesh each fused cloud (OUT/SCENE/mesh.ply, screened Poisson; needs the [mesh] extra)")
    parser.add_argument("--mesh-depth", type=int, default=9, help="Poisson octree depth of --mesh (default 9)")
    parser.add_argument("--resume", action="store_true", help="skip views and scenes whose outputs are complete")
    parser.add_argument("--shard", type=parse_shard, metavar="I/N", help="run only scenes I, I+N, I+2N, ... of the batch")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def evaluate_demo(cloud, scene_dir: Path, run_dir: Path, mesh=None) -> dict:
    """Accuracy and completeness of the demo's cloud (and mesh: points sampled on its surface as
    densely as the ground truth's) against the scene's exact ground truth."""
    from m3vsnet.fusion.metrics import dtu_metrics, evaluate_depth_dirs
    from m3vsnet.fusion.ply import read_ply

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


def reconstruct_scene(scene: SceneInput, out_root: Path, args: argparse.Namespace) -> SceneOutcome:
    """All stages for one scene; raises on failure (the batch loop reports it)."""
    from m3vsnet.fusion.fuse import fuse_and_write, preset_options
    from m3vsnet.fusion.report import write_run_report
    from m3vsnet.runtime.atomic import atomic_write_text
    from m3vsnet.runtime.inference import InferOptions, infer_scene
    from m3vsnet.runtime.memory import peak_rss

    outcome = SceneOutcome(scene.name, scene.kind)
    run_dir = out_root / scene.name
    report_path = run_dir / "report.json"
    if (args.resume and report_path.is_file() and (run_dir / "points.ply").is_file()
            and (not args.mesh or (run_dir / "mesh.ply").is_file())):
        previous = json.loads(report_path.read_text())
        if previous.get("complete"):
            outcome.status, outcome.views, outcome.points = "skipped", previous["views"], previous["points"]
            outcome.metrics = previous.get("metrics", {})
            return outcome
    started = time.perf_counter()
    times: dict[str, float] = {}
    scene_dir = scene.path
    if scene.kind in ("colmap", "images"):
        t0 = time.perf_counter()
        scene_dir = run_dir / "scene"
        if scene.kind == "colmap":
            from m3vsnet.runtime.colmap import convert_colmap

            if not (args.resume and (scene_dir / "pair.txt").is_file()):
                convert_colmap(scene.path, scene_dir, progress=not args.quiet)
        else:
            from m3vsnet.runtime.sfm import images_to_scene

            images_to_scene(scene.path, scene_dir, resume=args.resume, progress=not args.quiet)
        times["sfm" if scene.kind == "images" else "convert"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    model = args.model
    if model is None and scene.kind == "demo":
        from m3vsnet.runtime.model import DEMO_MODEL_PATH

        model = DEMO_MODEL_PATH
    infer_options = InferOptions(model=model, num_views=args.num_views, max_side=args.max_side,
                                 inverse_depth=args.inverse_depth, resume=args.resume, threads=args.threads,
                                 max_memory=args.max_memory, tile=args.tile, progress=not args.quiet)
    summary = infer_scene(scene_dir, run_dir, infer_options)
    times["infer"] = time.perf_counter() - t0
    log.info("%s: %s", scene.name, summary.format())

    t0 = time.perf_counter()
    preset = args.preset or "dtu"
    photometric = args.photometric
    if photometric is None and scene.kind == "demo":
        photometric = DEMO_PHOTOMETRIC
    fusion_options = preset_options(preset, photometric=photometric, geo_views=args.geo_views,
                                    voxel_size=args.voxel_size)
    cloud, fusion_stats = fuse_and_write(run_dir, fusion_options, progress=not args.quiet, comment=f"preset={preset}")
    times["fuse"] = time.perf_counter() - t0

    mesh = None
    if args.mesh:
        from m3vsnet.fusion.mesh import MeshOptions, mesh_run

        t0 = time.perf_counter()
        mesh, _ = mesh_run(run_dir, MeshOptions(depth=args.mesh_depth, threads=args.threads or 0))
        times["mesh"] = time.perf_counter() - t0

    outcome.views = len(summary.views_done) + len(summary.views_skipped)
    outcome.points = len(cloud)
    if scene.kind == "demo":
        t0 = time.perf_counter()
        outcome.metrics = evaluate_demo(cloud, scene_dir, run_dir, mesh)
        times["evaluate"] = time.perf_counter() - t0
    outcome.seconds = time.perf_counter() - started
    outcome.status = "done"
    report = {"complete": True, "scene": scene.name, "input": str(scene.path), "kind": scene.kind,
              "views": outcome.views, "points": outcome.points, "seconds": {k: round(v, 3) for k, v in times.items()},
              "seconds_total": round(outcome.seconds, 3), "peak_memory_bytes": peak_rss(),
              "inference": summary.as_dict(), "fusion": {"preset": preset, **asdict(fusion_options), **fusion_stats},
              "metrics": outcome.metrics}
    if mesh is not None:
        report["mesh"] = mesh.stats
    atomic_write_text(report_path, json.dumps(report, indent=1, default=str) + "\n")
    write_run_report(run_dir, mesh=mesh, cloud=cloud)
    return outcome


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


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.errors import InputError

    if args.mesh:  # before any work: without the [mesh] extra, one line says what to install
        from m3vsnet.fusion.mesh import MeshOptions, require_mesh_libs

        require_mesh_libs()
        MeshOptions(depth=args.mesh_depth).validate()
    demo = not args.inputs
    if demo:
        scenes = [SceneInput("demo", "demo", demo_scene())]
    else:
        scenes = find_scenes(args.inputs)
    if args.shard is not None:
        index, count = args.shard
        scenes = [s for i, s in enumerate(scenes) if i % count == index]
        log.info("shard %d/%d: %d scenes", index, count, len(scenes))
    out_root = args.out or Path("m3vsnet-demo" if demo else "m3vsnet-out")
    out_root.mkdir(parents=True, exist_ok=True)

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
        outcomes.append(outcome)
    write_batch_index(outcomes, out_root)
    print_summary(outcomes, out_root)
    if demo:
        print_demo(outcomes[0], out_root)
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:
        print(f"{len(failed)} of {len(outcomes)} scenes failed: {', '.join(o.name for o in failed)}", file=sys.stderr)
        return 1
    return 0
