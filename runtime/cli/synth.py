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

KINDS = ("object", "heightfield", "relief")  # kept equal to synthetic.KINDS by a test (no import here)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.runtime.cli.argtypes import nonnegative_int, output_dir

    parser.add_argument("out", type=output_dir, help="output folder (new, empty, or a synthetic scene to replace)")
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="random seed: the same seed gives the same scene "
                                                          "(default: 0)")
    parser.add_argument("--kind", choices=KINDS, default=None,
                        help="geometry: an object on a ground plane, a height field or a wall with relief "
                             "(default: chosen by the seed)")
    parser.add_argument("--width", type=int, default=640, help="image width in pixels (default: 640)")
    parser.add_argument("--height", type=int, default=512, help="image height in pixels (default: 512)")
    parser.add_argument("--views", type=int, default=10, help="number of calibrated views (default: 10)")


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    start = time.perf_counter()
    out = make_synthetic_scene(args.out, args.seed, args.kind, args.width, args.height, args.views,
                               progress=sys.stderr.isatty())
    info = json.loads((out / "gt" / "scene.json").read_text(encoding="utf-8"))
    near, far = info["depth_seen"] or (0.0, 0.0)
    print(f"{out}: {info['kind']} scene, seed {info['seed']}, {info['num_views']} views of "
          f"{info['width']}x{info['height']}, depths {near:.1f}..{far:.1f} mm, "
          f"{info['points']} ground-truth points ({time.perf_counter() - start:.1f} s)")
    return 0
