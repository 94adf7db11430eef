"""``m3vsnet pseudo-label DATA --model M --out LABELS``: the command line of :func:`m3vsnet.pseudo_labels.make_pseudo_labels`."""

from __future__ import annotations

import argparse

from m3vsnet.fusion.cli_options import add_fusion_options
from m3vsnet.pseudo_labels import LABEL_KINDS, METHODS, LabelOptions, make_pseudo_labels
from m3vsnet.runtime.cli.argtypes import existing_dir, multiple_of, output_dir, positive_float
from m3vsnet.runtime.cli.options import add_inference_options, add_output_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = LabelOptions()
    parser.add_argument("data", type=existing_dir("data folder"),
                        help="an MVSNet-layout scene or a folder of them (the training data)")
    parser.add_argument("--out", required=True, type=output_dir, metavar="LABELS", help="labels folder")
    parser.add_argument("--method", choices=METHODS, default=defaults.method,
                        help="depth from the model (default), the plane sweep, or both (kept where they agree)")
    parser.add_argument("--depth-num", type=multiple_of(8, 8), default=defaults.depth_num,
                        help=f"D of a checkpoint's export and of the plane sweep (default {defaults.depth_num})")
    add_inference_options(parser, "model", "views", "max_side", "depth_sampling", "threads", "backend", "precision",
                          helps={"model": "exported ONNX model or training checkpoint (.pt, exported first; default: "
                                          "the bundled model)",
                                 "views": f"views per depth map, reference included (default {defaults.num_views})",
                                 "max_side": "shrink images to this longer side first (default: their own scale, the "
                                             "training scale)"})
    add_fusion_options(parser, "photometric", "geo_pixel", "geo_depth", "geo_views", "sources", helps={
        "photometric": "keep pixels whose confidence is above this (default 0: geometric consistency only)",
        "geo_pixel": f"reprojection error limit in depth-map pixels (default {defaults.geo_pixel:g})",
        "geo_depth": f"relative depth error limit (default {defaults.geo_depth:g})",
        "geo_views": f"sources that must agree (default {defaults.geo_views})",
        "sources": f"sources checked per view, best first (default {defaults.num_sources})"})
    parser.add_argument("--agree-depth", type=positive_float, default=defaults.agree_depth,
                        help="--method both: relative depth within which the two labels agree (default: --geo-depth)")
    parser.add_argument("--label", choices=LABEL_KINDS, default=defaults.label,
                        help="the label: the fused depth of the consistent views (default) or the view's own")
    parser.add_argument("--no-confidence-weight", dest="confidence_weight", action="store_false",
                        help="weights from the agreeing share alone, not times the confidence")
    add_output_options(parser, helps={"resume": "continue labels made with the same settings"})


def label_options(args: argparse.Namespace) -> LabelOptions:
    """The command's :class:`LabelOptions`: what is given on the command line, the defaults for the rest."""
    given = dict(method=args.method, num_views=args.num_views, depth_num=args.depth_num, photometric=args.photometric,
                 geo_pixel=args.geo_pixel, geo_depth=args.geo_depth, geo_views=args.geo_views,
                 num_sources=args.num_sources, agree_depth=args.agree_depth, max_side=args.max_side,
                 depth_sampling=args.depth_sampling, label=args.label, confidence_weight=args.confidence_weight)
    return LabelOptions(**{k: v for k, v in given.items() if v is not None})


def run(args: argparse.Namespace) -> int:
    summary = make_pseudo_labels(args.data, args.out, args.model, label_options(args), resume=args.resume,
                                 progress=not args.quiet, threads=args.threads, backend=args.backend,
                                 precision=args.precision)
    print(f"{summary['views']} views of {len(summary['scenes'])} scenes: {100 * summary['fraction']:.1f} % of the "
          f"pixels labelled -> {args.out}")
    return 0
