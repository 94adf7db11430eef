"""Seconds per view and peak memory: the onnxruntime runtime vs the same network in PyTorch eager.

Each (backend, size) runs in its own subprocess so that peak RSS (``ru_maxrss``) belongs to it
alone.  Both backends run the same weights on the same inputs (a synthetic scene's views, resized
with their cameras) with the same number of threads; the table also gives the runtime's memory
estimate and the depth difference between the two.

    python bench/bench_runtime.py                      # 640x512 and 1600x1184, D=192, N=3
    python bench/bench_runtime.py --sizes 640x512 --repeats 3

The machine may be shared: compare the two columns of one run (ratios), not runs of different days.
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


def views_at(width: int, height: int, num_views: int, seed: int = 5):
    """A synthetic scene's first views rendered at 640x512 and resized to ``width x height`` (cameras too)."""
    from m3vsnet.runtime.images import read_image
    from m3vsnet.runtime.preprocess import prepare_view
    from m3vsnet.runtime.scene import load_scene
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(make_synthetic_scene(Path(tmp) / "s", seed=seed, width=640, height=512,
                                                num_views=max(3, num_views)))
        ref = scene.view_ids[0]
        ids = [ref] + scene.sources(ref, num_views - 1)
        views = [prepare_view(read_image(scene.views[i].image_path), scene.views[i].cam, width, height)
                 for i in ids]
    return [v[0] for v in views], [v[1] for v in views]


def worker(args: argparse.Namespace) -> None:
    """One backend at one size: prints a JSON line with seconds per view, peak RSS and the depth."""
    from m3vsnet.runtime.inference import network_inputs
    from m3vsnet.runtime.memory import estimate_view_memory, peak_rss

    width, height = args.size
    images, cams = views_at(width, height, args.views)
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(args.depth_num),
                           (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
    times = []
    if args.worker == "runtime":
        from m3vsnet.runtime.model import DepthModel

        from m3vsnet.runtime.memory import check_memory, memory_budget

        check_memory(estimate_view_memory(width, height, args.depth_num, args.views), memory_budget())
        model = DepthModel(args.model, threads=args.threads)
        run = lambda: model.run(**feeds)["depth"]  # noqa: E731
    else:
        import torch

        from m3vsnet.training.checkpoint import build_model_from_checkpoint

        torch.set_num_threads(args.threads)
        network = build_model_from_checkpoint(args.checkpoint)
        inputs = [torch.from_numpy(feeds[k]) for k in ("images", "proj_matrices", "depth_values", "inv_intrinsics")]

        def run():
            with torch.inference_mode():
                return network(*inputs)["depth"].numpy()
    depth = None
    for i in range(args.repeats + 1):
        start = time.perf_counter()
        depth = run()
        if i > 0 or args.repeats == 0:
            times.append(time.perf_counter() - start)
    np.save(args.depth_out, depth)
    estimate = estimate_view_memory(width, height, args.depth_num, args.views).bytes
    print(json.dumps({"seconds": float(np.median(times)), "peak_rss": peak_rss(), "estimate": estimate}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="640x512,1600x1184")
    parser.add_argument("--depth-num", type=int, default=192)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="threads for both backends (default: physical cores)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs after one warm-up (median reported)")
    parser.add_argument("--checkpoint", default=None, help="checkpoint to use (default: random weights)")
    parser.add_argument("--model", default=None, help="exported model of that checkpoint (default: export it)")
    parser.add_argument("--worker", choices=("runtime", "eager"), help=argparse.SUPPRESS)
    parser.add_argument("--size", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--depth-out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads is None:
        from m3vsnet.runtime.model import physical_cores

        args.threads = physical_cores()
    if args.worker:
        args.size = tuple(int(v) for v in args.size.split("x"))
        worker(args)
        return

    import torch

    from m3vsnet.export.onnx_export import export_model
    from m3vsnet.training.checkpoint import save_checkpoint
    from m3vsnet.training.network import M3VSNet

    work = Path(tempfile.mkdtemp(prefix="m3vsnet-bench-"))
    if args.checkpoint is None:
        torch.manual_seed(0)
        args.checkpoint = str(work / "random.pt")
        save_checkpoint(args.checkpoint, M3VSNet(), None, None, 0, 0, {"bench": "random weights"})
    if args.model is None:
        from m3vsnet.training.checkpoint import build_model_from_checkpoint

        args.model = str(work / f"d{args.depth_num}.onnx")
        t0 = time.perf_counter()
        report = export_model(build_model_from_checkpoint(args.checkpoint), args.model, args.depth_num,
                              Path(args.checkpoint).name)
        print(f"exported with the {report.exporter} exporter in {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    import onnxruntime

    rows = []
    for size in args.sizes.split(","):
        result = {}
        for backend in ("eager", "runtime"):
            depth_out = work / f"{backend}_{size}.npy"
            cmd = [sys.executable, __file__, "--worker", backend, "--size", size, "--depth-num", str(args.depth_num),
                   "--views", str(args.views), "--threads", str(args.threads), "--repeats", str(args.repeats),
                   "--checkpoint", args.checkpoint, "--model", args.model, "--depth-out", str(depth_out)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["killed"])[-1]
                result[backend] = {"error": ("refused by the memory estimate" if "needs about" in last
                                             else last.split(": ", 1)[-1][:60])}
            else:
                result[backend] = json.loads(proc.stdout.strip().splitlines()[-1])
                result[backend]["depth"] = np.load(depth_out)
            print(f"{size} {backend}: {result[backend].get('seconds', result[backend].get('error'))}", file=sys.stderr)
        rows.append((size, result))

    print(f"\nM3VSNet D={args.depth_num} N={args.views}, {args.threads} threads, torch {torch.__version__}, "
          f"onnxruntime {onnxruntime.__version__}\n")
    print("| input | eager s/view | runtime s/view | speed-up | eager peak GB | runtime peak GB | "
          "runtime estimate GB | depth rel. diff |")
    print("|---|---|---|---|---|---|---|---|")
    for size, result in rows:
        eager, rt = result["eager"], result["runtime"]

        def cell(r, key, scale=1.0, fmt="{:.2f}"):
            return fmt.format(r[key] / scale) if key in r else (r.get("error", "-") if key == "seconds" else "-")
        speed = f"{eager['seconds'] / rt['seconds']:.2f}x" if "seconds" in eager and "seconds" in rt else "-"
        diff = (f"{float(np.max(np.abs(rt['depth'] - eager['depth']) / np.abs(eager['depth']))):.1e}"
                if "depth" in eager and "depth" in rt else "-")
        print(f"| {size} | {cell(eager, 'seconds')} | {cell(rt, 'seconds')} | {speed} | "
              f"{cell(eager, 'peak_rss', 1e9)} | {cell(rt, 'peak_rss', 1e9)} | {cell(rt, 'estimate', 1e9)} | {diff} |")


if __name__ == "__main__":
    main()
