"""Linear against inverse-depth sampling of the hypotheses on the real scenes, for the bundled model and the
plane sweep: the measurement behind ``auto``'s range-ratio rule (:data:`m3vsnet.runtime.geometry.cameras.
INVERSE_DEPTH_RATIO`).

* The DTU two-view sample (real, N=2, 640x512, range ratio 2.1) has ground-truth depth: share of pixels
  within 2 / 4 / 8 mm.
* The other real scenes have none; the proxy is the fusion's multi-view agreement: the share of each view's
  depth-map pixels that agree with at least ``--geo-views`` of its 10 best sources within DTU fusion's
  checks (1 px reprojection, 1 % relative depth, no confidence threshold).  Agreement measures consistency,
  not accuracy: maps wrong the same way in every view agree too.  Views are pooled by their own
  DEPTH_MAX / DEPTH_MIN, the quantity the rule reads.

Writes ``--out``/depth_sampling.json and prints the tables.

    nice -n 10 python bench/depth_sampling.py --out /tmp/depth_sampling --max-side 384 \\
        [--scenes strecha/entry_768 ...] [--views 12]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality_report as qr  # noqa: E402  (the DTU sample's scene and its depth scores)
from record import DATA  # noqa: E402  (the data sets' folder: $M3VSNET_DATA, docs/data.md)

DEFAULT_SCENES = ("dtu/scan37_640", "strecha/entry_768", "strecha/herzjesu_768", "llff/fern_1008",
                  "bk_building", "strecha/castle_768")
SAMPLINGS = ("linear", "inverse")
#: Range-ratio bins the views are pooled in (upper ends).
RATIO_BINS = (2.5, 3.0, 4.0, 6.0, float("inf"))


def log(message: str) -> None:
    print(f"[sampling] {message}", file=sys.stderr, flush=True)


def estimators(method: str, sampling: str, max_side: int | None, threads: int | None):
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator

    if method == "model":
        return DepthEstimator(None, threads, max_side=max_side, depth_sampling=sampling)
    return PlaneSweepEstimator(depth_num=192, max_side=max_side, depth_sampling=sampling)


def run(scene: Path, run_dir: Path, estimator, views: list[int] | None, num_views: int = 3) -> None:
    from m3vsnet.runtime.engine.driver import InferOptions, infer_scene

    infer_scene(scene, run_dir, InferOptions(num_views=num_views, views=views, resume=True, progress=False),
                estimator=estimator)


def agreement(run_dir: Path, geo_views: int) -> dict[int, int]:
    """Per view: how many of its depth-map pixels pass DTU fusion's geometric checks against
    ``geo_views`` sources (no confidence threshold)."""
    from m3vsnet.fusion.fuse import fuse_run
    from m3vsnet.fusion.options import preset_options

    options = preset_options("dtu", photometric=0.0, geo_views=geo_views, normals=False)
    cloud = fuse_run(run_dir, options, progress=False, allow_empty=True)
    return {int(view): stats["kept"] for view, stats in cloud.stats["per_view"].items()}


def pixels_of(run_dir: Path, view: int) -> int:
    from m3vsnet.runtime.formats.pfm import read_pfm

    return int(read_pfm(run_dir / "depth" / f"{view:08d}.pfm").size)


def scene_rows(scene: Path, out: Path, args) -> list[dict]:
    """One row per (view, method): its range ratio and the agreeing share under each sampling."""
    from m3vsnet.runtime.layouts.scenes import read_scene

    cams = {view_id: view.cam for view_id, view in read_scene(scene).views.items()}
    ids = sorted(cams)
    views = ids if not args.views or len(ids) <= args.views else \
        sorted({ids[i] for i in np.linspace(0, len(ids) - 1, args.views).round().astype(int)})
    rows = []
    for method in args.methods:
        kept = {}
        for sampling in SAMPLINGS:
            run_dir = out / "runs" / scene.name / f"{method}_{sampling}"
            started = time.perf_counter()
            # the views scored and every source their fusion checks: all views of the scene
            run(scene, run_dir, estimators(method, sampling, args.max_side, args.threads), None)
            kept[sampling] = agreement(run_dir, args.geo_views)
            log(f"{scene.name} {method} {sampling}: {time.perf_counter() - started:.0f} s")
        for view in views:
            pixels = pixels_of(out / "runs" / scene.name / f"{method}_linear", view)
            cam = cams[view]
            rows.append({"scene": scene.name, "view": view, "method": method,
                         "ratio": round(cam.resolved_depth_max() / float(cam.depth_min), 3),
                         **{sampling: kept[sampling].get(view, 0) / pixels for sampling in SAMPLINGS}})
    return rows


def dtu_sample(out: Path, args) -> dict:
    """Share within 2 / 4 / 8 mm on the DTU two-view sample, per method and sampling."""
    scene, truths = qr.dtu_two_view_scene(qr.DEFAULT_DTU_SAMPLE, out / "scenes" / "dtu_two_view")
    result = {}
    for method in args.methods:
        for sampling in SAMPLINGS:
            run_dir = out / "runs" / "dtu_two_view" / f"{method}_{sampling}"
            run(scene, run_dir, estimators(method, sampling, None, args.threads), None, num_views=2)
            result[f"{method}_{sampling}"] = qr.summarise_depth(qr.depth_scores(run_dir, truths))["within_percent"]
    return result


def pooled(rows: list[dict]) -> list[dict]:
    """Mean agreeing share per (method, range-ratio bin) under each sampling, and how many views."""
    table = []
    for method in sorted({row["method"] for row in rows}):
        low = 0.0
        for high in RATIO_BINS:
            found = [row for row in rows if row["method"] == method and low < row["ratio"] <= high]
            if found:
                entry = {"method": method, "ratio_from": low, "ratio_to": high, "views": len(found),
                         **{s: round(100 * float(np.mean([row[s] for row in found])), 2) for s in SAMPLINGS}}
                entry["inverse_wins"] = sum(row["inverse"] > row["linear"] for row in found)
                table.append(entry)
            low = high
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=list(DEFAULT_SCENES),
                        help="scenes under $M3VSNET_DATA (docs/data.md; default: the real scenes)")
    parser.add_argument("--methods", nargs="+", choices=("model", "planesweep"), default=["model", "planesweep"])
    parser.add_argument("--max-side", type=int, default=384, help="longer image side of the runs (default 384)")
    parser.add_argument("--views", type=int, default=0, help="score this many views per scene, spread (0: all)")
    parser.add_argument("--geo-views", type=int, default=2, help="sources a pixel must agree with (default 2)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH
    from m3vsnet.runtime.hashing import file_sha256
    from m3vsnet.runtime.geometry.cameras import INVERSE_DEPTH_RATIO

    args.out.mkdir(parents=True, exist_ok=True)
    report = {"command": "python bench/depth_sampling.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "model_sha256": file_sha256(DEFAULT_MODEL_PATH), "max_side": args.max_side,
              "geo_views": args.geo_views, "rule_ratio": INVERSE_DEPTH_RATIO,
              "dtu_two_view_within_percent": dtu_sample(args.out, args), "views": []}
    log(f"DTU two-view: {report['dtu_two_view_within_percent']}")
    for name in args.scenes:
        report["views"] += scene_rows(DATA / name, args.out, args)
        report["by_ratio"] = pooled(report["views"])
        (args.out / "depth_sampling.json").write_text(json.dumps(report, indent=1) + "\n")
    for key, value in report["dtu_two_view_within_percent"].items():
        print(f"DTU two-view {key:22s} within 2/4/8 mm " + " / ".join(f"{value[k]:.1f}" for k in ("2", "4", "8")))
    print(f"{'method':11s} {'DEPTH_MAX/MIN':>14s} {'views':>5s} {'linear %':>9s} {'inverse %':>9s} {'inverse wins':>12s}")
    for entry in report["by_ratio"]:
        span = f"{entry['ratio_from']:g}-{entry['ratio_to']:g}"
        print(f"{entry['method']:11s} {span:>14s} {entry['views']:5d} {entry['linear']:9.2f} {entry['inverse']:9.2f} "
              f"{entry['inverse_wins']:12d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
