"""``m3vsnet convert INPUT OUT``: a COLMAP project, or a video (keyframes, then structure from motion), to an
MVSNet-layout scene."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.runtime.cli.argtypes import (add_alias, existing_dir, existing_path, float_range, fraction,
                                              int_range, new_output_dir, positive_int)
    from m3vsnet.runtime.cli.keyframe_options import add_keyframe_arguments
    from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM

    parser.add_argument("colmap_dir", type=existing_path, metavar="INPUT",
                        help="COLMAP project (images/ and sparse/ or sparse/0/), a sparse model folder, or a video "
                             "(mp4, mov, m4v, avi, mkv, webm)")
    parser.add_argument("out", type=new_output_dir,
                        help="output scene folder, new or empty (images/, cams/, pair.txt are written into it)")
    parser.add_argument("--images", type=existing_dir("images folder"), default=None,
                        help="folder of the images named in the model (default: the project's images/)")
    parser.add_argument("--sources", type=positive_int, default=10, dest="max_sources", metavar="N",
                        help="source views kept per view in pair.txt (default 10)")
    add_alias(parser, "--sources", "--max-sources")
    parser.add_argument("--depth-num", type=int_range(2), default=DEFAULT_DEPTH_NUM,
                        help=f"DEPTH_NUM written to the cam files (default {DEFAULT_DEPTH_NUM})")
    parser.add_argument("--margin", type=float_range(0.0, 1.0, high_open=True), default=0.25,
                        help="depth range = [p1 * (1 - margin), p99 * (1 + margin)] of each view's sparse points, "
                             "margin in [0, 1) (default 0.25)")
    parser.add_argument("--alpha", type=fraction, default=0.0,
                        help="undistortion in [0, 1]: 0 keeps only valid pixels, 1 keeps every source pixel "
                             "(default 0)")
    parser.add_argument("--image-format", choices=("jpg", "png"), default="jpg",
                        help="format of the written images (default jpg)")
    add_keyframe_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.layouts.mvsnet import load_scene
    from m3vsnet.runtime.sources.convert import convert_colmap

    from m3vsnet.runtime.sources.video import is_video_file

    rows = []
    if is_video_file(args.colmap_dir):
        from m3vsnet.runtime.cli.video_convert import convert_video

        out, rows = convert_video(args)
    elif args.colmap_dir.is_dir():
        out = convert_colmap(args.colmap_dir, args.out, images_dir=args.images, max_sources=args.max_sources,
                             depth_num=args.depth_num, margin=args.margin, alpha=args.alpha,
                             image_format=args.image_format)
    else:
        raise InputError("is a file but not a video (mp4, mov, m4v, avi, mkv, webm); give a COLMAP project folder "
                         "or a video", args.colmap_dir)
    scene = load_scene(out, strict=True)
    sizes = sorted({view.size for view in scene.views.values()})
    near = min(v.cam.depth_min for v in scene.views.values())
    far = max(v.cam.resolved_depth_max() for v in scene.views.values())
    rows = [("scene", str(out)), *rows,
            ("views", str(len(scene.views))),
            ("image sizes", ", ".join(f"{w}x{h}" for w, h in sizes)),
            ("depth range", f"{near:.6g} .. {far:.6g} (D={args.depth_num})"),
            ("sources", f"up to {args.max_sources} per view")]
    width = max(len(key) for key, _ in rows)
    print("\n".join(f"{key:<{width}}  {value}" for key, value in rows))
    return 0
