"""The quality report: the learned model against the classical plane-sweep baseline on scenes
never used in training, through the same inference driver, the same fusion and the same metrics.

* Synthetic scenes of held-out seeds (training used seeds 0..39; default 1000 1001 1002): depth maps
  against the exact ``gt/depth_4`` (share of pixels within 2 / 4 / 8 mm over all pixels with ground
  truth, a missing prediction counting as a miss; mean absolute error over predicted pixels), then
  fusion (preset ``dtu``) and the point cloud against ``gt/points.ply`` the DTU way (accuracy,
  completeness, overall; mm, distances above ``--max-dist`` ignored).
* The real DTU two-view sample (``$M3VSNET_DATA/dtu/train_sample_2view``, N=2, depth
  425..902.5 mm over the model's D, 640x512 input, 160x128 depth maps) against its ground-truth depth: share within
  2 / 4 / 8 mm, next to the paper's 60.3 / 76.9 / 85.7 (the paper's model was trained on all of DTU on
  GPUs; ours on a CPU at small scale).

Writes into ``--out``: ``quality_report.md`` (the table), ``quality_report.json`` (every number),
``depth_maps.png`` (image | ground truth | baseline | model for one held-out view and one DTU view),
the scenes and the run folders (``runs/{baseline,model}/...``, each with its fused ``points.ply``).

    OMP_NUM_THREADS=2 python bench/quality_report.py --model M.onnx [--seeds 1000 1001 1002] \\
        [--size 320x256] [--views 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from record import DATA  # the data sets' folder: $M3VSNET_DATA (docs/data.md)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DTU_SAMPLE = DATA / "dtu" / "train_sample_2view"
#: Seeds the default model was trained on (held-out seeds must lie outside).
TRAINING_SEEDS = range(0, 40)
#: The paper's share of pixels within 2 / 4 / 8 mm on the DTU two-view sample's kind of data (Table 4).
PAPER_DTU_WITHIN = {"2": 60.3, "4": 76.9, "8": 85.7}
THRESHOLDS = (2.0, 4.0, 8.0)
METHODS = ("baseline", "model")
METHOD_LABELS = {"baseline": "plane sweep (NCC, WTA)", "model": "M3VSNet (ours)"}


def log(message: str) -> None:
    print(f"[quality] {message}", file=sys.stderr, flush=True)


def parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size expects WIDTHxHEIGHT, not {text!r}") from None
    if width % 32 or height % 32 or width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"--size must be positive multiples of 32 (no crop, so that gt/depth_4 "
                                         f"stays on the depth maps' grid), not {text}")
    return width, height


# --- scenes ---------------------------------------------------------------------------------------
def synthetic_scene(root: Path, seed: int, size: tuple[int, int], num_views: int) -> Path:
    """The held-out synthetic scene of ``seed`` (reused when already written with the same parameters)."""
    from m3vsnet.runtime.synthetic import SCENE_VERSION, make_synthetic_scene

    out = root / f"synthetic_{seed}_{size[0]}x{size[1]}_{num_views}v"
    info_path = out / "gt" / "scene.json"
    if info_path.is_file():
        info = json.loads(info_path.read_text())
        wanted = (seed, *size, num_views, SCENE_VERSION)
        if (info.get("seed"), info.get("width"), info.get("height"), info.get("num_views"), info.get("version")) == wanted:
            return out
    log(f"rendering synthetic scene seed {seed} ({size[0]}x{size[1]}, {num_views} views)")
    return make_synthetic_scene(out, seed, None, size[0], size[1], num_views)


def dtu_two_view_scene(sample: Path, out: Path) -> tuple[Path, dict[int, Path]]:
    """An MVSNet-layout scene of the DTU two-view sample: its 640x512 images, its cameras with the
    intrinsics brought from the 160x128 depth maps to the images (first two rows times 4), the
    2-number depth line ``425 2.5`` kept (any D spans 425..902.5 mm: ``Camera.resolved_depth_max``);
    pair.txt 0 <-> 1.  Returns the scene and the GT depth per view."""
    from m3vsnet.runtime.formats.camfile import read_cam, write_cam
    from m3vsnet.runtime.formats.pairfile import write_pairs
    from m3vsnet.runtime.geometry.cameras import scale_camera

    names = {0: ("rect_001_0_r5000.png", "00000000_cam.txt", "depth_map_0000.pfm"),
             1: ("rect_002_0_r5000.png", "00000001_cam.txt", "depth_map_0001.pfm")}
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "cams").mkdir(parents=True, exist_ok=True)
    for view, (image, cam, _) in names.items():
        shutil.copyfile(sample / image, out / "images" / f"{view:08d}.png")
        camera = scale_camera(read_cam(sample / cam), 4.0)
        write_cam(out / "cams" / f"{view:08d}_cam.txt", camera)
    write_pairs(out / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    return out, {view: sample / depth for view, (_, _, depth) in names.items()}


# --- runs and metrics -----------------------------------------------------------------------------
def make_estimators(model_path: Path, depth_num: int | None, threads: int | None, window: int):
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator

    model = DepthEstimator(model_path, threads)
    depth_num = depth_num or model.info.depth_num
    return {"baseline": PlaneSweepEstimator(depth_num=depth_num, window=window), "model": model}, depth_num


def run_method(estimator, scene: Path, run_dir: Path, num_views: int, depth_line: str = "auto") -> dict:
    from m3vsnet.runtime.engine.driver import InferOptions, infer_scene

    summary = infer_scene(scene, run_dir, InferOptions(num_views=num_views, depth_line=depth_line), estimator=estimator)
    return summary.as_dict()


def depth_scores(run_dir: Path, truths: dict[int, Path]):
    """Pooled depth counts of a run's depth maps against ground-truth depth files (same grid)."""
    from m3vsnet.fusion.metrics import depth_map_counts
    from m3vsnet.runtime.formats.pfm import read_pfm

    counts = []
    for view, truth_path in truths.items():
        depth_path = run_dir / "depth" / f"{view:08d}.pfm"
        if depth_path.is_file():
            counts.append(depth_map_counts(read_pfm(depth_path), read_pfm(truth_path), THRESHOLDS))
    return counts


