"""``m3vsnet fuse RUN_DIR``: filter and fuse a reconstruction's depth maps into a PLY point cloud."""

from __future__ import annotations

import argparse

from m3vsnet.fusion.cli_options import add_fusion_options
from m3vsnet.runtime.cli.argtypes import existing_dir, output_file
from m3vsnet.runtime.cli.options import add_output_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=existing_dir("run folder"), metavar="RUN_DIR",
                        help="a reconstruction's output folder (images/, cams/, pair.txt, depth/, [confidence/])")
    add_fusion_options(parser)
    parser.add_argument("--skip-bad-views", action="store_true",
                        help="warn and skip views with a missing, corrupt or empty depth map instead of stopping")
    parser.add_argument("--out", type=output_file, help="output PLY (default RUN_DIR/points.ply)")
    parser.add_argument("--preview", type=output_file,
                        help="PNG rendering of the cloud from the first view (default RUN_DIR/preview/points.png)")
    parser.add_argument("--no-preview", action="store_true", help="write no preview rendering")
    parser.add_argument("--no-report", action="store_true", help="do not write RUN_DIR/report.html")
    add_output_options(parser, "quiet")


def run(args: argparse.Namespace) -> int:
    from m3vsnet.fusion.fuse import fuse_and_write
    from m3vsnet.fusion.options import run_options
    from m3vsnet.runtime.cli.argtypes import check_output_dir

    options = run_options(args.run_dir, args.preset, photometric=args.photometric, geo_pixel=args.geo_pixel,
                          geo_depth=args.geo_depth, geo_views=args.geo_views, num_sources=args.num_sources,
                          voxel_size=args.voxel_size, outlier_neighbors=args.outlier_neighbors,
                          outlier_std=args.outlier_std, normals=not args.no_normals,
                          skip_bad_views=args.skip_bad_views)
    if args.out is None:
        check_output_dir(args.run_dir, "RUN_DIR")  # the default PLY goes into it
    preview = False if args.no_preview else (args.preview or True)
    cloud, stats = fuse_and_write(args.run_dir, options, out=args.out, preview=preview, progress=not args.quiet,
                                  comment=f"preset={args.preset or 'dtu'}",
                                  explicit_geo_views=args.geo_views is not None)
    print(f"{stats['points']} points from {stats['views']} views ({stats['points_fused']} fused) "
          f"in {stats['seconds']:.2f} s -> {stats['ply']}")
    if "preview" in stats:
        print(f"preview -> {stats['preview']}")
    if not args.no_report:
        from dataclasses import asdict

        from m3vsnet.fusion.report import write_run_report

        fusion = {"preset": args.preset, **asdict(options), **stats}  # stats: the geo_views used
        report = write_run_report(args.run_dir, cloud=cloud, extra={"points": len(cloud), "fusion": fusion},
                                  fused_anew=True)
        print(f"report -> {report}")
    return 0
