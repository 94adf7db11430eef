"""``m3vsnet convert COLMAP_DIR OUT``: a COLMAP project to an MVSNet-layout scene."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("colmap_dir", type=Path, help="COLMAP project (images/ and sparse/ or sparse/0/) "
                        "or a sparse model folder")
    parser.add_argument("out", type=Path, help="output scene folder (images/, cams/, pair.txt)")
    parser.add_argument("--images", type=Path, default=None,
                        help="folder of the images named in the model (default: the project's images/)")
    parser.add_argument("--max-sources", type=int, default=10, help="source views kept per view in pair.txt")
    parser.add_argument("--depth-num", type=int, default=192, help="DEPTH_NUM written to the cam files")
    parser.add_argument("--margin", type=float, default=0.25,
                        help="depth range = [p1 * (1 - margin), p99 * (1 + margin)] of each view's sparse points")
    parser.add_argument("--alpha", type=float, default=0.0,
                        help="undistortion: 0 keeps only valid pixels, 1 keeps every source pixel")
    parser.add_argument("--image-format", choices=("jpg", "png"), default="jpg")


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.colmap import convert_colmap
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.scene import load_scene

    if args.max_sources < 1:
        raise InputError(f"--max-sources must be at least 1, not {args.max_sources}")
    if not 0.0 <= args.margin < 1.0:
        raise InputError(f"--margin must be in [0, 1), not {args.margin:g}")
    out = convert_colmap(args.colmap_dir, args.out, images_dir=args.images, max_sources=args.max_sources,
                         depth_num=args.depth_num, margin=args.margin, alpha=args.alpha,
                         image_format=args.image_format)
    scene = load_scene(out, strict=True)
    sizes = sorted({view.size for view in scene.views.values()})
    near = min(v.cam.depth_min for v in scene.views.values())
    far = max(v.cam.resolved_depth_max() for v in scene.views.values())
    rows = [("scene", str(out)),
            ("views", str(len(scene.views))),
            ("image sizes", ", ".join(f"{w}x{h}" for w, h in sizes)),
            ("depth range", f"{near:.6g} .. {far:.6g} (D={args.depth_num})"),
            ("sources", f"up to {args.max_sources} per view")]
    width = max(len(key) for key, _ in rows)
    print("\n".join(f"{key:<{width}}  {value}" for key, value in rows))
    return 0
