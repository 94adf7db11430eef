"""``m3vsnet evaluate``: depth-map metrics against ground-truth PFMs, point-cloud metrics against a
ground-truth cloud (DTU and Tanks and Temples ways), JSON output, a short table and an
error-coloured rendering."""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

import numpy as np

from m3vsnet.fusion.mesh import is_mesh_file, point_spacing, read_mesh, sample_surface
from m3vsnet.fusion.metrics import dtu_metrics, evaluate_depth_dirs, point_errors, tanks_metrics
from m3vsnet.fusion.render import error_colors, write_render
from m3vsnet.runtime.cli.argtypes import (existing_dir, existing_file, finite_float, nonnegative_float, output_file,
                                          positive_float)
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.formats.ply import PointCloud, read_ply

log = logging.getLogger("m3vsnet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    depth = parser.add_argument_group("depth maps")
    depth.add_argument("--depth-dir", type=existing_dir("depth folder"), help="folder of predicted depth maps {id:08d}.pfm")
    depth.add_argument("--gt-dir", type=existing_dir("ground-truth depth folder"), help="folder of ground-truth depth maps (same names; 0 = no ground truth)")
    depth.add_argument("--thresholds", type=positive_float, nargs="+", default=[2.0, 4.0, 8.0],
                       help="absolute depth errors to count under (default 2 4 8, DTU millimetres)")
    cloud = parser.add_argument_group("point clouds")
    cloud.add_argument("--cloud", type=existing_file("point cloud file"),
                       help="reconstructed point cloud (PLY), or a mesh (PLY with faces, OBJ, GLB, ...: points "
                            "sampled uniformly on its surface; needs the [mesh] extra)")
    cloud.add_argument("--gt-cloud", type=existing_file("ground-truth point cloud file"), help="ground-truth point cloud (PLY)")
    cloud.add_argument("--spacing", type=nonnegative_float, default=0.2, help="thin both clouds to this spacing (DTU: 0.2 mm; 0 = off)")
    cloud.add_argument("--max-dist", type=positive_float, default=20.0,
                       help="drop distances above this (default 20: DTU, mm)")
    cloud.add_argument("--threshold", type=positive_float, help="Tanks and Temples distance threshold for precision/recall/F")
    cloud.add_argument("--plane", type=finite_float, nargs=4, metavar=("A", "B", "C", "D"),
                       help="keep ground-truth points with A x + B y + C z + D > 0 for completeness")
    cloud.add_argument("--obs-mask", type=existing_file("observability mask file"), help=".npy bool array, one per reconstructed point: evaluated for accuracy")
    cloud.add_argument("--seed", type=int, default=0, help="random order of the thinning (and of a mesh's samples)")
    cloud.add_argument("--sample-spacing", type=positive_float,
                       help="a mesh is sampled with one point per S^2 of surface (default: --spacing, or the "
                            "ground truth's point spacing when that is 0)")
    render = parser.add_argument_group("rendering")
    render.add_argument("--render", type=output_file, help="PNG of the reconstruction coloured by its error to the ground truth")
    render.add_argument("--camera", type=existing_file("cam file"), help="cam file to render from (needed with --render)")
    render.add_argument("--render-scale", type=positive_float, default=2.0,
                        help="render at this multiple of the camera's image size (default 2: a 1/4 depth-map camera "
                             "gives half the input size)")
    render.add_argument("--max-error", type=positive_float, help="error shown red (default: --threshold, else a tenth of --max-dist)")
    parser.add_argument("--json", type=output_file, help="write all metrics to this JSON file")


def _fmt(value: float) -> str:
    return "nan" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.4g}"


def read_reconstruction(path: Path, gt, spacing: float, sample_spacing: float | None, seed: int):
    """The reconstruction to evaluate and, for a mesh, what was sampled: a PLY cloud as it is
    (``(cloud, None)``), or a mesh sampled uniformly on its surface (``(samples, info)``)."""
    if not is_mesh_file(path):
        return read_ply(path), None
    if sample_spacing is None:
        sample_spacing = spacing if spacing > 0 else point_spacing(gt.points, neighbors=1)
    if sample_spacing <= 0:
        raise InputError(f"--sample-spacing must be positive, not {sample_spacing:g}")
    mesh = read_mesh(path)
    points = sample_surface(mesh, sample_spacing, seed=seed)
    log.info("%s: %d triangles, %d points sampled on the surface (one per %.3g^2)", path, len(mesh.faces),
             len(points), sample_spacing)
    return PointCloud(points), {"triangles": len(mesh.faces), "samples": len(points), "sample_spacing": sample_spacing}


