"""The fusion confidence threshold of a model, measured on held-out synthetic scenes.

An unsupervised model's probability volumes are flatter than a supervised MVSNet's, so DTU's 0.8 keeps
a small share of its pixels.  This script runs the model on held-out seeds (never used in training),
fuses each run at a grid of confidence thresholds (DTU's geometric checks: 1 px, 0.01, 3 views) and
scores each cloud against the exact ground truth the DTU way (accuracy, completeness, overall; mm).
The chosen threshold is the one with the best mean overall distance; ``--write`` stores it in the
model's metadata, where ``m3vsnet fuse`` / ``reconstruct`` take it as their default.

    python bench/calibrate_confidence.py --model M.onnx [--seeds 1000 1001 1002 1003 1004] \\
        [--size 320x256] [--out DIR] [--write]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality_report as qr  # noqa: E402  (the same held-out scenes and inference driver)

THRESHOLDS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


def sweep(run_dir: Path, gt_points: np.ndarray, thresholds, max_dist: float) -> list[dict]:
    """Fuse one run at every threshold: kept share of each view's pixels and the cloud's DTU metrics."""
    from m3vsnet.fusion.fuse import fuse_views
    from m3vsnet.fusion.loading import load_run
    from m3vsnet.fusion.options import preset_options
    from m3vsnet.fusion.metrics import dtu_metrics

    rows = []
    for threshold in thresholds:
        options = preset_options("dtu", photometric=threshold, normals=False).validate()
        views, pairs = load_run(run_dir, options)
        cloud = fuse_views(views, pairs, options, False)
        kept = [v["kept"] / views[view_id].depth.size for view_id, v in cloud.stats["per_view"].items()]
        metrics = (dtu_metrics(cloud.points, gt_points, spacing=0.0, max_dist=max_dist).as_dict() if len(cloud)
                   else {"accuracy": float("nan"), "completeness": float("nan"), "overall": float("nan")})
        rows.append({"threshold": threshold, "points": len(cloud), "kept_mean": float(np.mean(kept)),
                     "kept_min": float(np.min(kept)), **{k: metrics[k] for k in ("accuracy", "completeness", "overall")}})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    parser.add_argument("--size", type=qr.parse_size, default=(320, 256))
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--max-dist", type=float, default=20.0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", type=Path, default=Path("calibration"))
    parser.add_argument("--write", action="store_true", help="store the chosen threshold in the model's metadata")
    args = parser.parse_args(argv)
    if set(args.seeds) & set(qr.TRAINING_SEEDS):
        parser.error(f"seeds {sorted(set(args.seeds) & set(qr.TRAINING_SEEDS))} were used in training")

    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.formats.ply import read_ply

    estimator = DepthEstimator(args.model, args.threads)
    per_seed = {}
    for seed in args.seeds:
        scene = qr.synthetic_scene(args.out / "scenes", seed, args.size, 10)
        run_dir = args.out / "runs" / f"seed{seed}"
        qr.log(f"seed {seed}: inference")
        qr.run_method(estimator, scene, run_dir, args.views)
        per_seed[seed] = sweep(run_dir, read_ply(scene / "gt" / "points.ply").points, THRESHOLDS, args.max_dist)

    table = []
    for index, threshold in enumerate(THRESHOLDS):
        rows = [per_seed[seed][index] for seed in args.seeds]
        table.append({"threshold": threshold, **{key: float(np.nanmean([r[key] for r in rows]))
                                                 for key in ("kept_mean", "accuracy", "completeness", "overall")},
                      "kept_min": float(min(r["kept_min"] for r in rows))})
    best = min(table, key=lambda row: row["overall"] if np.isfinite(row["overall"]) else np.inf)
    lines = ["| threshold | kept per view, mean / min (%) | accuracy / completeness / overall (mm) |", "|---|---|---|"]
    for row in table:
        mark = " **(chosen)**" if row is best else ""
        lines.append(f"| {row['threshold']:g}{mark} | {100 * row['kept_mean']:.1f} / {100 * row['kept_min']:.1f} | "
                     f"{row['accuracy']:.2f} / {row['completeness']:.2f} / {row['overall']:.2f} |")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "calibration.json").write_text(json.dumps({"model": str(args.model), "seeds": args.seeds,
                                                           "size": list(args.size), "table": table,
                                                           "per_seed": per_seed, "chosen": best["threshold"]},
                                                          indent=1) + "\n")
    (args.out / "calibration.md").write_text(text + "\n")
    if args.write:
        from m3vsnet.export.onnx_export import set_confidence_threshold

        set_confidence_threshold(args.model, best["threshold"])
        qr.log(f"stored confidence_threshold={best['threshold']:g} in {args.model}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
