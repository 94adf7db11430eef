"""Per-pixel cost of large views against 640x512 through the staged runtime, stage by stage.

Each (size, memory budget) runs in its own process (peak RSS its own): DTU scan37_full's first view and
its two best sources, brought to the size with their cameras (``bench_runtime.views_at``), D=192, N=3,
the runtime's default backend and precision (``auto``).  It prints per run: the tile plan (tiles,
window, total window area over the depth map's, i.e. the head's work with the margins, and the cost
volume built over the map's: the windows' shared strips are moved, not built again), seconds in the
feature stage, the NumPy cost volume (moving the shared strips included), the head, the refinement and
in total (one warm-up run,
then the median of ``--repeats``), peak RSS against the memory estimate, and the per-pixel cost over
640x512's.

    python bench/bench_large.py --sizes 640x512,2400x1568 --budgets default,8 --threads 2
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
DEFAULT_SCENE = REPO.parent / "shared" / "data" / "dtu" / "scan37_full"


def worker(size: tuple[int, int], budget: float | None, threads: int, repeats: int, scene: str | None,
           model_path: str | None, backend: str, precision: str) -> dict:
    """One view at ``size`` with ``budget`` GiB: the plan, the stage seconds and the peak memory."""
    from bench_runtime import views_at

    from m3vsnet.runtime import tiling
    from m3vsnet.runtime.inference import DepthEstimator, network_inputs
    from m3vsnet.runtime.memory import GIB, estimate_view_memory, memory_budget, peak_rss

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

    def timed(name, function):
        def wrapper(*args, **kwargs):
            started = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - started
        return wrapper

    model.run_features = timed("features", model.run_features)
    model.run_head = timed("head", model.run_head)
    model.run_refine = timed("refine", model.run_refine)
    tiling.variance_volume = timed("volume", tiling.variance_volume)
    tiling.shift_volume = timed("volume", tiling.shift_volume)
    runs = []
    for index in range(repeats + 1):
        spent.clear()
        started = time.perf_counter()
        model.run(**feeds, tile=tile)
        runs.append({"total": time.perf_counter() - started, **spent})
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
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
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
    print(f"\n{base['network']}; {args.threads} threads; 1-minute load average before and after each run: "
          f"{', '.join(load)}\n")
    print("| input | budget GiB | tiles (window) | head work / map | volume work / map | features s | cost volume s "
          "| head s | refinement s | total s | per-pixel cost / 640x512's | peak GiB (estimate) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        s = r["seconds"]
        ratio = s["total"] / r["pixels"] / per_pixel
        print(f"| {r['size']} | {r['budget_gib']:.1f} | {r['tiles']} ({r['window'][0]}x{r['window'][1]}) | "
              f"{r['work']:.2f} | {r['volume_work']:.2f} | {s.get('features', 0):.2f} | {s.get('volume', 0):.2f} | {s.get('head', 0):.2f} | "
              f"{s.get('refine', 0):.2f} | {s['total']:.2f} | {ratio:.2f} | {r['peak_gib']:.2f} ({r['estimate_gib']:.2f}) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
