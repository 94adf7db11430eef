"""``m3vsnet infer SCENE --model M --out OUT``: depth and confidence maps of a scene (torch-free)."""

from __future__ import annotations

import argparse
import json
import sys


def _view_list(text: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--only expects comma-separated view ids, not {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", help="MVSNet-layout scene folder (images/, cams/, pair.txt)")
    parser.add_argument("--model", default=None, help="exported ONNX model (default: the bundled model)")
    parser.add_argument("--out", required=True, help="output folder (depth/, confidence/, cams/, images/, "
                                                     "preview/, pair.txt are written into it)")
    parser.add_argument("--views", type=int, default=None, metavar="N",
                        help="views per depth map, reference included (default: the model's, or 3)")
    parser.add_argument("--depth-num", type=int, default=None, metavar="D",
                        help="expected number of depth hypotheses (an error if the model has another)")
    parser.add_argument("--max-side", type=int, default=None, metavar="S",
                        help="shrink images so that their longer side is at most S pixels")
    parser.add_argument("--inverse-depth", action="store_true",
                        help="sample the depth range uniformly in inverse depth (open scenes)")
    parser.add_argument("--resize", action="store_true",
                        help="resize to a multiple of 32 instead of cropping the remainder")
    parser.add_argument("--depth-line", choices=("auto", "interval", "minmax"), default="auto",
                        help="how to read a 2-number depth line of the cam files")
    parser.add_argument("--only", type=_view_list, default=None, metavar="IDS",
                        help="comma-separated reference view ids to run (default: all)")
    parser.add_argument("--resume", action="store_true", help="skip views whose outputs are complete")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: physical cores)")
    parser.add_argument("--max-memory", type=float, default=None, metavar="GIB",
                        help="memory budget of a view in GiB (default: what is available)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.inference import InferOptions, infer_scene

    options = InferOptions(model=args.model, num_views=args.views, depth_num=args.depth_num,
                           max_side=args.max_side, inverse_depth=args.inverse_depth, resume=args.resume,
                           views=args.only, threads=args.threads, max_memory=args.max_memory,
                           depth_line=args.depth_line, resize_mode="resize" if args.resize else "crop",
                           progress=not args.no_progress)
    summary = infer_scene(args.scene, args.out, options)
    print(summary.format(), file=sys.stderr)
    print(json.dumps(summary.as_dict()))
    return 0