def summarise_depth(counts) -> dict:
    from m3vsnet.fusion.metrics import pool_depth_counts

    summary = pool_depth_counts(counts).summary()
    summary["within_percent"] = {k: 100.0 * v for k, v in summary["within"].items()}
    return summary


def fuse_and_score(run_dir: Path, gt_points: np.ndarray, preset: str, spacing: float, max_dist: float,
                   photometric: float | None = None) -> dict:
    from m3vsnet.fusion.fuse import fuse_and_write
    from m3vsnet.fusion.options import preset_options
    from m3vsnet.fusion.metrics import dtu_metrics

    cloud, stats = fuse_and_write(run_dir, preset_options(preset, photometric=photometric), comment=run_dir.name)
    if len(cloud) == 0:
        return {"points": 0, "accuracy": float("nan"), "completeness": float("nan"), "overall": float("nan")}
    metrics = dtu_metrics(cloud.points, gt_points, spacing=spacing, max_dist=max_dist).as_dict()
    return dict(metrics, points=len(cloud), ply=stats["ply"])


# --- figure ---------------------------------------------------------------------------------------
def labelled(panel: np.ndarray, label: str) -> np.ndarray:
    """``panel`` (RGB) with ``label`` written in its top-left corner (white on a dark band)."""
    panel = panel.copy()
    scale = max(panel.shape[1] / 640, 0.4)
    thickness = 1 if scale < 0.8 else 2
    (width, height), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(panel, (0, 0), (width + 8, height + base + 8), (0, 0, 0), -1)
    cv2.putText(panel, label, (4, height + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return panel


def figure_row(image: np.ndarray, truth: np.ndarray, depths: dict[str, np.ndarray], title: str,
               panel_width: int) -> np.ndarray:
    """One row: image | ground truth | baseline | model, each ``panel_width`` wide, depth coloured over
    the ground truth's range (same colours for all three)."""
    from m3vsnet.runtime.formats.runfolder import colour_depth

    valid = truth[np.isfinite(truth) & (truth > 0)]
    near, far = (float(valid.min()), float(valid.max())) if valid.size else (425.0, 935.0)
    height = round(panel_width * truth.shape[0] / truth.shape[1])

    def fit(picture: np.ndarray, nearest: bool) -> np.ndarray:
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
        return cv2.resize(picture, (panel_width, height), interpolation=interp)

    panels = [labelled(fit(image, False), f"{title}: image"),
              labelled(fit(colour_depth(truth, near, far), True), "ground truth")]
    for method in METHODS:
        panels.append(labelled(fit(colour_depth(depths[method], near, far), True), METHOD_LABELS[method]))
    return cv2.hconcat([np.ascontiguousarray(p) for p in panels])


def write_figure(path: Path, rows: list[np.ndarray]) -> None:
    from m3vsnet.runtime.formats.images import write_image

    write_image(path, cv2.vconcat(rows))


# --- table ----------------------------------------------------------------------------------------
def fmt(value: float, digits: int = 1) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def markdown_table(report: dict) -> str:
    lines = ["| data | method | within 2 / 4 / 8 (%) | mean abs err | coverage (%) | accuracy | completeness | "
             "overall | points |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, block in report["datasets"].items():
        for method in METHODS:
            depth = block[method]["depth"]
            within = " / ".join(fmt(depth["within_percent"][f"{t:g}"]) for t in THRESHOLDS)
            cloud = block[method].get("cloud")
            cells = ([fmt(cloud["accuracy"], 2), fmt(cloud["completeness"], 2), fmt(cloud["overall"], 2),
                      str(cloud["points"])] if cloud else ["-", "-", "-", "-"])
            lines.append(f"| {name} | {METHOD_LABELS[method]} | {within} | {fmt(depth['mean_abs_error'], 2)} | "
                         f"{fmt(100 * depth['coverage'])} | " + " | ".join(cells) + " |")
        if "paper_within_percent" in block:
            paper = block["paper_within_percent"]
            lines.append(f"| {name} | paper (M3VSNet, trained on all of DTU on GPUs) | "
                         f"{paper['2']} / {paper['4']} / {paper['8']} | - | - | - | - | - | - |")
        margin = block["model_minus_baseline"]
        lines.append(f"| {name} | model - baseline | " + " / ".join(f"{margin['within_percent'][f'{t:g}']:+.1f}"
                                                                  for t in THRESHOLDS)
                     + f" | {margin['mean_abs_error']:+.2f} | - | "
                     + (" | ".join(f"{margin[k]:+.2f}" for k in ("accuracy", "completeness", "overall"))
                        if "overall" in margin else "- | - | -") + " | - |")
    return "\n".join(lines)


def margins(block: dict) -> dict:
    """Model minus baseline: positive shares and negative errors / distances mean the model is better."""
    model, base = block["model"], block["baseline"]
    out = {"within_percent": {k: model["depth"]["within_percent"][k] - base["depth"]["within_percent"][k]
                              for k in model["depth"]["within_percent"]},
           "mean_abs_error": model["depth"]["mean_abs_error"] - base["depth"]["mean_abs_error"]}
    if "cloud" in model and "cloud" in base:
        for key in ("accuracy", "completeness", "overall"):
            out[key] = model["cloud"][key] - base["cloud"][key]
    return out


# --- main -----------------------------------------------------------------------------------------
def synthetic_block(args, estimators: dict, figure_rows: list, panel_width: int) -> dict:
    """Depth and cloud scores of each method on the held-out synthetic scenes (and the figure's first row)."""
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.formats.pfm import read_pfm
    from m3vsnet.runtime.formats.ply import read_ply

    counts = {m: [] for m in METHODS}
    clouds = {m: [] for m in METHODS}
    per_scene = {}
    for seed in args.seeds:
        scene = synthetic_scene(args.out / "scenes", seed, args.size, args.scene_views)
        truths = {int(p.stem): p for p in sorted((scene / "gt" / "depth_4").glob("[0-9]*.pfm"))}
        gt_points = read_ply(scene / "gt" / "points.ply").points
        per_scene[seed] = {"kind": json.loads((scene / "gt" / "scene.json").read_text())["kind"]}
        for method in METHODS:
            run_dir = args.out / "runs" / method / scene.name
            log(f"seed {seed}: {method} depth maps")
            per_scene[seed][method] = {"infer": run_method(estimators[method], scene, run_dir, args.views)}
            scene_counts = depth_scores(run_dir, truths)
            counts[method].extend(scene_counts)
            log(f"seed {seed}: {method} fusion and cloud metrics")
            cloud = fuse_and_score(run_dir, gt_points, args.preset, args.spacing, args.max_dist, args.photometric)
            clouds[method].append(cloud)
            per_scene[seed][method].update(depth=summarise_depth(scene_counts), cloud=cloud)
        if seed == args.seeds[0]:
            view = min(truths)
            depths = {m: read_pfm(args.out / "runs" / m / scene.name / "depth" / f"{view:08d}.pfm") for m in METHODS}
            figure_rows.append(figure_row(read_image(scene / "images" / f"{view:08d}.png"), read_pfm(truths[view]),
                                          depths, f"synthetic seed {seed} view {view}", panel_width))
    block = {}
    for method in METHODS:
        # Plain mean: a scene whose fusion kept no point makes the mean undefined (shown as "-").
        mean_cloud = {k: float(np.mean([c[k] for c in clouds[method]])) for k in ("accuracy", "completeness", "overall")}
        mean_cloud["points"] = int(sum(c["points"] for c in clouds[method]))
        block[method] = {"depth": summarise_depth(counts[method]), "cloud": mean_cloud}
    block["model_minus_baseline"] = margins(block)
    block["per_scene"] = per_scene
    return block


def dtu_block(args, estimators: dict, depth_num: int, figure_rows: list, panel_width: int) -> dict:
    """Depth scores of each method on the real DTU two-view sample (N=2, 640x512; and the figure's row)."""
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.formats.pfm import read_pfm

    scene, truths = dtu_two_view_scene(args.dtu, args.out / "scenes" / "dtu_train_sample_2view")
    block = {}
    for method in METHODS:
        run_dir = args.out / "runs" / method / scene.name
        log(f"DTU two-view sample: {method} depth maps (640x512, N=2, D={depth_num})")
        infer = run_method(estimators[method], scene, run_dir, 2, depth_line="interval")
        block[method] = {"depth": summarise_depth(depth_scores(run_dir, truths)), "infer": infer}
    block["paper_within_percent"] = PAPER_DTU_WITHIN
    block["model_minus_baseline"] = margins(block)
    depths = {m: read_pfm(args.out / "runs" / m / scene.name / "depth" / "00000000.pfm") for m in METHODS}
    figure_rows.append(figure_row(read_image(scene / "images" / "00000000.png"), read_pfm(truths[0]), depths,
                                  "DTU two-view view 0", panel_width))
    return block


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, type=Path, help="exported ONNX model")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002],
                        help="held-out synthetic seeds (training used 0..39)")
    parser.add_argument("--size", type=parse_size, default=(320, 256), help="synthetic input size WxH (multiple of 32)")
    parser.add_argument("--views", type=int, default=3, help="views per depth map, reference included")
    parser.add_argument("--scene-views", type=int, default=10, help="views of each synthetic scene (fusion needs >= 4)")
    parser.add_argument("--depth-num", type=int, default=None, help="planes of the baseline (default: the model's D)")
    parser.add_argument("--window", type=int, default=5, help="baseline NCC window (depth-map pixels)")
    parser.add_argument("--preset", default="dtu", help="fusion preset (dtu, tanks, eth3d, generic)")
    parser.add_argument("--photometric", type=float, default=None,
                        help="fusion confidence threshold (default: the preset's, 0.8 for dtu)")
    parser.add_argument("--spacing", type=float, default=0.0, help="DTU-metric thinning spacing (mm; 0 = none)")
    parser.add_argument("--max-dist", type=float, default=20.0, help="DTU-metric distance cap (mm)")
    parser.add_argument("--dtu", type=Path, default=DEFAULT_DTU_SAMPLE, help="DTU two-view sample folder")
    parser.add_argument("--no-dtu", action="store_true", help="skip the DTU two-view sample")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads")
    parser.add_argument("--out", type=Path, default=Path("quality_report"), help="output folder")
    args = parser.parse_args(argv)

    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.formats.atomic import atomic_write_text

    started = time.perf_counter()
    trained_on = [seed for seed in args.seeds if seed in TRAINING_SEEDS]
    if trained_on:
        log(f"warning: seeds {trained_on} were used in training; the report is then not on held-out scenes")
    try:
        estimators, depth_num = make_estimators(args.model, args.depth_num, args.threads, args.window)
    except InputError as exc:
        print(f"quality_report: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"model": str(args.model), "model_info": estimators["model"].info.describe(), "depth_num": depth_num,
              "views": args.views, "size": list(args.size), "seeds": args.seeds, "preset": args.preset, "photometric": args.photometric,
              "spacing": args.spacing, "max_dist": args.max_dist, "window": args.window, "datasets": {}}
    figure_rows = []
    panel_width = 320

    report["datasets"][f"synthetic held-out ({len(args.seeds)} seeds)"] = synthetic_block(args, estimators,
                                                                                           figure_rows, panel_width)
    if not args.no_dtu:
        if not args.dtu.is_dir():
            log(f"no DTU two-view sample at {args.dtu}: skipped")
        else:
            report["datasets"]["DTU two-view sample (real)"] = dtu_block(args, estimators, depth_num, figure_rows,
                                                                         panel_width)

    table = markdown_table(report)
    report["seconds"] = round(time.perf_counter() - started, 1)
    figure = args.out / "depth_maps.png"
    write_figure(figure, figure_rows)
    report["figure"] = str(figure)
    photometric = "" if args.photometric is None else f" with photometric {args.photometric:g}"
    notes = (f"Depth: share of ground-truth pixels within 2 / 4 / 8 mm (missing = miss), mean abs error over "
             f"predicted pixels, coverage = predicted share.  Clouds: fusion preset {args.preset}{photometric}, "
             f"DTU metrics (mm; spacing {args.spacing:g}, distances above {args.max_dist:g} ignored), mean over "
             f"scenes (- when a scene's fusion kept no point; per scene in the JSON).  D={depth_num}, "
             f"N={args.views} on the synthetic scenes ({args.size[0]}x{args.size[1]}), N=2 at 640x512 on DTU.  "
             f"model - baseline: positive shares / negative errors favour the model.")
    markdown = f"{table}\n\n{notes}\n\n![depth maps]({figure.name})\n"
    atomic_write_text(args.out / "quality_report.md", markdown)
    atomic_write_text(args.out / "quality_report.json", json.dumps(report, indent=1, default=float) + "\n")
    print(markdown)
    log(f"done in {report['seconds']:.0f} s: {args.out / 'quality_report.md'}, quality_report.json, {figure.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
