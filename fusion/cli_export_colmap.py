"""``m3vsnet export-colmap RUN OUT``: a reconstruction's run folder as a COLMAP dense workspace."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from m3vsnet.fusion.cli_options import add_fusion_options
from m3vsnet.runtime.cli.argtypes import existing_dir, output_dir, positive_int
from m3vsnet.runtime.cli.options import add_output_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.fusion.colmap_workspace import DEFAULT_SPARSE_POINTS

    parser.add_argument("run_dir", type=existing_dir("run folder"), metavar="RUN",
                        help="a reconstruction's output folder (images/, cams/, pair.txt, depth/, [confidence/])")
    parser.add_argument("out", type=output_dir, metavar="OUT",
                        help="the workspace folder (new, empty, or a workspace written before; e.g. RUN/colmap)")
    add_fusion_options(parser, "preset", "photometric", "geo_views",
                       helps={"geo_views": "fusion: sources that must agree (default: what the run was fused with, "
                                           "else dtu's 3)"})
    parser.add_argument("--sparse-points", type=positive_int, default=DEFAULT_SPARSE_POINTS, metavar="N",
                        help=f"at most N points in sparse/ (the fused cloud thinned; default {DEFAULT_SPARSE_POINTS})")
    add_output_options(parser, "quiet")


def run_fusion_settings(run_dir: Path) -> dict:
    """The fusion settings the run was fused with (``report.json``), or none."""
    try:
        report = json.loads((run_dir / "report.json").read_text(encoding="utf-8"))
        settings = report.get("settings", {}).get("fusion") or report.get("fusion") or {}
    except (OSError, ValueError, AttributeError):
        return {}
    return settings if isinstance(settings, dict) else {}


def run(args: argparse.Namespace) -> int:
    from m3vsnet.fusion.colmap_workspace import export_workspace
    from m3vsnet.fusion.options import default_photometric, preset_options

    before = run_fusion_settings(args.run_dir)
    preset = args.preset or before.get("preset") or "dtu"
    chosen = {k: v for k, v in before.items() if k in ("photometric", "geo_pixel", "geo_depth", "geo_views",
                                                        "num_sources")} if args.preset is None else {}
    photometric = args.photometric if args.photometric is not None else chosen.pop("photometric", None)
    if photometric is None:
        photometric = default_photometric(args.run_dir, args.preset, None)
    chosen.update(photometric=photometric, geo_views=args.geo_views if args.geo_views is not None
                  else chosen.get("geo_views"))
    options = preset_options(preset, **chosen).validate()
    summary = export_workspace(args.run_dir, args.out, options, sparse_limit=args.sparse_points,
                               progress=not args.quiet, explicit_geo_views=args.geo_views is not None)
    print(f"COLMAP workspace: {summary['views']} images, {summary['points']} fused points, "
          f"{summary['sparse_points']} sparse points -> {args.out}")
    return 0
