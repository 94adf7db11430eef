"""Loss ablations: short fine-tuning runs that differ in one loss or precision switch.

Every variant starts from the same checkpoint (the bundled one by default), trains the same number of
steps on the same data in the same order (seed 0) at a constant learning rate, and is validated on
the same held-out windows with ground truth (all of them).  One ``m3vsnet train`` per variant, run
one after the other; a variant whose run folder is complete is read back instead of run again.

    python bench/loss_ablation.py --data DATA-mixed --val-data DATA-val --steps 400 \\
        --out runs/ablation --json bench/results/loss_ablation.json

Variants: ``baseline`` (the recipe: pixel-wise terms on the 1/4 depth grid, sources summed,
bfloat16 autocast), ``input-res`` (pixel-wise terms at the input resolution), ``min-source`` (per
pixel, the best source), ``fp32`` (no autocast).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "training" / "configs" / "default_model_mixed.json"
VARIANTS = {
    "baseline": [],
    "input-res": ["--pixel-loss-resolution", "input"],
    "min-source": ["--source-aggregation", "min"],
    "fp32": ["--no-bf16"],
}


def run_variant(name: str, args: argparse.Namespace) -> dict:
    """Train one variant (unless complete) and return its first and last validation rows and its time."""
    out = Path(args.out) / name
    rows = read_validation(out)
    seconds = None
    if not rows or int(rows[-1]["step"]) < args.steps:
        command = [sys.executable, "-m", "m3vsnet", "train", "--config", str(RECIPE), "--data", args.data,
                   "--val-data", args.val_data, "--out", str(out), "--init-from", args.init,
                   "--max-steps", str(args.steps), "--steps-per-epoch", str(args.steps), "--epochs", "1",
                   "--lr", str(args.lr), "--val-max-samples", "0", "--threads", str(args.threads),
                   "--checkpoint-every", str(args.steps), "--no-epoch-checkpoints", "--quiet",
                   *VARIANTS[name]]
        if (out / "last.pt").is_file():
            command.append("--resume")
        print(f"[{name}] {' '.join(command[2:])}", flush=True)
        start = time.perf_counter()
        subprocess.run(command, check=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        seconds = time.perf_counter() - start
        rows = read_validation(out)
    return {"variant": name, "flags": VARIANTS[name], "start": rows[0], "end": rows[-1],
            "wall_s": seconds, "s_per_step": seconds / args.steps if seconds else None}


def read_validation(run: Path) -> list[dict]:
    """The run's validation.csv rows (empty when there is none)."""
    path = run / "validation.csv"
    if not path.is_file():
        return []
    with path.open() as handle:
        return list(csv.DictReader(handle))


def table(results: list[dict], steps: int) -> str:
    """Markdown table: within 2/4/8 mm and mean absolute error before and after, and the loss."""
    lines = [f"| variant | within 2 / 4 / 8 mm after {steps} steps | mean abs err (mm) | s / step |",
             "|---|---|---|---|"]
    start = results[0]["start"]
    lines.append(f"| start (the checkpoint) | {pct(start)} | {float(start['mae']):.2f} | - |")
    for result in results:
        end = result["end"]
        speed = f"{result['s_per_step']:.2f}" if result["s_per_step"] else "-"
        lines.append(f"| {result['variant']} | {pct(end)} | {float(end['mae']):.2f} | {speed} |")
    return "\n".join(lines)


def pct(row: dict) -> str:
    return " / ".join(f"{100 * float(row[key]):.1f}" for key in ("within_2", "within_4", "within_8"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="training data (the recipe's stage-3 folder of scenes)")
    parser.add_argument("--val-data", required=True, help="validation scenes with ground truth")
    parser.add_argument("--init", default=str(ROOT / "training" / "configs" / "default_model.pt"),
                        help="checkpoint every variant starts from (default: the bundled one)")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--lr", type=float, default=2.5e-4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {list(VARIANTS)}")
    parser.add_argument("--out", required=True, help="folder of the variants' run folders")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args()
    names = [name.strip() for name in args.variants.split(",") if name.strip()]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    results = [run_variant(name, args) for name in names]
    print(table(results, args.steps))
    if args.json:
        Path(args.json).write_text(json.dumps({"steps": args.steps, "lr": args.lr, "init": args.init,
                                               "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
