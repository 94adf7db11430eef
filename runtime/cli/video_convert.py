"""``m3vsnet convert VIDEO OUT``: a video's keyframes through structure from motion to an MVSNet-layout scene."""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path


def convert_video(args: argparse.Namespace) -> tuple[Path, list[tuple[str, str]]]:
    """The scene of the video ``args.colmap_dir`` at ``args.out`` (new or empty), built in a hidden folder beside
    it and renamed into place (a failure leaves nothing); the summary's rows about the video."""
    from m3vsnet.runtime.cli.keyframe_options import keyframe_rule
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.sources.video_scene import video_to_scene, write_strip

    if args.images is not None or args.alpha != 0.0:
        raise InputError("--images and --alpha are for COLMAP projects; a video's keyframes are undistorted by its "
                         "structure from motion", args.colmap_dir)
    final: Path = args.out
    partial = final.parent / f".{final.name}.partial"
    if partial.exists():
        shutil.rmtree(partial)
    try:
        result = video_to_scene(args.colmap_dir, partial, keyframe_rule(args), max_sources=args.max_sources,
                                depth_num=args.depth_num, margin=args.margin, image_format=args.image_format)
        write_strip(partial, partial / "keyframes.jpg")
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if final.is_dir():
        final.rmdir()  # empty (checked by the option's type)
    os.replace(partial, final)
    record = result.record
    rows = [("video", f"{record['frames_decoded']} frames, {len(record['frames'])} keyframes "
                      f"({record['selection']['rule']}), {len(record.get('registered', []))} registered"),
            ("keyframe strip", str(final / "keyframes.jpg"))]
    return final, rows
