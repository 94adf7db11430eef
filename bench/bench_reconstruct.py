"""Whole ``m3vsnet reconstruct`` per view at 640x512, against the published network's eager forward.

Each timed run is a fresh process, as a user runs it:

* ``reconstruct BACKEND PRECISION``: ``m3vsnet reconstruct SCENE --only IDS --backend B --precision P
  --threads T --quiet``: loading the model, depth for every listed view (features, NumPy cost volume,
  head, refinement), writing the depth/confidence maps, fusion of the run and writing the cloud, its
  preview and the report; its wall time (process start to exit) over the number of views;
* ``eager``: the published network's forward, ``M3VSNet.forward`` under ``torch.inference_mode()``
  (``bench/bench_runtime.py``'s eager worker: the network only, median of ``--eager-repeats`` views
  after a warm-up), the same views, D and N, the same threads.

Each reconstruct runs twice, on the first ``--views`` ids and on the first ``--short-views`` of them: the
first gives the whole command's seconds per view (process start, model load and compile included),
the difference of the two over the views between gives the marginal cost of one more view, which is
what a long scene (DTU's 49 views) costs per view.  On a VM that backs memory lazily the first touch
of fresh memory is slow (measured here: 2 GB in 8-17 s after it was free for half a minute), which
falls on each process's first view and on the eager worker's warm-up, which is not timed.

The runs alternate for ``--rounds`` rounds so that the shared machine's slow spells fall on all of
them; medians over rounds are reported, and each reconstruct's depth agreement with onnxruntime fp32
(share of pixels within 0.1 %, mean absolute difference in mm).

    python bench/bench_reconstruct.py --views 10 --threads 2 --rounds 2 \\
        --variants onnxruntime:fp32,openvino:bf16
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from record import DATA  # the data sets' folder: $M3VSNET_DATA (docs/data.md)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCENE = DATA / "dtu" / "scan37_640"
DEFAULT_CHECKPOINT = REPO / "training" / "configs" / "default_model.pt"
DEFAULT_MODEL = REPO / "runtime" / "models" / "m3vsnet_d192.onnx"


def load_average() -> str:
    """The 1-minute load average (``os.getloadavg``)."""
    return f"{os.getloadavg()[0]:.2f}"


def run_reconstruct(scene: Path, out: Path, ids: list[int], backend: str, precision: str, threads: int,
                    model: Path, volume: str | None = None) -> dict:
    """One ``m3vsnet reconstruct`` process; its wall seconds and the stage times of its report."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "m3vsnet", "reconstruct", str(scene), "--out", str(out), "--model", str(model),
           "--only", ",".join(map(str, ids)), "--backend", backend, "--precision", precision,
           "--threads", str(threads), "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    if volume is not None:  # the cost volume's implementation (runtime/engine/warpkernel.py)
        env["M3VSNET_COST_VOLUME"] = volume
    started = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - started
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1][:120]}
    report = json.loads((out / scene.name / "report.json").read_text())
    return {"seconds": seconds, "stages": report["seconds"], "points": report["points"],
            "network": report["inference"].get("network"), "run": str(out / scene.name)}


def run_eager(scene: Path, threads: int, checkpoint: Path, model: Path, depth_num: int, num_views: int,
              repeats: int, work: Path) -> dict:
    """bench_runtime.py's eager worker at 640x512: seconds per view of the published forward."""
    cmd = [sys.executable, str(REPO / "bench" / "bench_runtime.py"), "--worker", "eager", "--size", "640x512",
           "--depth-num", str(depth_num), "--views", str(num_views), "--threads", str(threads),
           "--repeats", str(repeats), "--checkpoint", str(checkpoint), "--model", str(model),
           "--depth-out", str(work / "eager.npy"), "--scene", str(scene)]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1][:120]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def depth_agreement(run: Path, base: Path, ids: list[int]) -> tuple[float, float]:
    """Share of valid pixels within 0.1 % of ``base``'s depth, and the mean absolute difference."""
    from m3vsnet.runtime.formats.pfm import read_pfm

    within, diffs = [], []
    for view_id in ids:
        a = read_pfm(run / "depth" / f"{view_id:08d}.pfm").astype(np.float64)
        b = read_pfm(base / "depth" / f"{view_id:08d}.pfm").astype(np.float64)
        valid = b > 0
        diff = np.abs(a - b)[valid]
        within.append(diff <= 1e-3 * b[valid])
        diffs.append(diff)
    return float(np.mean(np.concatenate(within))), float(np.mean(np.concatenate(diffs)))


