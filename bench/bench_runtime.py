"""Seconds per view and peak memory: the runtime against the same network in PyTorch eager.

Backends, each (backend, size) in its own subprocess so that peak RSS (``ru_maxrss``) is its own:

* ``eager``: the PyTorch network, ``torch.inference_mode()``: BatchNorm/ReLU in place as written, and
  the cost volume accumulated in place source by source, as the published code's inference does;
* ``whole``: onnxruntime running the exported model's whole graph (GridSample warp), when it fits;
* ``runtime``: the runtime's default path: feature stage, NumPy cost volume, head stage, in tiles
  chosen by the memory budget (``--max-memory``, default what is available);
* ``untiled``: the staged path forced into one tile (only for the tiled-vs-untiled depth column);
* ``ort-fp32``, ``ov-fp32``, ``ov-bf16``, ``ort-int8``, ``ov-int8``: the runtime's path on one backend and precision
  (``--backend``/``--precision``, :mod:`m3vsnet.runtime.engine.backends`), in a second table with each one's
  depth agreement with ``ort-fp32`` (share of pixels within 0.1 %, mean and largest difference).

``eager`` is the network as published, run the way the published code infers: the baseline is "the
published network's forward in PyTorch eager, inference mode"; ``M3VSNet.forward`` under
``torch.inference_mode()`` is that path (the paper's network, written from the paper and the published
code's description; the volume accumulated in place one source at a time as the published code does).

All run the same weights on the same views (the real ``$M3VSNET_DATA/dtu/scan37_full`` when
present, else a synthetic scene; resized with their cameras) with the same threads.  The table gives
seconds per view, the speed-up over eager, peak RSS, the achieved GFLOP/s (the network's
convolution FLOPs counted by hooks over the runtime's seconds) against the machine's float32
matrix-product peak measured in the same run, and the depth differences (runtime vs eager, tiled vs
untiled).

    python bench/bench_runtime.py --checkpoint training/configs/default_model.pt \\
        --model runtime/models/m3vsnet_d192.onnx --sizes 640x512,1600x1184 --max-memory 4.5 --rounds 3

The machine may be shared: compare the columns of one run (ratios), not runs of different days.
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
DEFAULT_SCENE = DATA / "dtu" / "scan37_full"
BACKENDS = ("eager", "whole", "runtime", "untiled")
#: the runtime's path on a given backend and precision (the second table)
VARIANTS = {"ort-fp32": ("onnxruntime", "fp32"), "ov-fp32": ("openvino", "fp32"), "ov-bf16": ("openvino", "bf16"),
            "ort-int8": ("onnxruntime", "int8"), "ov-int8": ("openvino", "int8")}


def views_at(width: int, height: int, num_views: int, scene_path: str | None):
    """The first reference view of ``scene_path`` (or of a synthetic scene) and its best sources,
    brought to ``width x height`` with their cameras."""
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.geometry.preprocess import prepare_view
    from m3vsnet.runtime.layouts.mvsnet import load_scene
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    with tempfile.TemporaryDirectory() as tmp:
        if scene_path is None:
            scene_path = make_synthetic_scene(Path(tmp) / "s", seed=5, width=640, height=512,
                                              num_views=max(3, num_views))
        scene = load_scene(scene_path)
        ref = scene.view_ids[0]
        ids = [ref] + scene.sources(ref, num_views - 1)
        views = [prepare_view(read_image(scene.views[i].image_path), scene.views[i].cam, width, height)
                 for i in ids]
    return [v[0] for v in views], [v[1] for v in views]


def conv_flops(network, inputs) -> float:
    """FLOPs (2 per multiply-add) of the network's 2D/3D (transposed) convolutions on ``inputs``."""
    import torch

    total = [0.0]

    def hook(module, args, output):
        weight = module.weight
        per_output = weight[0].numel() if not isinstance(module, torch.nn.modules.conv._ConvTransposeNd) else \
            weight.shape[0] * int(np.prod(weight.shape[2:])) / int(np.prod(module.stride))
        total[0] += 2.0 * output.numel() * per_output

    handles = [m.register_forward_hook(hook) for m in network.modules()
               if isinstance(m, (torch.nn.modules.conv._ConvNd,))]
    with torch.inference_mode():
        network(*inputs)
    for handle in handles:
        handle.remove()
    return total[0]


