"""Per-pixel cost of large views against 640x512 through the staged runtime, stage by stage.

Each (size, memory budget) runs in its own process (peak RSS its own): DTU scan37_full's first view and
its two best sources, brought to the size with their cameras (``bench_runtime.views_at``), D=192, N=3,
the runtime's default backend and precision (``auto``).  It prints per run: the tile plan (tiles,
window, total window area over the depth map's, i.e. the head's work with the margins, and the cost
volume built over the map's: the windows' shared strips are moved, not built again), seconds in the
feature stage, the NumPy cost volume (moving the shared strips included), the head, the refinement and
in total (one warm-up run, then the median of ``--repeats``), peak RSS against the memory estimate, and
the per-pixel cost over 640x512's, in wall time and in CPU time (user + system of the process, all its
threads: on a shared machine the wall time follows the other jobs' load, the CPU time much less).

    python bench/bench_large.py --sizes 640x512,2400x1568 --budgets default,8 --threads 2

``--head-windows 96x64,160x128,336x232`` times the head stage alone on windows of those sizes (a random
volume, D of the model; one compile-and-warm-up run, then the median of ``--repeats``, at least 2) and
prints wall and CPU nanoseconds per window voxel: what a voxel of the head costs as windows grow.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from record import DATA  # the data sets' folder: $M3VSNET_DATA (docs/data.md)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
DEFAULT_SCENE = DATA / "dtu" / "scan37_full"


def worker(size: tuple[int, int], budget: float | None, threads: int, repeats: int, scene: str | None,
           model_path: str | None, backend: str, precision: str) -> dict:
    """One view at ``size`` with ``budget`` GiB: the plan, the stage seconds and the peak memory."""
    import resource

    from bench_runtime import views_at

    from m3vsnet.runtime.engine import tiling
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.inputs import network_inputs
    from m3vsnet.runtime.engine.memory import GIB, estimate_view_memory, memory_budget, peak_rss

    width, height = size
    images, cams = views_at(width, height, 3, scene)
    estimator = DepthEstimator(model_path, threads=threads, max_memory=budget, backend=backend, precision=precision)
    model = estimator.model
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(model.info.depth_num),
                           model.info.image_mean, model.info.image_std)
    tile = estimator.plan_tile(width, height, 3)
    map_w, map_h = width // 4, height // 4
    plan = tiling.plan_tiles(map_w, map_h, tile)
    window = (plan[0].window.width, plan[0].window.height)
    spent: dict[str, float] = {}

    def cpu() -> float:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime

    def timed(name, function):
        def wrapper(*args, **kwargs):
            started, used = time.perf_counter(), cpu()
            try:
                return function(*args, **kwargs)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - started
                spent[f"cpu_{name}"] = spent.get(f"cpu_{name}", 0.0) + cpu() - used
        return wrapper

    model.run_features = timed("features", model.run_features)
    model.run_head = timed("head", model.run_head)
    model.run_refine = timed("refine", model.run_refine)
    tiling.variance_volume = timed("volume", tiling.variance_volume)
    tiling.shift_volume = timed("volume", tiling.shift_volume)
    runs = []
    for index in range(repeats + 1):
        spent.clear()
        started, used = time.perf_counter(), cpu()
        model.run(**feeds, tile=tile)
        runs.append({"total": time.perf_counter() - started, "cpu_total": cpu() - used, **spent})
    timed_runs = runs[1:] or runs
    stages = {key: float(np.median([r.get(key, 0.0) for r in timed_runs])) for key in runs[0]}
    estimate = estimate_view_memory(width, height, model.info.depth_num, 3, 4, None if tile is None else window,
                                    staged=True)
    planned = estimator.planned_budget if budget is None else None   # the default plan's budget may exceed 4 GiB
    return {"size": f"{width}x{height}", "budget_gib": (planned or memory_budget(budget)) / GIB, "tile": tile,
            "tiles": len(plan), "window": window,
            "work": len(plan) * window[0] * window[1] / (map_w * map_h), "volume_work": tiling.volume_work(plan),
            "seconds": stages,
            "first_run": runs[0]["total"], "peak_gib": peak_rss() / GIB, "estimate_gib": estimate.bytes / GIB,
            "pixels": width * height, "network": estimator.describe_run()}


def head_windows(windows: list[tuple[int, int]], threads: int, repeats: int, model_path: str | None, backend: str,
                 precision: str) -> None:
    """The head alone per window size: wall and CPU (user + system) nanoseconds per window voxel."""
    import resource

    from m3vsnet.runtime.engine.costvolume import Window
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.tiling import window_inverse_intrinsics

    def cpu() -> float:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime

    estimator = DepthEstimator(model_path, threads=threads, backend=backend, precision=precision)
    model, depth_num = estimator.model, estimator.info.depth_num
    rng = np.random.default_rng(0)
    values = np.linspace(425.0, 935.0, depth_num, dtype=np.float32)[None]
    intrinsic = np.array([[500.0, 0, 300], [0, 500, 200], [0, 0, 1]])
    print(f"{estimator.describe_run()}; load {os.getloadavg()[0]:.2f}\n")
    print("| window | voxels (M) | wall ns / voxel | CPU ns / voxel |\n|---|---|---|---|")
    for width, height in windows:
        volume = np.abs(rng.standard_normal((depth_num + 2, height, width, 32), dtype=np.float32)) * 0.1
        volume[0] = volume[-1] = 0.0
        guide = rng.random((1, 3, height, width), dtype=np.float32)
        inverse = window_inverse_intrinsics(intrinsic, Window(0, 0, width, height))
        walls, cpus = [], []
        for index in range(max(2, repeats) + 1):
            wall, used = time.perf_counter(), cpu()
            model.run_head(volume, values, inverse, guide)
            if index:                                   # the first run compiles the window's shape
                walls.append(time.perf_counter() - wall)
                cpus.append(cpu() - used)
        voxels = depth_num * width * height
        print(f"| {width}x{height} | {voxels / 1e6:.2f} | {np.median(walls) / voxels * 1e9:.0f} | "
              f"{np.median(cpus) / voxels * 1e9:.0f} |", flush=True)
        del volume


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="640x512,2400x1568")
    parser.add_argument("--budgets", default="default", help="comma-separated GiB or 'default', for sizes after the first")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--model", default=None)
    parser.add_argument("--scene", default=str(DEFAULT_SCENE) if DEFAULT_SCENE.is_dir() else None)
    parser.add_argument("--head-windows", default=None, help="comma-separated WxH: time the head alone on these windows")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.head_windows:
        windows = [tuple(int(v) for v in w.split("x")) for w in args.head_windows.split(",")]
        head_windows(windows, args.threads, args.repeats, args.model, args.backend, args.precision)
        return 0
    if args.worker:
        size, budget = args.worker.split("@")
        result = worker(tuple(int(v) for v in size.split("x")), None if budget == "default" else float(budget),
                        args.threads, args.repeats, args.scene, args.model, args.backend, args.precision)
        print(json.dumps(result))
        return 0
    sizes = args.sizes.split(",")
    jobs = [(sizes[0], "default")] + [(s, b) for s in sizes[1:] for b in args.budgets.split(",")]
    results = []
    load = [f"{os.getloadavg()[0]:.2f}"]
    for size, budget in jobs:
        cmd = [sys.executable, __file__, "--worker", f"{size}@{budget}", "--threads", str(args.threads),
               "--repeats", str(args.repeats), "--backend", args.backend, "--precision", args.precision]
        cmd += ["--scene", args.scene] if args.scene else []
        cmd += ["--model", args.model] if args.model else []
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        if proc.returncode != 0:
            print(f"{size} @ {budget}: failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}", file=sys.stderr)
            continue
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        load.append(f"{os.getloadavg()[0]:.2f}")
        print(f"{size} @ {budget}: {results[-1]['seconds']}", file=sys.stderr)
    if not results:
        return 1
    base = results[0]
    per_pixel = base["seconds"]["total"] / base["pixels"]
    per_pixel_cpu = base["seconds"]["cpu_total"] / base["pixels"]
    print(f"\n{base['network']}; {args.threads} threads; 1-minute load average before and after each run: "
          f"{', '.join(load)}\n")
    print("| input | budget GiB | tiles (window) | head work / map | volume work / map | features s | cost volume s "
          "| head s | refinement s | total s | per-pixel cost / 640x512's | CPU s: volume, head, total "
          "| per-pixel CPU / 640x512's | peak GiB (estimate) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        s = r["seconds"]
        ratio = s["total"] / r["pixels"] / per_pixel
        cpu_ratio = s["cpu_total"] / r["pixels"] / per_pixel_cpu
        cpus = f"{s.get('cpu_volume', 0):.2f}, {s.get('cpu_head', 0):.2f}, {s['cpu_total']:.2f}"
        print(f"| {r['size']} | {r['budget_gib']:.1f} | {r['tiles']} ({r['window'][0]}x{r['window'][1]}) | "
              f"{r['work']:.2f} | {r['volume_work']:.2f} | {s.get('features', 0):.2f} | {s.get('volume', 0):.2f} | {s.get('head', 0):.2f} | "
              f"{s.get('refine', 0):.2f} | {s['total']:.2f} | {ratio:.2f} | {cpus} | {cpu_ratio:.2f} | {r['peak_gib']:.2f} ({r['estimate_gib']:.2f}) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
