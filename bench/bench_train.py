"""Seconds per training step and peak memory of M3VSNet training (not a test).

Each configuration runs in its own subprocess (so peak memory is that configuration's alone):
random images with a real camera rig (the DTU-like plane rig of the tests is not needed for
timing), the full multi-metric loss (feature-wise term only when VGG16 weights are installed),
forward + backward + Adam step.  Peak memory: the subprocess's ``ru_maxrss`` (CPU) or
``torch.cuda.max_memory_allocated`` (GPU).

    python bench/bench_train.py                       # the small and the paper's configuration
    python bench/bench_train.py --configs 640x512x192x3 --steps 2
    python bench/bench_train.py --configs 160x128x192x3,160x128x192x3:bf16,160x128x192x3:bf16+input --rounds 3

A configuration ``WxHxDxN`` may carry options after a colon, joined by ``+``: ``bf16`` (bfloat16
autocast of the 2D and 3D convolutions, as ``--bf16`` in training) and ``input`` (the pixel-wise loss
terms at the input resolution).  ``--rounds R`` runs the whole list R times in turn (alternating, so a
machine's slow spell hits every configuration alike) and reports each configuration's median.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

CONFIGS = ("128x96x16x3", "320x256x48x3", "640x512x192x3")
OPTIONS = ("bf16", "input")


def parse_spec(spec: str) -> tuple[tuple[int, int, int, int], set[str]]:
    """``WxHxDxN[:opt+opt]`` -> the four numbers and the option names."""
    dims, _, options = spec.partition(":")
    names = {name for name in options.split("+") if name}
    unknown = names - set(OPTIONS)
    if unknown:
        raise SystemExit(f"{spec}: unknown option(s) {sorted(unknown)}; known: {list(OPTIONS)}")
    width, height, depth_num, views = (int(v) for v in dims.split("x"))
    return (width, height, depth_num, views), names


def run_one(spec: str, steps: int, device: str, threads: int, feature: bool) -> dict:
    """Time ``steps`` training steps (after one warm-up step) of one ``WxHxDxN`` configuration."""
    import resource

    import numpy as np
    import torch

    from m3vsnet.training.config import TrainConfig
    from m3vsnet.training.geometry import network_inputs, normalise_images
    from m3vsnet.training.train import build_loss, build_model

    if threads:
        torch.set_num_threads(threads)
    (width, height, depth_num, views), options = parse_spec(spec)
    dev = torch.device(device)
    config = TrainConfig(width=width, height=height, depth_num=depth_num, num_views=views, feature_loss=feature,
                         bf16="bf16" in options, pixel_loss_resolution="input" if "input" in options else "depth")
    torch.manual_seed(0)
    model = build_model(config).to(dev).train()
    model.bf16 = config.bf16
    loss_fn = build_loss(config, dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    focal = 1.1 * width
    k = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    extrinsics = torch.eye(4).repeat(views, 1, 1)
    extrinsics[:, 0, 3] = torch.arange(views, dtype=torch.float32) * -40.0
    batch = {"images": torch.rand(1, views, 3, height, width), "intrinsics": k.repeat(1, views, 1, 1),
             "extrinsics": extrinsics[None], "depth_values": torch.linspace(425, 935, depth_num)[None]}
    batch = {key: value.to(dev) for key, value in batch.items()}

    def step() -> None:
        proj, inv_k = network_inputs(batch["intrinsics"], batch["extrinsics"])
        out = model(normalise_images(batch["images"]), proj, batch["depth_values"], inv_k)
        total, _ = loss_fn(batch["images"], batch["intrinsics"], batch["extrinsics"], out["depth"])
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()

    step()  # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(steps):
        started = time.perf_counter()
        step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - started)
    peak = torch.cuda.max_memory_allocated() if dev.type == "cuda" else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"config": spec, "device": str(dev), "threads": torch.get_num_threads(), "feature_loss": feature,
            "steps": steps, "seconds_per_step": float(np.median(times)), "peak_memory_gib": peak / 1024 ** 3}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated WxHxDxN (batch 1)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per configuration (after a warm-up)")
    parser.add_argument("--device", default="cuda" if _cuda() else "cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    parser.add_argument("--no-feature-loss", action="store_true", help="time without the VGG16 feature loss")
    parser.add_argument("--rounds", type=int, default=1, help="run the configuration list this many times in turn")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    feature = not args.no_feature_loss
    if feature:
        from m3vsnet.training.vgg import default_vgg16_path

        feature = default_vgg16_path().is_file()
    if args.one:
        print(json.dumps(run_one(args.one, args.steps, args.device, args.threads, feature)))
        return 0
    specs = args.configs.split(",")
    for spec in specs:
        parse_spec(spec)
    runs: dict[str, list[dict]] = {spec: [] for spec in specs}
    for _ in range(args.rounds):
        for spec in specs:
            command = [sys.executable, __file__, "--one", spec, "--steps", str(args.steps), "--device", args.device,
                       "--threads", str(args.threads)] + (["--no-feature-loss"] if not feature else [])
            done = subprocess.run(command, capture_output=True, text=True)
            if done.returncode != 0:
                print(f"{spec}: failed\n{done.stderr[-2000:]}", file=sys.stderr)
                continue
            runs[spec].append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(json.dumps(runs[spec][-1]), file=sys.stderr)
    medians = {spec: float(np.median([r["seconds_per_step"] for r in spec_runs]))
               for spec, spec_runs in runs.items() if spec_runs}
    base = medians.get(specs[0])
    print("| W x H | D | N | options | device | threads | feature loss | s / step (batch 1) | vs the first | "
          "peak memory (GiB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for spec, seconds in medians.items():
        (width, height, depth_num, views), options = parse_spec(spec)
        row = runs[spec][0]
        ratio = f"{seconds / base:.2f}" if base else "-"
        print(f"| {width} x {height} | {depth_num} | {views} | {'+'.join(sorted(options)) or '-'} | {row['device']} | "
              f"{row['threads']} | {'on' if row['feature_loss'] else 'off'} | {seconds:.2f} | {ratio} | "
              f"{max(r['peak_memory_gib'] for r in runs[spec]):.2f} |")
    return 0


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except ImportError:
        return False


if __name__ == "__main__":
    raise SystemExit(main())
