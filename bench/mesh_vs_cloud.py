"""Mesh against cloud on synthetic scenes with exact ground truth: the same accuracy / completeness /
F-score for the fused cloud and for its screened Poisson mesh (points sampled on the surface as densely
as the ground truth's), plus the README's pictures (a mesh, a screenshot of the report).

    python bench/mesh_vs_cloud.py --seeds 1000 1001 1002 1003 1004 --size 320x256 --out DIR

Each scene: ``m3vsnet synth`` (10 views), ``m3vsnet reconstruct SCENE --photometric 0 --mesh``
(the bundled default model; fusion by geometric consistency alone, as in the quality report), then both reconstructions against
``gt/points.ply``: DTU-style accuracy and completeness (mean distances below 20 mm, no thinning) and
Tanks-and-Temples precision / recall / F-score at 1 and 2 mm.  Writes ``DIR/mesh_vs_cloud.json`` and
prints a Markdown table; with ``--pictures SEED``, ``bench/results/mesh.png`` and
``bench/results/report.png`` (``--report-run RUN``: that run's report instead, e.g. the demo's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
THRESHOLDS = (1.0, 2.0)


def run(*args: str) -> None:
    print("+ m3vsnet " + " ".join(args), file=sys.stderr)
    subprocess.run([sys.executable, "-m", "m3vsnet", *args], check=True)


def scores(points: np.ndarray, truth: np.ndarray) -> dict:
    from m3vsnet.fusion.metrics import dtu_metrics, tanks_metrics

    dtu = dtu_metrics(points, truth, spacing=0.0, max_dist=20.0)
    out = {"accuracy": dtu.accuracy, "completeness": dtu.completeness, "overall": dtu.overall, "points": len(points)}
    for threshold in THRESHOLDS:
        tanks = tanks_metrics(points, truth, threshold)
        out[f"precision@{threshold:g}"], out[f"recall@{threshold:g}"] = tanks.precision, tanks.recall
        out[f"fscore@{threshold:g}"] = tanks.fscore
    return out


def pictures(run_dir: Path, scene: Path, results: Path, report_run: Path) -> None:
    """``mesh.png``: the fused cloud, the mesh shaded and the mesh in its colours, from the first view;
    ``report.png``: the top of ``report_run``'s report in headless Chromium."""
    import cv2

    sys.path.insert(0, str(REPO / "tests"))
    from browser import find_browser, screenshot

    from m3vsnet.fusion.mesh import read_mesh
    from m3vsnet.fusion.render import render_mesh, render_points
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.formats.ply import read_ply

    cam = read_cam(scene / "cams" / "00000000_cam.txt")
    height, width = read_image(scene / "images" / "00000000.png").shape[:2]
    size = (width, height)
    cloud = read_ply(run_dir / "points.ply")
    mesh = read_mesh(run_dir / "mesh.ply")
    panels = [render_points(cloud.points, cloud.colors, cam, size, radius=1), render_mesh(mesh, cam, size),
              render_mesh(mesh, cam, size, colors=True)]
    strip = np.concatenate([np.pad(p, ((0, 0), (0, 4), (0, 0)), constant_values=255) for p in panels], axis=1)
    strip = cv2.resize(strip, (strip.shape[1] * 3 // 4, strip.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(results / "mesh.png"), strip[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if find_browser() is None:
        print("no Chromium: report.png not made", file=sys.stderr)
        return
    shot = screenshot(report_run / "report.html", results / "report_full.png", "show=mesh,cloud", size=(1200, 800))
    picture = cv2.imread(str(shot))
    picture = cv2.resize(picture, (900, 600), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(results / "report.png"), picture, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    shot.unlink()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    parser.add_argument("--size", default="320x256")
    parser.add_argument("--views", type=int, default=10, help="views per synthetic scene")
    parser.add_argument("--depth", type=int, default=9, help="Poisson octree depth")
    parser.add_argument("--out", type=Path, default=Path("mesh_vs_cloud"))
    parser.add_argument("--pictures", type=int, metavar="SEED", help="make the README's mesh picture from this seed")
    parser.add_argument("--report-run", type=Path, help="the run whose report.html is screenshot for the README "
                        "(default: the --pictures seed's)")
    args = parser.parse_args()
    from m3vsnet.fusion.mesh import read_mesh, sample_surface
    from m3vsnet.runtime.formats.ply import read_ply
    from m3vsnet.runtime.synthetic import POINT_SPACING

    width, height = (int(x) for x in args.size.split("x"))
    rows = []
    for seed in args.seeds:
        scene = args.out / "scenes" / f"seed{seed}"
        if not (scene / "gt" / "scene.json").is_file():
            run("synth", str(scene), "--seed", str(seed), "--size", f"{width}x{height}",
                "--rendered-views", str(args.views))
        started = time.perf_counter()
        run("reconstruct", str(scene), "--out", str(args.out / "runs"), "--photometric", "0", "--mesh",
            "--mesh-depth", str(args.depth), "--quiet", "--resume")
        run_dir = args.out / "runs" / scene.name
        report = json.loads((run_dir / "report.json").read_text())
        truth = read_ply(scene / "gt" / "points.ply").points
        kind = json.loads((scene / "gt" / "scene.json").read_text())["kind"]
        samples = sample_surface(read_mesh(run_dir / "mesh.ply"), POINT_SPACING)
        row = {"seed": seed, "kind": kind, "cloud": scores(read_ply(run_dir / "points.ply").points, truth),
               "mesh": scores(samples, truth), "triangles": report["mesh"]["triangles"],
               "mesh_seconds": report["seconds"]["mesh"], "seconds": time.perf_counter() - started}
        rows.append(row)
        print(f"seed {seed} ({kind}): cloud overall {row['cloud']['overall']:.3f}, mesh {row['mesh']['overall']:.3f}",
              file=sys.stderr)
    means = {what: {key: float(np.mean([r[what][key] for r in rows])) for key in rows[0][what]}
             for what in ("cloud", "mesh")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mesh_vs_cloud.json").write_text(json.dumps({"rows": rows, "mean": means, "size": args.size,
                                                             "views": args.views, "depth": args.depth}, indent=1))
    print("| scene | reconstruction | accuracy / completeness / overall (mm) | F-score at 1 / 2 mm (%) |")
    print("|---|---|---|---|")
    for label, entry in [(f"{r['seed']} {r['kind']}", r) for r in rows] + [("mean", means)]:
        for what in ("cloud", "mesh"):
            s = entry[what]
            print(f"| {label} | {what} | {s['accuracy']:.2f} / {s['completeness']:.2f} / {s['overall']:.2f} | "
                  f"{100 * s['fscore@1']:.1f} / {100 * s['fscore@2']:.1f} |")
    if args.pictures is not None:
        results = REPO / "bench" / "results"
        run_dir = args.out / "runs" / f"seed{args.pictures}"
        pictures(run_dir, args.out / "scenes" / f"seed{args.pictures}", results, args.report_run or run_dir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
