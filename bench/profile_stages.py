"""Where a view's time goes, stage by stage, against the CPU's floor: seconds, GFLOP and share of peak.

For each ``--backends`` entry (``BACKEND:PRECISION``, ``auto`` allowed), in its own process, the
runtime's own path on real views (``m3vsnet infer``'s driver, :func:`m3vsnet.runtime.engine.driver.infer_scene`,
then :func:`m3vsnet.fusion.fuse.fuse_and_write` on its run folder), every stage timed where it runs:

* **features**: the feature stage on the N views (``DepthModel.run_features``);
* **cost volume**: the NumPy variance volume (:func:`m3vsnet.runtime.engine.costvolume.variance_volume`);
* **head**: the 3D U-Net, soft-argmin and confidence (``DepthModel.run_head``);
* **refinement**: the normal-depth refinement (``DepthModel.run_refine``);
* **network, other**: the rest of the estimator's time (inputs, tiles' bookkeeping, copies);
* **reading** and **writing**: the views' images read and prepared; the depth, confidence and
  previews written (the driver's own timers);
* **fusion**: ``m3vsnet fuse``'s work on the run folder (filter, colours, normals, PLY, preview).

GFLOP: the network's convolutions counted by hooks on the PyTorch network (the checkpoint the model
was exported from) at a quarter of each side and scaled by the pixels (exact: every layer's work is linear in
them); the cost volume's arithmetic as the NumPy code does it, per voxel and channel 7 for the
bilinear sample, 3 for the sums and squares per source, and 3 for the variance: ``(N-1) * 10 + 3``.
Share of peak: achieved GFLOP/s over the machine's float32 matrix-product rate with the same threads
(NumPy, as ``bench/bench_runtime.py`` measures it), measured in the same run; bf16 units can exceed
it.  The first view (compilation, first touch of the buffers) is left out of the means.

    python bench/profile_stages.py --views 4 --threads 2 --backends onnxruntime:fp32,openvino:auto
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from record import DATA  # the data sets' folder: $M3VSNET_DATA (docs/data.md)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
DEFAULT_SCENE = DATA / "dtu" / "scan37_640"
DEFAULT_CHECKPOINT = REPO / "training" / "configs" / "default_model.pt"
STAGES = ("features", "cost volume", "head", "refinement", "network, other", "reading", "writing", "fusion")


class StageTimer:
    """Seconds per stage per view, from wrappers around the model's stage calls and the volume."""

    def __init__(self):
        self.current: dict[str, float] = {}
        self.views: list[dict[str, float]] = []

    def wrap(self, name: str, function):
        def timed(*args, **kwargs):
            started = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                self.current[name] = self.current.get(name, 0.0) + time.perf_counter() - started
        return timed

    def next_view(self, network_seconds: float) -> None:
        staged = sum(self.current.values())
        self.views.append({**self.current, "network, other": max(0.0, network_seconds - staged)})
        self.current = {}


def instrument(estimator, timer: StageTimer) -> None:
    """Time the estimator's stages (its model's stage calls, the volume) and close each view's record."""
    from m3vsnet.runtime.engine import tiling

    model = estimator.model
    for attribute, name in (("run_features", "features"), ("run_head", "head"), ("run_refine", "refinement")):
        setattr(model, attribute, timer.wrap(name, getattr(model, attribute)))
    tiling.variance_volume = timer.wrap("cost volume", tiling.variance_volume)
    estimate = estimator.estimate_prepared

    def estimate_and_close(*args, **kwargs):
        result = estimate(*args, **kwargs)
        timer.next_view(result.seconds)
        return result
    estimator.estimate_prepared = estimate_and_close


