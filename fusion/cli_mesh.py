"""``m3vsnet mesh RUN_DIR``: a surface from a reconstruction's fused cloud (screened Poisson, trimmed)."""

from __future__ import annotations

import argparse
from pathlib import Path

from m3vsnet.fusion.mesh import MeshOptions, mesh_run
from m3vsnet.fusion.report import write_run_report
from m3vsnet.runtime.cli.argtypes import (add_alias, existing_dir, existing_file, float_range, int_range,
                                          nonnegative_float, nonnegative_int, output_file, positive_int)
from m3vsnet.runtime.runs.ownership import is_inside, run_folder_lock


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = MeshOptions()
    parser.add_argument("run_dir", type=existing_dir("run folder"), metavar="RUN_DIR",
                        help="a reconstruction's output folder with its fused cloud (points.ply) and depth maps")
    parser.add_argument("--cloud", type=existing_file("point cloud file"), help="the cloud to mesh (default RUN_DIR/points.ply)")
    parser.add_argument("--mesh-depth", type=int_range(4, 14), default=defaults.depth, dest="depth",
                        help=f"Poisson octree depth: 2^depth cells across the scene (default {defaults.depth})")
    add_alias(parser, "--mesh-depth", "--depth")
    parser.add_argument("--trim", type=float_range(0.0, 1.0, high_open=True), default=defaults.trim, metavar="Q",
                        help=f"remove the surface in the lowest Q quantile of point density (default {defaults.trim:g}; 0 = off)")
    parser.add_argument("--max-gap", type=nonnegative_float, default=defaults.max_gap, metavar="K",
                        help="remove surface farther than K point spacings from every point "
                             f"(default {defaults.max_gap:g}; 0 = off)")
    parser.add_argument("--decimate", type=positive_int, metavar="N", help="at most N triangles (quadric decimation)")
    parser.add_argument("--max-points", type=positive_int, default=defaults.max_points,
                        help=f"voxel-thin larger clouds to below this many points first (default {defaults.max_points})")
    parser.add_argument("--threads", type=nonnegative_int, default=defaults.threads,
                        help="Poisson threads (default 1: open3d's multi-threaded Poisson now and then crashes; "
                             "0 = all cores)")
    parser.add_argument("--out", type=output_file, help="output mesh: .ply, .obj or .glb (default RUN_DIR/mesh.ply)")
    parser.add_argument("--no-preview", action="store_true", help="write no rendering (RUN_DIR/preview/mesh.png)")
    parser.add_argument("--no-report", action="store_true", help="do not rewrite RUN_DIR/report.html with the mesh")


def run(args: argparse.Namespace) -> int:
    options = MeshOptions(depth=args.depth, trim=args.trim, max_gap=args.max_gap, decimate=args.decimate,
                          max_points=args.max_points, threads=args.threads).validate()
    writes = (args.out is None or is_inside(args.out, args.run_dir) or not args.no_preview
              or not args.no_report)  # into RUN_DIR: the mesh, its preview, the report
    with run_folder_lock(args.run_dir, writes, "mesh"):  # no infer or reconstruct writes the run meanwhile
        return mesh_and_report(args, options)


def mesh_and_report(args: argparse.Namespace, options) -> int:
    """The mesh of ``mesh``'s run folder, its preview and report; the exit status."""
    mesh, out = mesh_run(args.run_dir, options, cloud_path=args.cloud, out=args.out, preview=not args.no_preview)
    stats = mesh.stats
    print(f"{stats['triangles']} triangles, {stats['vertices']} vertices from {stats['points']} points "
          f"(Poisson depth {options.depth}; {stats['trimmed_vertices']} unsupported vertices trimmed) "
          f"in {stats['seconds']:.2f} s -> {out}")
    if "preview" in stats:
        print(f"preview -> {stats['preview']}")
    if not args.no_report:
        print(f"report -> {write_run_report(args.run_dir, mesh=mesh, extra={'mesh': stats})}")
    return 0
