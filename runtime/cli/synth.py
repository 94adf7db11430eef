"""``m3vsnet synth OUT --seed S``: render a synthetic scene with exact ground truth.

Writes an MVSNet-layout scene (``images/``, ``cams/``, ``pair.txt``) plus ``gt/`` (depth maps at
full and 1/4 resolution, masks, a point cloud, ``scene.json``); see
:mod:`m3vsnet.runtime.synthetic`.  The same arguments always give the same files.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from m3vsnet.runtime.cli.argtypes import add_alias, nonnegative_int, output_dir
from m3vsnet.runtime.synthetic import make_synthetic_scene

KINDS = ("object", "heightfield", "relief")  # kept equal to synthetic.KINDS by a test (no import here)
DEFAULT_SIZE = (640, 512)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=output_dir, help="output folder (new, empty, or a synthetic scene to replace)")
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="random seed: the same seed gives the same scene "
                                                          "(default: 0)")
    parser.add_argument("--kind", choices=KINDS, default=None,
                        help="geometry: an object on a ground plane, a height field or a wall with relief "
                             "(default: chosen by the seed)")
    parser.add_argument("--size", type=image_size, default=None, metavar="WxH",
                        help=f"image size in pixels (default: {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})")
    parser.add_argument("--width", type=int, default=None, help=argparse.SUPPRESS)   # older spellings of --size
    parser.add_argument("--height", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--rendered-views", type=int, default=10, dest="views", metavar="N",
                        help="number of calibrated views rendered (default: 10)")
    add_alias(parser, "--rendered-views", "--views")


def image_size(text: str) -> tuple[int, int]:
    """``WxH`` to ``(W, H)`` (the renderer checks the numbers and says what is wrong)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"the size must look like 640x512, not {text!r}") from None
    return width, height


def chosen_size(args: argparse.Namespace) -> tuple[int, int]:
    """``--size``, else the older ``--width`` / ``--height`` (each defaulting to :data:`DEFAULT_SIZE`'s)."""
    if args.size is not None:
        return args.size
    return (args.width if args.width is not None else DEFAULT_SIZE[0],
            args.height if args.height is not None else DEFAULT_SIZE[1])


def run(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    out = make_synthetic_scene(args.out, args.seed, args.kind, *chosen_size(args), args.views,
                               progress=sys.stderr.isatty())
    info = json.loads((out / "gt" / "scene.json").read_text(encoding="utf-8"))
    near, far = info["depth_seen"] or (0.0, 0.0)
    print(f"{out}: {info['kind']} scene, seed {info['seed']}, {info['num_views']} views of "
          f"{info['width']}x{info['height']}, depths {near:.1f}..{far:.1f} mm, "
          f"{info['points']} ground-truth points ({time.perf_counter() - start:.1f} s)")
    return 0
