"""Self-supervised adaptation measured: depth before and after ``m3vsnet adapt``, against the
plane-sweep baseline, and the minutes it took.

* ``dtu``: the real DTU two-view sample (N=2, 640x512, D=192): adapt on its two views (no ground truth
  is used), infer, score against its ground-truth depth (share within 2 / 4 / 8 mm).
* ``synthetic``: held-out synthetic seeds (never used in training) at ``--size``: adapt on each scene's
  views, infer (N=3), score against the exact ``gt/depth_4``.
* ``scan65``: DTU scan65 (49 views, no ground truth): the loss on the scene's windows before and after,
  and the share of each view's object mask covered by the fused cloud (DTU fusion with the model's
  threshold), before and after a ``--scan65-minutes`` adaptation.

    python bench/adapt_report.py --datasets dtu synthetic scan65 [--steps 400] [--out DIR] \
        [--pseudo-rounds R --pseudo-method both] [--also-last]

The adapted model is the one ``adapt`` exports (the lowest scene loss); ``--also-last`` scores the last
step's weights too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality_report as qr  # noqa: E402  (the same scenes, inference driver and depth scores)
from record import DATA  # noqa: E402  (the data sets' folder: $M3VSNET_DATA, docs/data.md)

DEFAULT_SCAN65 = DATA / "dtu" / "scan65_640"


def score(run_dir: Path, truths: dict[int, Path]) -> dict:
    return qr.summarise_depth(qr.depth_scores(run_dir, truths))


def within(summary: dict) -> str:
    return " / ".join(f"{summary['within_percent'][k]:.1f}" for k in ("2", "4", "8"))


def mask_coverage(run_dir: Path, scene: Path, cloud_points: np.ndarray) -> float:
    """Mean share of each view's object-mask pixels (at the depth map's resolution) hit by a fused point."""
    import cv2

    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.formats.pfm import read_pfm

    shares = []
    for cam_path in sorted((run_dir / "cams").glob("*_cam.txt")):
        view = int(cam_path.name[:8])
        mask_path = scene / "masks" / f"{view:08d}.png"
        if not mask_path.is_file():
            continue
        cam = read_cam(cam_path)
        depth_h, depth_w = read_pfm(run_dir / "depth" / f"{view:08d}.pfm").shape
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        mask = cv2.resize(mask, (depth_w, depth_h), interpolation=cv2.INTER_NEAREST) > 127
        cam_points = cloud_points @ cam.rotation.T + cam.translation
        front = cam_points[:, 2] > 0
        pix = cam_points[front] @ cam.intrinsic.T
        u = np.round(pix[:, 0] / pix[:, 2]).astype(int)
        v = np.round(pix[:, 1] / pix[:, 2]).astype(int)
        inside = (u >= 0) & (u < depth_w) & (v >= 0) & (v < depth_h)
        hit = np.zeros((depth_h, depth_w), bool)
        hit[v[inside], u[inside]] = True
        if mask.any():
            shares.append(float((hit & mask).sum() / mask.sum()))
    return float(np.mean(shares)) if shares else float("nan")


def adapt_scene(scene: Path, out: Path, steps: int, minutes: float, num_views: int, size,
                bf16: bool = False, **options) -> tuple[Path, dict]:
    """Adapt (``options``: more of :func:`m3vsnet.adaptation.adapt`'s, e.g. ``pseudo_rounds``); the exported
    model (the lowest scene loss) and the adaptation's record."""
    from m3vsnet.adaptation import adapt

    result = adapt(scene, out / "adapted.onnx", steps=steps, minutes=minutes, num_views=num_views, size=size,
                   resume=True, bf16=bf16, progress=False, **options)
    return result.model, result.as_dict()


def export_last(work: Path, depth_num: int) -> Path:
    """The adaptation's last checkpoint exported too (TorchScript, verified), to score it beside the best."""
    from m3vsnet.export.onnx_export import export_checkpoint

    out = work / "last.onnx"
    if not out.is_file():
        export_checkpoint(work / "adapted.adapt" / "last.pt", out, depth_num, exporter="torchscript")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", nargs="+", choices=("dtu", "synthetic", "scan65"), default=["dtu"])
    parser.add_argument("--model", type=Path, default=None, help="the model before adaptation (default: bundled D=192)")
    parser.add_argument("--steps", type=int, default=400, help="adaptation steps (dtu, synthetic)")
    parser.add_argument("--window", type=qr.parse_size, default=(160, 128), help="adaptation window WxH")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 1002])
    parser.add_argument("--size", type=qr.parse_size, default=(640, 512), help="synthetic scenes' size")
    parser.add_argument("--scan65", type=Path, default=DEFAULT_SCAN65)
    parser.add_argument("--scan65-minutes", type=float, default=10.0)
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast while adapting")
    parser.add_argument("--pseudo-rounds", type=int, default=0, help="adapt's --pseudo-rounds (default 0)")
    parser.add_argument("--pseudo-method", default="model", help="adapt's --pseudo-method (default model)")
    parser.add_argument("--also-last", action="store_true",
                        help="also score the last step's weights (the export is the lowest scene loss's)")
    parser.add_argument("--out", type=Path, default=Path("adapt_report"))
    args = parser.parse_args(argv)
    bf16 = args.bf16

    from m3vsnet.fusion.fuse import fuse_and_write
    from m3vsnet.fusion.options import preset_options
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH
    from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator

    model_path = args.model or DEFAULT_MODEL_PATH
    bundled = DepthEstimator(model_path)
    depth_num = bundled.info.depth_num
    baseline = PlaneSweepEstimator(depth_num=depth_num, window=5)
    report: dict = {"model": str(model_path), "steps": args.steps, "window": list(args.window),
                    "pseudo_rounds": args.pseudo_rounds, "pseudo_method": args.pseudo_method, "datasets": {}}
    path = args.out / "adapt_report.json"
    args.out.mkdir(parents=True, exist_ok=True)

    def save():
        path.write_text(json.dumps(report, indent=1, default=float) + "\n")

    def compare(name: str, scene: Path, truths: dict, num_views: int, depth_line: str = "auto") -> None:
        rows = {}
        for label, estimator in (("plane sweep", baseline), ("bundled", bundled)):
            run = args.out / "runs" / name / label.replace(" ", "_")
            qr.run_method(estimator, scene, run, num_views, depth_line)
            rows[label] = score(run, truths)
        started = time.perf_counter()
        adapted, record = adapt_scene(scene, args.out / "adapt" / name, args.steps, 0.0, num_views, args.window, bf16,
                                      exporter="torchscript", pseudo_rounds=args.pseudo_rounds,
                                      pseudo_method=args.pseudo_method)
        run = args.out / "runs" / name / "adapted"
        qr.run_method(DepthEstimator(adapted), scene, run, num_views, depth_line)
        rows["adapted"] = score(run, truths)
        if args.also_last and record["best_step"] != record["steps"]:
            run = args.out / "runs" / name / "adapted_last"
            last = export_last(args.out / "adapt" / name, depth_num)
            qr.run_method(DepthEstimator(last), scene, run, num_views, depth_line)
            rows["adapted, last step"] = score(run, truths)
        report["datasets"][name] = {"rows": rows, "adaptation": record,
                                    "wall_minutes": round((time.perf_counter() - started) / 60, 2)}
        qr.log(f"{name}: " + "; ".join(f"{k} {within(v)}" for k, v in rows.items())
               + f"; adapted {record['steps']} steps in {record['minutes']:.1f} min")
        save()

    if "dtu" in args.datasets:
        scene, truths = qr.dtu_two_view_scene(qr.DEFAULT_DTU_SAMPLE, args.out / "scenes" / "dtu_train_sample_2view")
        compare("dtu_two_view", scene, truths, 2, depth_line="interval")
    if "synthetic" in args.datasets:
        for seed in args.seeds:
            scene = qr.synthetic_scene(args.out / "scenes", seed, args.size, 10)
            truths = {int(p.stem): p for p in sorted((scene / "gt" / "depth_4").glob("[0-9]*.pfm"))}
            compare(f"synthetic_{seed}", scene, truths, 3)
    if "scan65" in args.datasets and args.scan65.is_dir():
        from m3vsnet.runtime.runs.records import model_confidence_threshold

        block = {}
        adapted, record = adapt_scene(args.scan65, args.out / "adapt" / "scan65", 0, args.scan65_minutes, 3,
                                      args.window, bf16)
        for label, estimator in (("bundled", bundled), ("adapted", DepthEstimator(adapted))):
            run = args.out / "runs" / "scan65" / label
            qr.run_method(estimator, args.scan65, run, 3)
            options = preset_options("dtu", photometric=model_confidence_threshold(run))
            cloud, _ = fuse_and_write(run, options, preview=False, progress=False)
            block[label] = {"points": len(cloud), "mask_coverage": mask_coverage(run, args.scan65, cloud.points)}
        block["adaptation"] = record
        report["datasets"]["scan65"] = block
        qr.log(f"scan65: {block}")
        save()
    save()
    print(json.dumps(report["datasets"], indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
