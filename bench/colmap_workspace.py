"""COLMAP's fusion of the workspace this project writes, against this project's own fused cloud, on
synthetic scenes with exact ground truth.

    python bench/colmap_workspace.py --seeds 1000 1001 1002 --size 320x256 --out DIR

Each scene: ``m3vsnet synth`` (10 views), ``m3vsnet reconstruct SCENE --colmap`` (the bundled default
model, fused with its own confidence threshold), then in ``SCENE/colmap``: ``colmap stereo_fusion
--input_type geometric`` (COLMAP's defaults) and ``colmap poisson_mesher`` (``--depth``, trim 5).  Scored
against ``gt/points.ply``: DTU-style accuracy and completeness (mean distances below 20 mm, no thinning)
and Tanks-and-Temples F-score at 1 and 2 mm, for this project's cloud (``fused.ply``), COLMAP's
(``colmap_fused.ply``) and points sampled on COLMAP's mesh.  A last row does the same from exact depth
maps (the analytic sphere-on-plane run of ``tests/conftest_fusion.py``, 8 views, 128x96 depth maps):
what each fusion makes of perfect input.  Writes ``DIR/colmap_workspace.json`` and prints a table.
Needs the ``colmap`` program (Debian's package) and the ``[mesh]`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
THRESHOLDS = (1.0, 2.0)


def m3vsnet(*args: str) -> None:
    print("+ m3vsnet " + " ".join(args), file=sys.stderr)
    subprocess.run([sys.executable, "-m", "m3vsnet", *args], check=True)


def colmap(*args: str) -> float:
    """Run a COLMAP command (offscreen); returns its seconds."""
    print("+ colmap " + " ".join(args), file=sys.stderr)
    started = time.perf_counter()
    subprocess.run(["colmap", *args], check=True, stdout=subprocess.DEVNULL,
                   env=dict(os.environ, QT_QPA_PLATFORM="offscreen"))
    return time.perf_counter() - started


def scores(points: np.ndarray, truth: np.ndarray) -> dict:
    from m3vsnet.fusion.metrics import dtu_metrics, tanks_metrics

    dtu = dtu_metrics(points, truth, spacing=0.0, max_dist=20.0)
    out = {"accuracy": dtu.accuracy, "completeness": dtu.completeness, "overall": dtu.overall, "points": len(points)}
    for threshold in THRESHOLDS:
        out[f"fscore@{threshold:g}"] = tanks_metrics(points, truth, threshold).fscore
    return out


def score_workspace(workspace: Path, truth: np.ndarray, depth: int) -> dict:
    """Ours, COLMAP's fusion of the workspace and COLMAP's Poisson mesh of that, against ``truth``."""
    from m3vsnet.fusion.mesh import read_mesh, sample_surface
    from m3vsnet.runtime.formats.ply import read_ply
    from m3vsnet.runtime.synthetic import POINT_SPACING

    fusion_seconds = colmap("stereo_fusion", "--workspace_path", str(workspace), "--input_type", "geometric",
                            "--output_path", str(workspace / "colmap_fused.ply"))
    mesh_seconds = colmap("poisson_mesher", "--input_path", str(workspace / "colmap_fused.ply"), "--output_path",
                          str(workspace / "meshed-poisson.ply"), "--PoissonMeshing.depth", str(depth),
                          "--PoissonMeshing.trim", "5")
    samples = sample_surface(read_mesh(workspace / "meshed-poisson.ply"), POINT_SPACING)
    return {"ours": scores(read_ply(workspace / "fused.ply").points, truth),
            "colmap_fusion": dict(scores(read_ply(workspace / "colmap_fused.ply").points, truth),
                                  seconds=round(fusion_seconds, 2)),
            "colmap_mesh": dict(scores(samples, truth), seconds=round(mesh_seconds, 2))}


def exact_row(out: Path, depth: int) -> dict:
    """The analytic run (exact depth maps), exported and fused both ways."""
    sys.path.insert(0, str(REPO / "tests"))
    from conftest_fusion import write_analytic_run

    from m3vsnet.fusion.colmap_workspace import export_workspace
    from m3vsnet.fusion.options import preset_options
    from m3vsnet.runtime.formats.ply import read_ply

    run_dir = out / "analytic"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    write_analytic_run(run_dir, num_views=8, depth_size=(128, 96))
    export_workspace(run_dir, run_dir / "colmap", preset_options("dtu", photometric=0.0), progress=False)
    return {"scene": "analytic sphere on a plane, exact depth", **score_workspace(run_dir / "colmap",
                                                                                 read_ply(run_dir / "gt" / "points.ply").points, depth)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    parser.add_argument("--size", default="320x256")
    parser.add_argument("--views", type=int, default=10, help="views per synthetic scene")
    parser.add_argument("--depth", type=int, default=9, help="COLMAP's Poisson octree depth")
    parser.add_argument("--out", type=Path, default=Path("colmap_workspace"))
    args = parser.parse_args()

    from m3vsnet.runtime.formats.ply import read_ply

    if shutil.which("colmap") is None:
        print("needs the colmap program (apt-get install colmap)", file=sys.stderr)
        return 2
    width, height = (int(v) for v in args.size.split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        scene = args.out / f"scene{seed}"
        if not (scene / "gt" / "scene.json").is_file():
            m3vsnet("synth", str(scene), "--seed", str(seed), "--width", str(width), "--height", str(height),
                    "--views", str(args.views))
        m3vsnet("reconstruct", str(scene), "--out", str(args.out / "runs"), "--colmap", "--quiet")
        kind = json.loads((scene / "gt" / "scene.json").read_text())["kind"]
        truth = read_ply(scene / "gt" / "points.ply").points
        rows.append({"scene": f"seed {seed} ({kind})", **score_workspace(args.out / "runs" / scene.name / "colmap",
                                                                        truth, args.depth)})
    rows.append(exact_row(args.out, args.depth))
    result = {"rows": rows, "size": args.size, "views": args.views, "poisson_depth": args.depth,
              "colmap": subprocess.run(["colmap", "-h"], capture_output=True, text=True,
                                       env=dict(os.environ, QT_QPA_PLATFORM="offscreen")).stdout.splitlines()[:2]}
    (args.out / "colmap_workspace.json").write_text(json.dumps(result, indent=1) + "\n")
    print("| scene | cloud | points | accuracy | completeness | overall | F@1 | F@2 |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        for name in ("ours", "colmap_fusion", "colmap_mesh"):
            s = row[name]
            print(f"| {row['scene']} | {name} | {s['points']} | {s['accuracy']:.3f} | {s['completeness']:.3f} | "
                  f"{s['overall']:.3f} | {s['fscore@1']:.3f} | {s['fscore@2']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
