"""The options that choose a video's keyframes (``reconstruct``, ``convert``, ``info``, ``adapt``)."""

from __future__ import annotations

import argparse

from m3vsnet.runtime.sources.keyframes import DEFAULT_MAX_FRAMES, MIN_KEYFRAMES, SelectionRule


def add_keyframe_arguments(parser: argparse.ArgumentParser) -> None:
    """``--frames N`` and ``--every K``."""
    from m3vsnet.runtime.cli.argtypes import int_range, positive_int

    parser.add_argument("--frames", type=int_range(MIN_KEYFRAMES), default=DEFAULT_MAX_FRAMES, metavar="N",
                        help=f"a video input: at most N keyframes (default {DEFAULT_MAX_FRAMES}), chosen by "
                             "sharpness and motion (docs/layouts.md)")
    parser.add_argument("--every", type=positive_int, metavar="K",
                        help="a video input: every K-th frame instead (0, K, 2K, ...; at most --frames)")


def keyframe_rule(args: argparse.Namespace) -> SelectionRule:
    """The :class:`SelectionRule` of the parsed options."""
    return SelectionRule(max_frames=args.frames, every=args.every)