def worker(args: argparse.Namespace) -> None:
    """One backend: infer ``--views`` views and fuse them; prints one JSON line of per-view stage seconds."""
    from m3vsnet.fusion.fuse import fuse_and_write
    from m3vsnet.fusion.options import default_photometric, preset_options
    from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.formats.pairfile import read_pairs

    backend, precision = args.worker.split(":")
    estimator = DepthEstimator(args.model, threads=args.threads, backend=backend, precision=precision)
    timer = StageTimer()
    instrument(estimator, timer)
    ids = sorted(read_pairs(Path(args.scene) / "pair.txt"))[:args.views]
    out = Path(args.out)
    summary = infer_scene(args.scene, out, InferOptions(model=args.model, threads=args.threads, views=ids,
                                                        progress=False), estimator=estimator)
    started = time.perf_counter()
    options = preset_options("dtu", photometric=default_photometric(out, None, None))
    # what `m3vsnet fuse RUN` does: the model's threshold, --geo-views lowered to what the few views can meet
    fuse_and_write(out, options, progress=False, explicit_geo_views=False)
    fusion = time.perf_counter() - started
    views = len(summary.views_done)
    steady = timer.views[1:] or timer.views
    means = {name: float(np.mean([v.get(name, 0.0) for v in steady])) for name in STAGES[:5]}
    means.update({"reading": summary.seconds_read / views, "writing": summary.seconds_write / views,
                  "fusion": fusion / views})
    width, height = summary.input_size
    print(json.dumps({"stages": means, "network": estimator.describe_run(), "views": views, "size": [width, height],
                      "depth_num": summary.depth_num, "num_views": summary.num_views,
                      "tile": list(summary.tile) if getattr(summary, "tile", None) else None}))


