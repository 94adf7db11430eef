"""``m3vsnet infer SCENE --model M --out OUT``: depth and confidence maps of a scene (torch-free).

``--method planesweep`` uses the classical baseline (:mod:`m3vsnet.runtime.engine.planesweep`) instead of a
model: same outputs, same view selection, same grid.
"""

from __future__ import annotations

import argparse
import json
import sys

from m3vsnet.runtime.cli.argtypes import existing_dir, int_range, odd_positive_int, output_dir, positive_int
from m3vsnet.runtime.cli.options import add_inference_options, add_output_options
from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
from m3vsnet.runtime.engine.planesweep import DEFAULT_WINDOW, PlaneSweepEstimator
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM
from m3vsnet.runtime.runs.guard import check_output_folder, check_run_of_scene
from m3vsnet.runtime.runs.ownership import RUN_KIND


def view_list(text: str) -> list[int]:
    """``"0,3,5"`` to ``[0, 3, 5]``: distinct view ids of at least 0, at least one."""
    try:
        ids = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expects comma-separated view ids, not {text!r}") from None
    if not ids:
        raise argparse.ArgumentTypeError("expects at least one view id")
    if min(ids) < 0:
        raise argparse.ArgumentTypeError(f"view ids are at least 0, not {min(ids)}")
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"lists view{'s' if len(repeated) > 1 else ''} "
                                         f"{', '.join(map(str, repeated))} more than once")
    return ids


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=existing_dir("scene folder"),
                        help="scene folder: MVSNet layout (images/, cams/, pair.txt), IDR / NeuS (image/, "
                             "cameras.npz) or NeRF (transforms.json)")
    parser.add_argument("--method", choices=("model", "planesweep"), default="model",
                        help="depth from the learned model (default) or from the classical plane-sweep "
                             "baseline (NCC, winner-take-all; needs no model)")
    parser.add_argument("--out", required=True, type=output_dir,
                        help="output folder (depth/, confidence/, cams/, images/, preview/, pair.txt, "
                             "settings.json are written into it)")
    parser.add_argument("--depth-num", type=int_range(2), default=None, metavar="D",
                        help="expected number of depth hypotheses (an error if the model has another); "
                             "with --method planesweep: the number of planes (default 192)")
    parser.add_argument("--resize", action="store_true",
                        help="resize to a multiple of 32 instead of cropping the remainder")
    parser.add_argument("--depth-line", choices=("auto", "interval", "minmax"), default="auto",
                        help="how to read a 2-number depth line of the cam files (default auto)")
    parser.add_argument("--only", type=view_list, default=None, metavar="IDS",
                        help="comma-separated reference view ids to run (default: all)")
    parser.add_argument("--window", type=odd_positive_int, default=None, metavar="W",
                        help="--method planesweep: side of the NCC window in depth-map pixels (odd, default 5)")
    parser.add_argument("--best-k", type=positive_int, default=None, metavar="K",
                        help="--method planesweep: average the best K sources' NCC (default: all sources)")
    add_inference_options(parser)
    add_output_options(parser, helps={"resume": "skip views whose outputs are complete and were made with the same "
                                                "settings (other settings: every view is redone)"})


def run(args: argparse.Namespace) -> int:
    options = InferOptions(model=args.model, num_views=args.num_views, depth_num=args.depth_num,
                           max_side=args.max_side, depth_sampling=args.depth_sampling, resume=args.resume,
                           views=args.only, threads=args.threads, max_memory=args.max_memory, tile=args.tile,
                           depth_line=args.depth_line, resize_mode="resize" if args.resize else "crop",
                           progress=not args.quiet, backend=args.backend, precision=args.precision,
                           masks=not args.no_masks)
    estimator = None
    if args.method == "planesweep":
        if args.model is not None:
            raise InputError("--model is not used by --method planesweep", args.model)
        if args.tile is not None:
            raise InputError("--tile belongs to the network (--method model)")
        if (args.backend, args.precision) != ("auto", "auto"):
            raise InputError("--backend and --precision belong to the network (--method model)")
        estimator = PlaneSweepEstimator(depth_num=args.depth_num or DEFAULT_DEPTH_NUM, window=args.window or DEFAULT_WINDOW,
                                        best_k=args.best_k, depth_sampling=args.depth_sampling,
                                        max_side=args.max_side, max_memory=args.max_memory,
                                        resize_mode=options.resize_mode)
    elif args.window is not None or args.best_k is not None:
        raise InputError("--window and --best-k belong to --method planesweep")
    check_output_folder(args.out, RUN_KIND, [args.scene])
    check_run_of_scene(args.out, args.scene)
    summary = infer_scene(args.scene, args.out, options, estimator=estimator)
    print(summary.format(), file=sys.stderr)
    print(json.dumps(summary.as_dict()))
    return 0
