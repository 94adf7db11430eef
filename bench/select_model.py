"""Model selection on real data: candidate checkpoints against the plane sweep and the bundled model.

Every candidate (a training checkpoint ``.pt``, exported at ``--depth-num`` first, or an ONNX model) and
the bundled default model go through the same inference driver and fusion as ``m3vsnet reconstruct``,
on three kinds of scene, beside the classical plane sweep (NCC, winner takes all):

* **the real DTU two-view sample** (N=2, 640x512, depth 425..902.5 mm) against its ground-truth depth:
  share of pixels within 2 / 4 / 8 mm (:mod:`quality_report`'s block);
* **the real BK building** (43 photos of a facade, IDR layout, no ground truth, the background blanked
  out): its depth maps (N=3, images shrunk to ``--bk-max-side``) fused with DTU's geometric checks; the
  share of the cloud's points that project inside the building's masks (dilated by ``--mask-dilation``
  pixels) in every view that sees them, and the share of mask pixels the cloud covers (mask coverage);
* **held-out synthetic scenes** (seeds 1000.., exact depth; view-independent texture, so they rank models
  only as a tie-breaker): within 2 / 4 / 8 mm and the fused cloud's overall distance (mm).

Clouds are fused with DTU's geometric checks and no confidence threshold (``--photometric 0``, as the quality
report's commands): candidates carry no calibrated threshold yet, and one rule must fuse them all.

The rule that picks the checkpoint to ship is :func:`choose` (written out in docs/model-card.md).

Writes ``OUT/select_model.json`` (every number, per candidate, the choice and why) and
``OUT/select_model.md`` (the table), and prints the table::

    python bench/select_model.py CANDIDATE [CANDIDATE ...] --out DIR [--seeds 1000 1001] [--bk-max-side 800]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality_report as qr  # noqa: E402  (the DTU sample, synthetic scenes, inference driver, depth scores)

from m3vsnet.runtime.errors import InputError  # noqa: E402
from m3vsnet.runtime.formats.ply import read_ply  # noqa: E402
from m3vsnet.runtime.runs.fingerprint import file_sha256  # noqa: E402

REPO = qr.REPO
DEFAULT_BK = qr.DEFAULT_DTU_SAMPLE.parents[1] / "bk_building"
BUNDLED = REPO / "runtime" / "models" / "m3vsnet_d192.onnx"
BASELINE = "plane sweep"
#: How much worse than the bundled model a candidate may be on the BK building's mask share (points) and still
#: ship: the facade has no ground truth, so the masks guard against a cloud that spills, not rank models.
BK_TOLERANCE = 2.0


def log(message: str) -> None:
    print(f"[select] {message}", file=sys.stderr, flush=True)


def onnx_model(candidate: Path, models: Path, depth_num: int) -> Path:
    """The ONNX model of a candidate: itself, or a checkpoint exported at ``depth_num`` (TorchScript, verified
    against PyTorch; cached by the checkpoint's SHA-256)."""
    if candidate.suffix.lower() == ".onnx":
        return candidate
    from m3vsnet.export.onnx_export import export_checkpoint

    out = models / f"{candidate.stem}_{file_sha256(candidate)[:12]}_d{depth_num}.onnx"
    if not out.is_file():
        log(f"exporting {candidate} at D={depth_num}")
        models.mkdir(parents=True, exist_ok=True)
        export_checkpoint(candidate, out, depth_num, exporter="torchscript", int8=False)
    return out


# --- the BK building: masks as the only truth ----------------------------------------------------------
def read_masks(folder: Path) -> dict[int, np.ndarray]:
    """The object masks of a folder (``NNN.png``, the view number as the name; above 127 = object)."""
    masks = {}
    for path in sorted(folder.glob("*.png")):
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ValueError(f"{path}: not a readable mask image")
        masks[int(path.stem)] = mask > 127
    return masks


def mask_scores(points: np.ndarray, cams: dict, masks: dict[int, np.ndarray], dilation: int) -> dict:
    """Of the points that project into a view (in front, inside the image): the share inside that view's
    mask dilated by ``dilation`` px, pooled over views; and the share of each view's mask pixels hit by a
    point, averaged over views (coverage)."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation + 1, 2 * dilation + 1))
    inside = seen = 0
    coverage = []
    for view_id, mask in masks.items():
        height, width = mask.shape
        pixel, z = cams[view_id].project(points)
        col, row = np.floor(pixel[:, 0]).astype(np.int64), np.floor(pixel[:, 1]).astype(np.int64)
        ok = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        dilated = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        inside += int(dilated[row[ok], col[ok]].sum())
        seen += int(ok.sum())
        hit = np.zeros_like(mask)
        hit[row[ok], col[ok]] = True
        # a point covers the pixels around it at the depth maps' spacing: close the hits before counting
        hit = cv2.dilate(hit.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        coverage.append(float((hit & mask).sum() / max(mask.sum(), 1)))
    return {"points_inside_mask_percent": 100.0 * inside / max(seen, 1),
            "mask_coverage_percent": 100.0 * float(np.mean(coverage)), "projections": seen}


def bk_block(estimator, scene: Path, masks: Path, run_dir: Path, max_side: int, dilation: int) -> dict:
    """Depth maps of the BK building (N=3, longer side ``max_side``), fused with DTU's geometric checks,
    and the cloud's scores against the masks in the folder ``masks`` (:func:`mask_scores`)."""
    from m3vsnet.fusion.fuse import fuse_and_write
    from m3vsnet.fusion.options import preset_options
    from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
    from m3vsnet.runtime.layouts.scenes import read_scene

    summary = infer_scene(scene, run_dir, InferOptions(num_views=3, max_side=max_side, progress=False),
                          estimator=estimator)
    try:    # DTU's geometric checks with no confidence threshold, as for every scene here
        cloud, _ = fuse_and_write(run_dir, preset_options("dtu", photometric=0.0), preview=False, progress=False)
    except InputError:    # fusion kept no point
        return {"points": 0, "points_inside_mask_percent": float("nan"), "mask_coverage_percent": 0.0,
                "projections": 0}
    cams = {view_id: view.cam for view_id, view in read_scene(scene).views.items()}
    scores = mask_scores(cloud.points, cams, read_masks(masks), dilation)
    return {"points": len(cloud), **scores, "infer_seconds": summary.as_dict().get("seconds")}


# --- one method on every scene ---------------------------------------------------------------------------
def evaluate(name: str, estimator, args, out: Path) -> dict:
    """The scores of one method (a model or the plane sweep) on the DTU sample, the BK building and the
    synthetic scenes; run folders under ``out/runs/NAME``."""
    runs = out / "runs" / name.replace(" ", "_")
    result: dict = {}
    if args.dtu.is_dir():
        log(f"{name}: DTU two-view sample")
        scene, truths = qr.dtu_two_view_scene(args.dtu, out / "scenes" / "dtu_train_sample_2view")
        qr.run_method(estimator, scene, runs / scene.name, 2, depth_line="interval")
        result["dtu"] = qr.summarise_depth(qr.depth_scores(runs / scene.name, truths))
    if args.bk.is_dir():
        log(f"{name}: BK building")
        result["bk"] = bk_block(estimator, args.bk, args.bk_masks or args.bk / "mask", runs / "bk_building",
                                args.bk_max_side, args.mask_dilation)
    counts, overall = [], []
    for seed in args.seeds:
        log(f"{name}: synthetic seed {seed}")
        scene = qr.synthetic_scene(out / "scenes", seed, args.size, 10)
        truths = {int(p.stem): p for p in sorted((scene / "gt" / "depth_4").glob("[0-9]*.pfm"))}
        run_dir = runs / scene.name
        qr.run_method(estimator, scene, run_dir, 3)
        counts.extend(qr.depth_scores(run_dir, truths))

        # DTU's geometric checks, no confidence threshold (candidates carry none calibrated yet), as the
        # quality report's commands fuse
        try:
            cloud = qr.fuse_and_score(run_dir, read_ply(scene / "gt" / "points.ply").points, "dtu", 0.0, 20.0, 0.0)
        except InputError:    # fusion kept no point
            cloud = {"overall": float("nan")}
        overall.append(cloud["overall"])
    if args.seeds:
        result["synthetic"] = {**qr.summarise_depth(counts), "cloud_overall": float(np.mean(overall))}
    return result


def choose(results: dict[str, dict], reference: str) -> tuple[str, list[str]]:
    """The model to ship, and why (the rule of docs/model-card.md); ``reference`` is the model shipped today
    (the bundled model, or a self-training round's teacher):

    1. on the real DTU two-view sample, at least level with the plane sweep within 2 and within 8 mm;
    2. on the real BK building, at most :data:`BK_TOLERANCE` points below the reference's share of points
       inside the masks (a cloud that spills over the background does not ship);
    3. of those, the highest share within 4 mm on the DTU sample; a tie (within 0.2 points) goes to the
       lower synthetic cloud overall.
    No candidate passing 1-2: the reference stays.
    """
    base = results[BASELINE]
    reasons, eligible = [], []
    for name, result in results.items():
        if name == BASELINE or "dtu" not in result:
            continue
        within, base_within = result["dtu"]["within_percent"], base["dtu"]["within_percent"]
        if within["2"] < base_within["2"] or within["8"] < base_within["8"]:
            reasons.append(f"{name}: below the plane sweep within 2 or 8 mm on DTU")
            continue
        if "bk" in result and "bk" in results[reference] and (
                result["bk"]["points_inside_mask_percent"]
                < results[reference]["bk"]["points_inside_mask_percent"] - BK_TOLERANCE):
            reasons.append(f"{name}: its BK cloud spills over the masks more than {reference}'s")
            continue
        eligible.append(name)
    if not eligible:
        return reference, reasons + [f"no candidate passes: {reference} stays"]
    best = max(result["dtu"]["within_percent"]["4"] for name, result in results.items() if name in eligible)
    tied = [name for name in eligible if results[name]["dtu"]["within_percent"]["4"] >= best - 0.2]
    chosen = min(tied, key=lambda name: results[name].get("synthetic", {}).get("cloud_overall", np.inf))
    return chosen, reasons + [f"{chosen}: highest within 4 mm on DTU of those passing ({', '.join(eligible)})"]


def table(results: dict[str, dict]) -> str:
    """The markdown table of every method's scores."""
    def num(block: dict, *keys, digits: int = 1) -> str:
        value = block
        for key in keys:
            value = value.get(key, {}) if isinstance(value, dict) else {}
        return f"{value:.{digits}f}" if isinstance(value, (int, float)) and np.isfinite(value) else "-"

    rows = ["| method | DTU within 2 / 4 / 8 mm | BK points in masks / mask coverage (%) | "
            "synthetic within 2 / 4 / 8 mm; cloud overall (mm) |", "|---|---|---|---|"]
    for name, result in results.items():
        dtu = " / ".join(num(result, "dtu", "within_percent", k) for k in ("2", "4", "8"))
        bk = f"{num(result, 'bk', 'points_inside_mask_percent')} / {num(result, 'bk', 'mask_coverage_percent')}"
        synthetic = " / ".join(num(result, "synthetic", "within_percent", k) for k in ("2", "4", "8"))
        rows.append(f"| {name} | {dtu} | {bk} | {synthetic}; {num(result, 'synthetic', 'cloud_overall', digits=2)} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("candidates", nargs="+", type=Path, help="checkpoints (.pt) or ONNX models")
    parser.add_argument("--out", type=Path, required=True, help="output folder (runs, scenes, exports, results)")
    parser.add_argument("--depth-num", type=int, default=192, help="D of the exports and of the plane sweep")
    parser.add_argument("--seeds", type=int, nargs="*", default=[1000, 1001, 1002], help="held-out synthetic seeds")
    parser.add_argument("--size", type=qr.parse_size, default=(320, 256), help="synthetic input size WxH")
    parser.add_argument("--dtu", type=Path, default=qr.DEFAULT_DTU_SAMPLE, help="DTU two-view sample folder")
    parser.add_argument("--bk", type=Path, default=DEFAULT_BK, help="BK building folder (IDR layout with mask/)")
    parser.add_argument("--bk-masks", type=Path, default=None, help="its masks' folder (default: BK/mask)")
    parser.add_argument("--bk-max-side", type=int, default=800, help="BK images shrunk to this longer side")
    parser.add_argument("--mask-dilation", type=int, default=8, help="BK masks dilated by this many pixels")
    parser.add_argument("--no-bundled", action="store_true",
                        help="leave the bundled model out (the first candidate is then the reference of the rule)")
    parser.add_argument("--threads", type=int, default=None, help="inference threads")
    args = parser.parse_args(argv)

    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator
    from m3vsnet.runtime.formats.atomic import atomic_write_text

    started = time.perf_counter()
    for path in args.candidates:
        if not path.is_file():
            print(f"select_model: {path}: no such file", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    models = {} if args.no_bundled else {"bundled": BUNDLED}
    for candidate in args.candidates:
        models[candidate.stem] = onnx_model(candidate, args.out / "models", args.depth_num)
    results = {BASELINE: evaluate(BASELINE, PlaneSweepEstimator(depth_num=args.depth_num), args, args.out)}
    for name, path in models.items():
        results[name] = evaluate(name, DepthEstimator(path, args.threads), args, args.out)
        results[name]["model"] = {"path": str(path), "sha256": file_sha256(path)}
    chosen, reasons = choose(results, next(name for name in models))
    report = {"results": results, "chosen": chosen, "reasons": reasons, "candidates": [str(c) for c in args.candidates],
              "seeds": args.seeds, "size": list(args.size), "depth_num": args.depth_num,
              "bk_max_side": args.bk_max_side, "mask_dilation": args.mask_dilation,
              "seconds": round(time.perf_counter() - started, 1)}
    markdown = table(results) + "\n\n" + "\n".join(f"- {reason}" for reason in reasons) + "\n"
    atomic_write_text(args.out / "select_model.md", markdown)
    atomic_write_text(args.out / "select_model.json", json.dumps(report, indent=1, default=float) + "\n")
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