def run(args: argparse.Namespace) -> int:
    depth_mode = args.depth_dir is not None or args.gt_dir is not None
    cloud_mode = args.cloud is not None or args.gt_cloud is not None
    if not depth_mode and not cloud_mode:
        raise InputError("nothing to evaluate: give --depth-dir and --gt-dir, or --cloud and --gt-cloud")
    if depth_mode and (args.depth_dir is None or args.gt_dir is None):
        raise InputError("depth-map evaluation needs both --depth-dir and --gt-dir")
    if cloud_mode and (args.cloud is None or args.gt_cloud is None):
        raise InputError("point-cloud evaluation needs both --cloud and --gt-cloud")
    if args.render is not None and (not cloud_mode or args.camera is None):
        raise InputError("--render needs --cloud, --gt-cloud and --camera")
    results: dict = {}
    if depth_mode:
        depth = evaluate_depth_dirs(args.depth_dir, args.gt_dir, tuple(args.thresholds))
        results["depth"] = depth
        pooled = depth["pooled"]
        print(f"depth maps: {len(depth['per_view'])} views, {pooled['gt_pixels']} ground-truth pixels")
        print("  " + "  ".join(f"<{t}: {100 * share:.1f}%" for t, share in pooled["within"].items())
              + f"  coverage {100 * pooled['coverage']:.1f}%  mean {_fmt(pooled['mean_abs_error'])}"
              f"  median {_fmt(pooled['median_abs_error'])}")
    if cloud_mode:
        gt = read_ply(args.gt_cloud)
        recon, mesh_info = read_reconstruction(args.cloud, gt, args.spacing, args.sample_spacing, args.seed)
        if mesh_info is not None:
            results["mesh"] = mesh_info
            if args.obs_mask is not None:
                raise InputError("--obs-mask holds one entry per point of a cloud; a mesh has none", args.obs_mask)
        observability = None
        if args.obs_mask is not None:
            try:
                observability = np.load(args.obs_mask, allow_pickle=False).astype(bool).reshape(-1)
            except (OSError, ValueError) as exc:
                raise InputError(f"observability mask is unreadable ({exc.__class__.__name__})", args.obs_mask) from None
            if observability.size != len(recon):
                raise InputError(f"observability mask has {observability.size} entries for {len(recon)} points",
                                 args.obs_mask)
        dtu = dtu_metrics(recon.points, gt.points, args.spacing, args.max_dist, observability, args.plane, args.seed)
        results["dtu"] = dtu.as_dict()
        what = "mesh" if "mesh" in results else "cloud"
        print(f"{what}: {len(recon)} points vs {len(gt)} ground truth (spacing {args.spacing:g}, max {args.max_dist:g})")
        print(f"  {'accuracy':>12} {'completeness':>12} {'overall':>12}")
        print(f"  {_fmt(dtu.accuracy):>12} {_fmt(dtu.completeness):>12} {_fmt(dtu.overall):>12}")
        if args.threshold is not None:
            tanks = tanks_metrics(recon.points, gt.points, args.threshold)
            results["tanks"] = tanks.as_dict()
            print(f"  at {args.threshold:g}: precision {100 * tanks.precision:.2f}%  recall {100 * tanks.recall:.2f}%"
                  f"  F-score {100 * tanks.fscore:.2f}%")
        if args.render is not None:
            errors = point_errors(recon.points, gt.points)
            max_error = args.max_error or args.threshold or args.max_dist / 10.0
            if args.render_scale <= 0:
                raise InputError(f"--render-scale must be positive, not {args.render_scale:g}")
            write_render(args.render, recon.points, error_colors(errors, max_error), read_cam(args.camera),
                         scale=args.render_scale)
            results["render"] = {"path": str(args.render), "max_error": max_error}
            print(f"  error rendering (red = {max_error:g}) -> {args.render}")
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(results, indent=2, allow_nan=True) + "\n")
    return 0