def conv_gflop(checkpoint: Path, width: int, height: int, depth_num: int, num_views: int) -> dict[str, float]:
    """GFLOP of the network's convolutions per stage (``features``, ``head``) for one view at ``width x
    height``: counted at 1/4 of each side (or 1/2, or 1: a size the network takes) and scaled by the pixels."""
    import torch

    from m3vsnet.runtime.engine.inputs import network_inputs
    from m3vsnet.runtime.synthetic import make_synthetic_scene
    from m3vsnet.runtime.layouts.mvsnet import load_scene
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.training.checkpoint import build_model_from_checkpoint

    factor = next(f for f in (4, 2, 1) if (width // f) % 32 == 0 and (height // f) % 32 == 0 and width % f == 0
                  and height % f == 0)
    small_w, small_h = width // factor, height // factor
    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(make_synthetic_scene(Path(tmp) / "s", seed=5, width=small_w, height=small_h,
                                                num_views=num_views))
        ids = [0] + scene.sources(0, num_views - 1)
        feeds = network_inputs([read_image(scene.views[i].image_path) for i in ids], [scene.views[i].cam for i in ids],
                               scene.views[0].cam.depth_hypotheses(depth_num), (0.485, 0.456, 0.406),
                               (0.229, 0.224, 0.225))
    network = build_model_from_checkpoint(str(checkpoint)).eval()
    totals = {"features": 0.0, "head": 0.0}
    owner = {"feature": "features", "cost_regularization": "head"}

    def hook_for(stage: str):
        def hook(module, inputs, output):
            weight = module.weight
            if isinstance(module, torch.nn.modules.conv._ConvTransposeNd):
                per_output = weight.shape[0] * int(np.prod(weight.shape[2:])) / int(np.prod(module.stride))
            else:
                per_output = weight[0].numel()
            totals[stage] += 2.0 * output.numel() * per_output
        return hook

    handles = []
    for name, module in network.named_modules():
        stage = owner.get(name.split(".")[0])
        if stage and isinstance(module, torch.nn.modules.conv._ConvNd):
            handles.append(module.register_forward_hook(hook_for(stage)))
    with torch.inference_mode():
        network(*[torch.from_numpy(feeds[k]) for k in ("images", "proj_matrices", "depth_values", "inv_intrinsics")])
    for handle in handles:
        handle.remove()
    scale = (width * height) / (small_w * small_h) / 1e9
    return {stage: value * scale for stage, value in totals.items()}


def volume_gflop(width: int, height: int, depth_num: int, num_views: int, channels: int = 32) -> float:
    """The NumPy cost volume's arithmetic for one view (module docstring)."""
    return (width // 4) * (height // 4) * depth_num * channels * ((num_views - 1) * 10 + 3) / 1e9


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default=str(DEFAULT_SCENE), help="MVSNet-layout scene (default scan37_640)")
    parser.add_argument("--views", type=int, default=4, help="reference views (the scene's first ids)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--backends", default="onnxruntime:fp32,openvino:auto")
    parser.add_argument("--model", default=str(REPO / "runtime" / "models" / "m3vsnet_d192.onnx"))
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT,
                        help="the model's checkpoint, for the FLOP count (needs torch)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return 0
    if not (Path(args.scene) / "pair.txt").is_file():
        print(f"error: {args.scene}: not an MVSNet-layout scene", file=sys.stderr)
        return 2
    from bench_runtime import matmul_gflops

    from m3vsnet.runtime.engine.backends import cpu_flags, cpu_model_name

    peak = matmul_gflops(args.threads)
    results, loads = {}, [f"{os.getloadavg()[0]:.2f}"]
    work = Path(tempfile.mkdtemp(prefix="m3vsnet-profile-"))
    for entry in [b for b in args.backends.split(",") if b]:
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
        proc = subprocess.run([sys.executable, __file__, "--worker", entry, "--out", str(work / entry.replace(":", "-")),
                               "--scene", args.scene, "--views", str(args.views), "--threads", str(args.threads),
                               "--model", args.model], capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            print(f"{entry}: failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}", file=sys.stderr)
            continue
        results[entry] = json.loads(proc.stdout.strip().splitlines()[-1])
        loads.append(f"{os.getloadavg()[0]:.2f}")
        print(f"{entry}: {results[entry]['stages']}", file=sys.stderr)
    if not results:
        return 1
    first = next(iter(results.values()))
    (width, height), depth_num, num_views = first["size"], first["depth_num"], first["num_views"]
    gflop = {"cost volume": volume_gflop(width, height, depth_num, num_views)}
    try:
        gflop.update(conv_gflop(args.checkpoint, width, height, depth_num, num_views))
    except (ImportError, OSError) as exc:
        print(f"no convolution FLOP count ({exc})", file=sys.stderr)
    flags = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16") if f in cpu_flags()]
    print(f"per-view stages of `m3vsnet infer` + `fuse` on {Path(args.scene).name}, {width}x{height}, D={depth_num}, "
          f"N={num_views}, {first['views']} views (the first left out of the network stages' means), "
          f"{args.threads} threads; CPU {cpu_model_name()} ({os.cpu_count()} logical CPUs; flags "
          f"{' '.join(flags) or 'none of avx2/avx512/amx'}); float32 matmul peak {peak:.0f} GFLOP/s; "
          f"1-minute load average at the start and after each backend: {', '.join(loads)}\n")
    for entry, result in results.items():
        print(f"{entry}: {result['network']}")
    print()
    names = list(results)
    print("| stage | GFLOP per view | " + " | ".join(f"{n} s/view | {n} GFLOP/s (% of peak)" for n in names) + " |")
    print("|---|---|" + "---|---|" * len(names))
    totals = {n: 0.0 for n in names}
    for stage in STAGES:
        work_gflop = gflop.get(stage)
        cells = []
        for name in names:
            seconds = results[name]["stages"].get(stage, 0.0)
            totals[name] += seconds
            rate = (f"{work_gflop / seconds:.1f} ({100 * work_gflop / seconds / peak:.0f} %)"
                    if work_gflop and seconds > 0 else "-")
            cells.append(f"{seconds:.3f} | {rate}")
        print(f"| {stage} | {f'{work_gflop:.1f}' if work_gflop else '-'} | " + " | ".join(cells) + " |")
    all_gflop = sum(gflop.values())
    print(f"| **per view** | {all_gflop:.1f} | " + " | ".join(
        f"{totals[n]:.3f} | {all_gflop / totals[n]:.1f} ({100 * all_gflop / totals[n] / peak:.0f} %)" for n in names) + " |")
    print(f"\nfloor at the measured peak: {all_gflop / peak:.2f} s per view")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
