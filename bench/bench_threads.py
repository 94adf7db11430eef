"""One DepthEstimator shared by threads: time and peak memory of 4 views run one after another and at once.

    python bench/record.py --out bench/results/estimator_threads.json --json DIR/estimator_threads.json -- \
        python bench/bench_threads.py --out DIR --size 640x512 --calls 4

Per backend, each in a fresh process (its own peak memory): the estimator (the bundled model, fp32) is made,
one view is run to compile and warm it, then ``--calls`` views of a synthetic scene run serially, then the
same views from as many threads at once; records the wall times, the process's peak resident memory after
each phase, and whether the threads' depth maps equal the serial ones bit for bit.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(scene_dir: Path, backend: str, calls: int, threads: int) -> dict:
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.layouts.scenes import read_scene

    scene = read_scene(scene_dir)
    requests = []
    for ref in list(scene.views)[:calls]:
        views = [scene.views[i] for i in [ref, *scene.sources(ref, 2)]]
        requests.append(([v.read_image() for v in views], [v.cam for v in views]))
    estimator = DepthEstimator(None, threads=threads, backend=backend, precision="fp32")
    estimator.estimate(*requests[0])  # compiled and warm
    warm = peak_mib()
    started = time.perf_counter()
    serial = [estimator.estimate(*r).depth for r in requests]
    serial_seconds, serial_peak = time.perf_counter() - started, peak_mib()
    started = time.perf_counter()
    with ThreadPoolExecutor(calls) as pool:
        together = list(pool.map(lambda r: estimator.estimate(*r).depth, requests))
    return {"backend": backend, "calls": calls, "threads_per_call": threads, "serial_seconds": round(serial_seconds, 2),
            "threaded_seconds": round(time.perf_counter() - started, 2), "peak_mib_warm": round(warm),
            "peak_mib_serial": round(serial_peak), "peak_mib_threaded": round(peak_mib()),
            "same_bytes": all(a.tobytes() == b.tobytes() for a, b in zip(serial, together))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True,
                        help="scratch folder; the result is OUT/estimator_threads.json")
    parser.add_argument("--size", default="640x512")
    parser.add_argument("--calls", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1, help="the estimator's threads (per call)")
    parser.add_argument("--backends", default="onnxruntime,openvino")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # a backend, measured in this process
    args = parser.parse_args(argv)
    scene_dir = args.out / "scene"
    if args.one:
        print(json.dumps(measure(scene_dir, args.one, args.calls, args.threads)))
        return 0
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    width, height = (int(v) for v in args.size.split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    if not scene_dir.is_dir():
        make_synthetic_scene(scene_dir, seed=1000, kind="heightfield", width=width, height=height,
                             num_views=max(args.calls, 3))
    results = []
    for backend in args.backends.split(","):
        done = subprocess.run([sys.executable, __file__, "--out", str(args.out), "--calls", str(args.calls),
                               "--threads", str(args.threads), "--one", backend], capture_output=True, text=True,
                              check=True)
        results.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(results[-1]), flush=True)
    (args.out / "estimator_threads.json").write_text(json.dumps({"size": args.size, "runs": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