def variant_name(backend: str, precision: str, volume: str | None = None) -> str:
    """How a variant is named in the tables: ``BACKEND PRECISION`` (and the cost volume's path when asked)."""
    return f"{backend} {precision}" + (f", {volume} cost volume" if volume else "")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE, help="MVSNet-layout scene at 640x512")
    parser.add_argument("--views", type=int, default=10, help="reference views: the scene's first N ids")
    parser.add_argument("--short-views", type=int, default=5,
                        help="the shorter run's views, for the marginal cost per view (0: no shorter run)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--eager-repeats", type=int, default=2, help="timed eager views after a warm-up")
    parser.add_argument("--variants", default="onnxruntime:fp32,openvino:bf16",
                        help="comma-separated BACKEND:PRECISION[:VOLUME] (the first is the depth baseline); VOLUME "
                             "numpy runs the cost volume's NumPy path instead of the fused kernel")
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="the model's checkpoint (eager)")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="the exported model (reconstruct)")
    args = parser.parse_args()
    if not (args.scene / "pair.txt").is_file():
        print(f"error: {args.scene}: not an MVSNet-layout scene (no pair.txt)", file=sys.stderr)
        return 2

    from m3vsnet.runtime.engine.backends import BF16_FLAGS, cpu_flags, cpu_model_name
    from m3vsnet.runtime.engine.model import load_model
    from m3vsnet.runtime.formats.pairfile import read_pairs

    depth_num = load_model(args.model, threads=1, backend="onnxruntime").info.depth_num
    num_views = 3
    ids = sorted(read_pairs(args.scene / "pair.txt"))[:args.views]
    variants = [(v.split(":") + [None])[:3] for v in args.variants.split(",") if v]
    work = Path(tempfile.mkdtemp(prefix="m3vsnet-bench-reconstruct-"))
    loads = [load_average()]
    results: dict[str, list[dict]] = {}
    for round_index in range(args.rounds):
        eager = run_eager(args.scene, args.threads, args.checkpoint, args.model, depth_num, num_views,
                          args.eager_repeats, work)
        results.setdefault("eager", []).append(eager)
        print(f"round {round_index + 1} eager: {eager.get('seconds', eager.get('error'))}", file=sys.stderr)
        for backend, precision, volume in variants:
            name = variant_name(backend, precision, volume)
            folder = name.replace(" ", "-").replace(",", "")
            outcome = run_reconstruct(args.scene, work / folder, ids, backend, precision,
                                      args.threads, args.model, volume)
            if 0 < args.short_views < len(ids) and "seconds" in outcome:
                short = run_reconstruct(args.scene, work / f"{folder}-short", ids[:args.short_views],
                                        backend, precision, args.threads, args.model, volume)
                if "seconds" in short:
                    outcome["marginal"] = (outcome["seconds"] - short["seconds"]) / (len(ids) - args.short_views)
            results.setdefault(name, []).append(outcome)
            print(f"round {round_index + 1} {name}: {outcome.get('seconds', outcome.get('error'))} "
                  f"(marginal per view {outcome.get('marginal')})", file=sys.stderr)
        loads.append(load_average())

    def median(name: str, key: str = "seconds") -> float | None:
        values = [r[key] for r in results.get(name, []) if key in r]
        return float(np.median(values)) if values else None

    eager_seconds = median("eager")
    flags = [f for f in ("avx512f", "avx512_vnni", *BF16_FLAGS, "amx_int8", "amx_tile") if f in cpu_flags()]
    print(f"\nwhole `m3vsnet reconstruct` of {args.scene.name} at 640x512, {len(ids)} reference views "
          f"(ids {ids[0]}..{ids[-1]}), D={depth_num}, N={num_views}, {args.threads} threads, {args.rounds} round(s); "
          f"CPU {cpu_model_name()} ({os.cpu_count()} logical CPUs; flags {' '.join(flags) or 'none of avx512/amx'}); "
          f"1-minute load average at the start and after each round: {', '.join(loads)}\n")
    print(f"| what | s/view, whole reconstruct of {len(ids)} views | of which depth maps | fusion + writing | "
          f"/ eager forward | marginal s/view ({args.short_views} -> {len(ids)} views) | marginal / eager | "
          "depth within 0.1 % of onnxruntime fp32 | mean abs diff (mm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    if eager_seconds is not None:
        print(f"| published network, PyTorch eager forward (network only, after a warm-up) | {eager_seconds:.2f} | "
              f"- | - | 1.00 | - | - | - | - |")
    base_name = variant_name(*variants[0])
    base_run = next((Path(r["run"]) for r in results.get(base_name, []) if "run" in r), None)
    for variant in variants:
        name = variant_name(*variant)
        rounds = [r for r in results[name] if "seconds" in r]
        if not rounds:
            print(f"| reconstruct, {name} | {results[name][0].get('error')} | - | - | - | - | - | - | - |")
            continue
        per_view = median(name) / len(ids)
        infer = float(np.median([r["stages"].get("infer", 0.0) for r in rounds])) / len(ids)
        fuse = float(np.median([r["stages"].get("fuse", 0.0) for r in rounds])) / len(ids)
        ratio = f"{per_view / eager_seconds:.2f}" if eager_seconds else "-"
        agree = mean = "-"
        if base_run is not None and name != base_name:
            share, mean_diff = depth_agreement(Path(rounds[-1]["run"]), base_run, ids)
            agree, mean = f"{100 * share:.2f} %", f"{mean_diff:.3f}"
        elif name == base_name:
            agree, mean = "100 %", "0"
        marginal = median(name, "marginal")
        marginal_text = f"{marginal:.2f}" if marginal is not None else "-"
        marginal_ratio = f"{marginal / eager_seconds:.2f}" if marginal is not None and eager_seconds else "-"
        print(f"| reconstruct, {name} | {per_view:.2f} | {infer:.2f} | {fuse:.2f} | {ratio} | {marginal_text} | "
              f"{marginal_ratio} | {agree} | {mean} |")
    eager_rounds = results.get("eager", [])
    for name, rounds in results.items():
        per_round = [f"{r['seconds'] / (1 if name == 'eager' else len(ids)):.2f}" for r in rounds if "seconds" in r]
        marginals = [f"{r['marginal']:.2f}" for r in rounds if "marginal" in r]
        # each round's ratios to that round's eager forward (the machine's speed of the moment on both sides)
        ratios = [f"{r['seconds'] / len(ids) / e['seconds']:.2f}" + (f" (marginal {r['marginal'] / e['seconds']:.2f})"
                                                                     if "marginal" in r else "")
                  for r, e in zip(rounds, eager_rounds) if "seconds" in r and "seconds" in e] if name != "eager" else []
        print(f"\n{name}: s/view per round {', '.join(per_round)}" +
              (f"; marginal s/view per round {', '.join(marginals)}" if marginals else "") +
              (f"; / eager per round {', '.join(ratios)}" if ratios else "") +
              (f"; network line: {rounds[0].get('network')}" if rounds and rounds[0].get("network") else ""))
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