def worker(args: argparse.Namespace) -> None:
    """One backend at one size: prints a JSON line with seconds per view, peak RSS and the depth."""
    from m3vsnet.runtime.engine.inputs import network_inputs
    from m3vsnet.runtime.engine.memory import check_memory, estimate_view_memory, memory_budget, peak_rss

    width, height = args.size
    images, cams = views_at(width, height, args.views, args.scene)
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(args.depth_num),
                           (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
    extra = {}
    if args.worker == "eager":
        import torch

        from m3vsnet.training.checkpoint import build_model_from_checkpoint

        torch.set_num_threads(args.threads)
        network = build_model_from_checkpoint(args.checkpoint).eval()
        inputs = [torch.from_numpy(feeds[k]) for k in ("images", "proj_matrices", "depth_values", "inv_intrinsics")]

        def run():
            with torch.inference_mode():
                return network(*inputs)["depth"].numpy()
    else:
        from m3vsnet.runtime.engine.estimator import DepthEstimator

        backend, precision = VARIANTS.get(args.worker, ("auto", "auto"))
        estimator = DepthEstimator(args.model, threads=args.threads, max_memory=args.max_memory, backend=backend,
                                   precision=precision)
        extra["network"] = estimator.describe_run()
        if args.worker == "whole":  # refused (an error line) when the whole graph would not fit
            check_memory(estimate_view_memory(width, height, args.depth_num, args.views),
                         memory_budget(args.max_memory))
        tile = None if args.worker in ("untiled", "whole") else estimator.plan_tile(width, height, args.views)
        extra["tile"] = tile
        whole = args.worker == "whole"
        run = lambda: estimator.model.run(**feeds, tile=tile, whole=whole)["depth"]  # noqa: E731
    times = []
    depth = None
    for i in range(args.repeats + 1):
        start = time.perf_counter()
        depth = run()
        if i > 0 or args.repeats == 0:
            times.append(time.perf_counter() - start)
    np.save(args.depth_out, depth)
    if args.worker == "eager" and args.flops:
        extra["flops"] = conv_flops(network, inputs)
    print(json.dumps({"seconds": float(np.median(times)), "peak_rss": peak_rss(), **extra}))


def matmul_gflops(threads: int, size: int = 2048, repeats: int = 5) -> float:
    """The machine's float32 matrix-product rate (GFLOP/s) with ``threads`` threads, best of ``repeats``."""
    code = (f"import numpy as np, time; a = np.random.rand({size}, {size}).astype(np.float32); b = a.copy(); "
            f"a @ b; best = min((lambda t: (a @ b, time.perf_counter() - t)[1])(time.perf_counter()) "
            f"for _ in range({repeats})); print(2 * {size} ** 3 / best / 1e9)")
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads)}
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                                check=True).stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="640x512,1600x1184")
    parser.add_argument("--depth-num", type=int, default=192)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="threads for every backend (default: physical cores)")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs after one warm-up, per process")
    parser.add_argument("--rounds", type=int, default=1,
                        help="processes per backend, run in turn with the others' so that the machine's slow spells "
                             "fall on all of them (the median over rounds is reported, and each round's ratio)")
    parser.add_argument("--checkpoint", default=None, help="checkpoint to use (default: random weights)")
    parser.add_argument("--model", default=None, help="exported model of that checkpoint (default: export it)")
    parser.add_argument("--max-memory", type=float, default=None, help="the runtime's memory budget in GiB")
    parser.add_argument("--scene", default=str(DEFAULT_SCENE) if DEFAULT_SCENE.is_dir() else None,
                        help="MVSNet-layout scene of the views (default: $M3VSNET_DATA/dtu/scan37_full, else synthetic)")
    parser.add_argument("--backends", default=",".join(BACKENDS + tuple(VARIANTS)),
                        help=f"comma-separated subset of {BACKENDS + tuple(VARIANTS)}")
    parser.add_argument("--worker", choices=BACKENDS + tuple(VARIANTS), help=argparse.SUPPRESS)
    parser.add_argument("--size", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--depth-out", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--flops", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads is None:
        from m3vsnet.runtime.engine.model import physical_cores

        args.threads = physical_cores()
    if args.worker:
        args.size = tuple(int(v) for v in args.size.split("x"))
        worker(args)
        return

    import onnxruntime
    import torch

    from m3vsnet.export.onnx_export import export_model
    from m3vsnet.training.checkpoint import build_model_from_checkpoint, save_checkpoint
    from m3vsnet.training.network import M3VSNet

    work = Path(tempfile.mkdtemp(prefix="m3vsnet-bench-"))
    if args.checkpoint is None:
        torch.manual_seed(0)
        args.checkpoint = str(work / "random.pt")
        save_checkpoint(args.checkpoint, M3VSNet(), None, None, 0, 0, {"bench": "random weights"})
    if args.model is None:
        args.model = str(work / f"d{args.depth_num}.onnx")
        t0 = time.perf_counter()
        report = export_model(build_model_from_checkpoint(args.checkpoint), args.model, args.depth_num,
                              Path(args.checkpoint).name)
        print(f"exported with the {report.exporter} exporter in {time.perf_counter() - t0:.0f} s", file=sys.stderr)

    peak = matmul_gflops(args.threads)
    backends = [b for b in args.backends.split(",") if b]
    rows = []
    for size in args.sizes.split(","):
        result, times = {}, {}
        for round_index, backend in ((r, b) for r in range(args.rounds) for b in backends):
            if round_index > 0 and (backend == "untiled" or "error" in result.get(backend, {})):
                continue  # only the depth of the untiled run is used; a refused backend stays refused
            depth_out = work / f"{backend}_{size}.npy"
            cmd = [sys.executable, __file__, "--worker", backend, "--size", size, "--depth-num", str(args.depth_num),
                   "--views", str(args.views), "--threads", str(args.threads), "--repeats", str(args.repeats),
                   "--checkpoint", args.checkpoint, "--model", args.model, "--depth-out", str(depth_out)]
            cmd += ["--scene", args.scene] if args.scene else []
            cmd += (["--max-memory", str(args.max_memory)]
                    if args.max_memory and (backend == "runtime" or backend in VARIANTS) else [])
            cmd += ["--flops"] if backend == "eager" else []
            env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["killed"])[-1]
                result[backend] = {"error": ("refused by the memory estimate" if "needs about" in last
                                             else last.split(": ", 1)[-1][:60])}
            else:
                result[backend] = json.loads(proc.stdout.strip().splitlines()[-1])
                result[backend]["depth"] = np.load(depth_out)
                times.setdefault(backend, []).append(result[backend]["seconds"])
            print(f"{size} {backend}: {result[backend].get('seconds', result[backend].get('error'))}", file=sys.stderr)
        for backend, values in times.items():
            result[backend]["seconds"] = float(np.median(values))
            result[backend]["rounds"] = values
        rows.append((size, result))

    source = Path(args.scene).name if args.scene else "a synthetic scene"
    print(f"\nM3VSNet D={args.depth_num} N={args.views}, views of {source}, {args.threads} threads, "
          f"torch {torch.__version__}, onnxruntime {onnxruntime.__version__}; machine float32 matmul peak "
          f"{peak:.0f} GFLOP/s; runtime budget {args.max_memory or 'available'} GiB\n")
    print("| input | eager s/view | whole graph s/view | runtime s/view | runtime / eager | eager peak GB | "
          "whole peak GB | runtime peak GB | runtime tile | runtime GFLOP/s (% of peak) | "
          "runtime vs eager depth | tiled vs untiled depth |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")

    def seconds(r):
        return f"{r['seconds']:.2f}" if "seconds" in r else r.get("error", "-")

    def gb(r):
        return f"{r['peak_rss'] / 1e9:.2f}" if "peak_rss" in r else "-"

    def rel(a, b):
        if "depth" not in a or "depth" not in b:
            return "-"
        return f"{float(np.max(np.abs(a['depth'].astype(np.float64) - b['depth']) / np.abs(b['depth']))):.1e}"

    for size, result in rows:
        eager, whole, rt, untiled = (result.get(b, {}) for b in BACKENDS)
        ratio = f"{rt['seconds'] / eager['seconds']:.2f}" if "seconds" in rt and "seconds" in eager else "-"
        rate = (f"{eager['flops'] / rt['seconds'] / 1e9:.0f} ({100 * eager['flops'] / rt['seconds'] / 1e9 / peak:.0f}%)"
                if "flops" in eager and "seconds" in rt else "-")
        tile = rt.get("tile", "-") if "seconds" in rt else "-"
        print(f"| {size} | {seconds(eager)} | {seconds(whole)} | {seconds(rt)} | {ratio} | {gb(eager)} | {gb(whole)} | "
              f"{gb(rt)} | {tile if tile is not None else 'none'} | {rate} | {rel(rt, eager)} | {rel(rt, untiled)} |")
    if any(v in backends for v in VARIANTS):
        from m3vsnet.runtime.engine.backends import BF16_FLAGS, cpu_flags, cpu_model_name

        flags = [f for f in ("avx512f", "avx512_vnni", *BF16_FLAGS, "amx_int8", "amx_tile") if f in cpu_flags()]
        print(f"\nBackends and precisions on {cpu_model_name()} (flags: {' '.join(flags) or 'none of avx512/amx'}); "
              "depth against ort-fp32:\n")
        print("| input | backend, precision | s/view | / eager | within 0.1 % | mean abs diff | max rel diff | peak GB |")
        print("|---|---|---|---|---|---|---|---|")
        for size, result in rows:
            eager, base = result.get("eager", {}), result.get("ort-fp32", {})
            for name in VARIANTS:
                r = result.get(name)
                if r is None:
                    continue
                ratio = f"{r['seconds'] / eager['seconds']:.2f}" if "seconds" in r and "seconds" in eager else "-"
                agree = mean = worst = "-"
                if "depth" in r and "depth" in base:
                    diff = np.abs(r["depth"].astype(np.float64) - base["depth"])
                    relative = diff / np.abs(base["depth"])
                    agree, mean, worst = f"{100 * np.mean(relative <= 1e-3):.2f} %", f"{diff.mean():.3f}", \
                        f"{relative.max():.1e}"
                print(f"| {size} | {name} | {seconds(r)} | {ratio} | {agree} | {mean} | {worst} | {gb(r)} |")
    for size, result in rows:
        eager, rt = result.get("eager", {}), result.get("runtime", {})
        if len(eager.get("rounds", [])) > 1 and len(rt.get("rounds", [])) == len(eager["rounds"]):
            ratios = ", ".join(f"{r / e:.2f}" for r, e in zip(rt["rounds"], eager["rounds"]))
            print(f"\n{size}: runtime / eager per round: {ratios}")


if __name__ == "__main__":
    main()
