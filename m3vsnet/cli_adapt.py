"""``m3vsnet adapt``: fine-tune a model on the scene to reconstruct, without ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from m3vsnet.adaptation import (DEFAULT_EVALUATIONS, DEFAULT_LR, DEFAULT_PSEUDO_WEIGHT, DEFAULT_STEPS, FINAL_LR_RATIO,
                                LOSS_VIEWS, adapt)
from m3vsnet.runtime.cli.argtypes import (existing_file, existing_path, int_range, multiple_of, nonnegative_float,
                                          nonnegative_int, output_file, positive_float, positive_int, size_wxh)
from m3vsnet.runtime.cli.options import add_inference_options, add_output_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = (
        "What it is worth (docs/benchmarks.md, 'Self-training ablation'): on the real DTU two-view sample 60 steps "
        "of the unsupervised loss lifted the bundled model past the plane sweep, and rounds with --pseudo-method "
        "both added a little within 4 and 8 mm (but lost within 2 mm on a synthetic scene), while 400 steps at a "
        "constant rate drifted below the start. The scene loss that picks the exported step is not a safe judge "
        "of depth on its own: on a wide indoor walk with sensor depth the loss fell while the depth got worse, "
        "and self-training rounds only held it level. There adaptation is not known to help: check the depth of "
        "the adapted model (or keep the bundled one) before relying on it.")
    parser.add_argument("scene", type=existing_path, help="MVSNet-layout scene, COLMAP project or folder of photos")
    parser.add_argument("--out", type=output_file, required=True, metavar="MODEL.onnx", help="the adapted, exported model")
    parser.add_argument("--from", dest="checkpoint", type=existing_file("checkpoint file"), metavar="CKPT",
                        help="checkpoint to start from (default: the bundled model's)")
    limit = parser.add_mutually_exclusive_group()
    limit.add_argument("--steps", type=positive_int, default=0,
                       help=f"training steps (default {DEFAULT_STEPS} when --minutes is not given)")
    limit.add_argument("--minutes", type=positive_float, default=0.0, help="train for this many minutes")
    parser.add_argument("--size", type=size_wxh, default=(160, 128), metavar="WxH",
                        help="training window at the images' own scale (default 160x128)")
    parser.add_argument("--depth-num", type=multiple_of(8, 8), default=192, help="D of the training and the export (default 192)")
    parser.add_argument("--views", type=int_range(2), default=3, dest="num_views",
                        help="views per sample, reference included (default 3)")
    parser.add_argument("--lr", type=positive_float, default=DEFAULT_LR,
                        help=f"first learning rate, decayed along a cosine to {FINAL_LR_RATIO:g}x of it at the last "
                             f"step, with fresh Adam moments (default {DEFAULT_LR:g})")
    add_inference_options(parser, "max_side", "depth_sampling", helps={
        "max_side": "shrink the views to this longer side before cutting the training windows: the scale of "
                    "inference with --max-side S (default: the images' own scale)"})
    parser.add_argument("--eval-every", type=positive_int, default=0, metavar="K",
                        help=f"measure the scene loss every K steps on windows covering the whole of {LOSS_VIEWS} "
                             f"views' images, and export the lowest-loss weights, not the last (default: "
                             f"{DEFAULT_EVALUATIONS} measurements in the run)")
    parser.add_argument("--work", type=Path, help="run folder (default: OUT with the suffix .adapt)")
    parser.add_argument("--threads", type=positive_int, default=0, help="torch threads (default: torch's choice)")
    parser.add_argument("--bf16", action="store_true",
                        help="bfloat16 autocast where the CPU has AMX/AVX512-BF16 (faster; adapted less on DTU)")
    parser.add_argument("--int8", action="store_true",
                        help="also store an int8 head in the adapted model, for --precision int8 (about 20 s more)")
    parser.add_argument("--pseudo-rounds", type=nonnegative_int, default=0, metavar="R",
                        help="split the steps into R rounds of self-training: each first labels the scene's views "
                             "with the current model where they are multi-view consistent, then trains on those "
                             "labels beside the unsupervised loss (default 0: none)")
    parser.add_argument("--pseudo-label-weight", type=nonnegative_float, default=DEFAULT_PSEUDO_WEIGHT, metavar="W",
                        help=f"weight of the pseudo-label term in those rounds (default {DEFAULT_PSEUDO_WEIGHT:g})")
    parser.add_argument("--pseudo-method", choices=("model", "planesweep", "both"), default="model",
                        help="what makes the labels of those rounds: the current model, the plane sweep, or both "
                             "where they agree (default model)")
    parser.add_argument("--exporter", choices=("auto", "dynamo", "torchscript"), default=None,
                        help="torch.onnx exporter of the adapted model (default torchscript: a fifth of dynamo's "
                             "time, measured; auto: dynamo, falling back to TorchScript; both are verified)")
    parser.add_argument("--resume", action="store_true", help="continue the run in the work folder")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    add_output_options(parser, "quiet")


def run(args: argparse.Namespace) -> int:
    adapt(args.scene, args.out, checkpoint=args.checkpoint, steps=args.steps, minutes=args.minutes,
          size=args.size, depth_num=args.depth_num, num_views=args.num_views, lr=args.lr,
          resume=args.resume, work_dir=args.work, threads=args.threads, bf16=args.bf16, int8=args.int8,
          progress=not args.quiet, pseudo_rounds=args.pseudo_rounds, pseudo_label_weight=args.pseudo_label_weight,
          pseudo_method=args.pseudo_method, exporter=args.exporter, overwrite=args.overwrite, max_side=args.max_side,
          depth_sampling=args.depth_sampling, eval_every=args.eval_every)
    return 0
