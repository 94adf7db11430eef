"""A plain per-view-loop fusion written the way the field's reference scripts do it (the speed anchor).

The structure of the MVSNet-family evaluation scripts, re-written here from their published description
(not copied): for every reference view, read its depth, confidence and image; for every
source view in pair.txt, read the source depth map and camera from disk, lift *all* reference pixels
with float64 matrix products, sample the source depth with ``cv2.remap``, project back and compare;
count the agreeing sources; then build the PLY vertex records with a Python loop over points.

Same thresholds and the same consistency rule as :mod:`m3vsnet.fusion.consistency`; it exists only so
that ``bench/bench_fusion.py`` and ``tests/test_fusion.py`` can compare against it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pairfile import read_pairs
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.layouts.mvsnet import find_image


def reproject_with_depth(depth_ref, intrinsics_ref, extrinsics_ref, depth_src, intrinsics_src, extrinsics_src):
    """Reference pixels -> source -> back to the reference; returns reprojected depth and pixel coordinates."""
    height, width = depth_ref.shape
    x_ref, y_ref = np.meshgrid(np.arange(width), np.arange(height))
    x_ref, y_ref = x_ref.reshape(-1), y_ref.reshape(-1)
    # Lift the reference pixels to the reference camera frame, then to the source camera frame.
    pixels = np.vstack((x_ref, y_ref, np.ones_like(x_ref)))
    xyz_ref = np.matmul(np.linalg.inv(intrinsics_ref), pixels * depth_ref.reshape(-1))
    ref_to_src = np.matmul(extrinsics_src, np.linalg.inv(extrinsics_ref))
    xyz_src = np.matmul(ref_to_src, np.vstack((xyz_ref, np.ones_like(x_ref))))[:3]
    k_xyz_src = np.matmul(intrinsics_src, xyz_src)
    xy_src = k_xyz_src[:2] / k_xyz_src[2:3]
    x_src = xy_src[0].reshape(height, width).astype(np.float32)
    y_src = xy_src[1].reshape(height, width).astype(np.float32)
    sampled_depth_src = cv2.remap(depth_src, x_src, y_src, interpolation=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # Lift the sampled source points and bring them back into the reference view.
    xyz_src = np.matmul(np.linalg.inv(intrinsics_src),
                        np.vstack((xy_src, np.ones_like(x_ref))) * sampled_depth_src.reshape(-1))
    src_to_ref = np.matmul(extrinsics_ref, np.linalg.inv(extrinsics_src))
    xyz_back = np.matmul(src_to_ref, np.vstack((xyz_src, np.ones_like(x_ref))))[:3]
    depth_back = xyz_back[2].reshape(height, width).astype(np.float32)
    k_xyz_back = np.matmul(intrinsics_ref, xyz_back)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_back = k_xyz_back[:2] / k_xyz_back[2:3]
    x_back = xy_back[0].reshape(height, width).astype(np.float32)
    y_back = xy_back[1].reshape(height, width).astype(np.float32)
    return depth_back, x_back, y_back, sampled_depth_src


def check_geometric_consistency(depth_ref, intrinsics_ref, extrinsics_ref, depth_src, intrinsics_src,
                                extrinsics_src, geo_pixel, geo_depth):
    """Consistency mask of one view pair and the reprojected depth (0 where inconsistent)."""
    height, width = depth_ref.shape
    x_ref, y_ref = np.meshgrid(np.arange(width), np.arange(height))
    depth_back, x_back, y_back, sampled = reproject_with_depth(depth_ref, intrinsics_ref, extrinsics_ref,
                                                               depth_src, intrinsics_src, extrinsics_src)
    distance = np.sqrt((x_back - x_ref) ** 2 + (y_back - y_ref) ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = np.abs(depth_back - depth_ref) / depth_ref
    # Pixels whose round trip is undefined (no source depth, behind a camera) never agree.
    mask = (distance < geo_pixel) & (relative < geo_depth) & (sampled > 0) & (depth_back > 0) & (depth_ref > 0)
    depth_back[~mask] = 0
    return mask, depth_back


def reference_fusion(run_dir, out_ply, photometric=0.8, geo_pixel=1.0, geo_depth=0.01, geo_views=3,
                     num_sources=10):
    """Fuse a run folder the per-view-loop way; writes ``out_ply`` and returns ``({view: final mask},
    {view: averaged depth})``."""
    from plyfile import PlyData, PlyElement

    run_dir = Path(run_dir)
    pairs = read_pairs(run_dir / "pair.txt")
    vertexs, vertex_colors, masks, depths = [], [], {}, {}
    for ref_view, entries in pairs.items():
        src_views = [src for src, _ in entries if src != ref_view][:num_sources]
        ref_cam = read_cam(run_dir / "cams" / f"{ref_view:08d}_cam.txt")
        ref_image = read_image(find_image(run_dir / "images", ref_view))
        ref_depth = read_pfm(run_dir / "depth" / f"{ref_view:08d}.pfm")
        confidence = read_pfm(run_dir / "confidence" / f"{ref_view:08d}.pfm")
        photo_mask = confidence > photometric
        geo_mask_sum = 0
        all_depth_back = []
        for src_view in src_views:
            src_cam = read_cam(run_dir / "cams" / f"{src_view:08d}_cam.txt")
            src_depth = read_pfm(run_dir / "depth" / f"{src_view:08d}.pfm")
            mask, depth_back = check_geometric_consistency(ref_depth, ref_cam.intrinsic, ref_cam.extrinsic,
                                                           src_depth, src_cam.intrinsic, src_cam.extrinsic,
                                                           geo_pixel, geo_depth)
            geo_mask_sum = geo_mask_sum + mask.astype(np.int32)
            all_depth_back.append(depth_back)
        depth_averaged = (sum(all_depth_back) + ref_depth) / (geo_mask_sum + 1)
        geo_mask = geo_mask_sum >= geo_views
        final_mask = photo_mask & geo_mask & (ref_depth > 0)
        masks[ref_view] = final_mask
        depths[ref_view] = np.where(final_mask, depth_averaged, 0).astype(np.float32)
        height, width = ref_depth.shape
        x, y = np.meshgrid(np.arange(width), np.arange(height))
        x, y, depth = x[final_mask], y[final_mask], depth_averaged[final_mask]
        scale_y = ref_image.shape[0] / height
        scale_x = ref_image.shape[1] / width
        color = ref_image[np.clip(np.rint(y * scale_y).astype(int), 0, ref_image.shape[0] - 1),
                          np.clip(np.rint(x * scale_x).astype(int), 0, ref_image.shape[1] - 1)]
        xyz_ref = np.matmul(np.linalg.inv(ref_cam.intrinsic), np.vstack((x, y, np.ones_like(x))) * depth)
        xyz_world = np.matmul(np.linalg.inv(ref_cam.extrinsic), np.vstack((xyz_ref, np.ones_like(x))))[:3]
        vertexs.append(xyz_world.transpose((1, 0)))
        vertex_colors.append(color.astype(np.uint8))
    vertexs = np.concatenate(vertexs, axis=0)
    vertex_colors = np.concatenate(vertex_colors, axis=0)
    # The per-point loop of the reference scripts.
    vertexs = np.array([tuple(v) for v in vertexs], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex_colors = np.array([tuple(v) for v in vertex_colors], dtype=[("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex_all = np.empty(len(vertexs), vertexs.dtype.descr + vertex_colors.dtype.descr)
    for prop in vertexs.dtype.names:
        vertex_all[prop] = vertexs[prop]
    for prop in vertex_colors.dtype.names:
        vertex_all[prop] = vertex_colors[prop]
    PlyData([PlyElement.describe(vertex_all, "vertex")]).write(str(out_ply))
    return masks, depths
