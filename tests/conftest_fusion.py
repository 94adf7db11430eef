"""Analytic test geometry for fusion and evaluation: a sphere resting on a square ground plane.

Depth maps are ray-cast exactly at the depth-map cameras (no network, no rendering error), so
the fused cloud can be checked against the true surfaces.  :func:`write_analytic_run` writes a
reconstruction's output folder (docs/design.md, "Output layout") plus ground truth:

    RUN/images/{id:08d}.png|jpg   full-resolution images (``image_scale`` x the depth maps)
    RUN/cams/{id:08d}_cam.txt     cameras of the depth maps (1/``image_scale`` of the images)
    RUN/pair.txt                  sources ordered by the angle between optical axes
    RUN/depth/{id:08d}.pfm        depth (optionally with noise and outliers), 0 where no surface
    RUN/confidence/{id:08d}.pfm   1 (0.5 in low-confidence patches)
    RUN/gt/depth/{id:08d}.pfm     exact depth of the depth-map camera
    RUN/gt/points.ply             dense points on the visible surfaces (full-resolution back-projection)

Used by tests/test_fusion.py, tests/test_metrics.py and bench/bench_fusion.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.images import write_image
from m3vsnet.runtime.formats.pairfile import write_pairs
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera

SPHERE_CENTER = np.array([10.0, -5.0, 55.0])
SPHERE_RADIUS = 55.0
GROUND_HALF_SIZE = 120.0
TARGET = np.array([0.0, 0.0, 30.0])
DEPTH_MIN, DEPTH_INTERVAL, DEPTH_NUM = 425.0, 2.65, 192


@dataclass
class AnalyticRun:
    root: Path
    image_cameras: dict[int, Camera]
    depth_cameras: dict[int, Camera]
    gt_depth: dict[int, np.ndarray]
    depth: dict[int, np.ndarray]
    outliers: dict[int, np.ndarray] = field(default_factory=dict)  #: bool masks of pixels made outliers


def look_at_camera(center: np.ndarray, focal: float, width: int, height: int) -> Camera:
    """A camera at ``center`` looking at :data:`TARGET`, world z up, image ``width x height``."""
    forward = TARGET - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rotation
    extrinsic[:3, 3] = -rotation @ center
    intrinsic = np.array([[focal, 0, (width - 1) / 2.0], [0, focal, (height - 1) / 2.0], [0, 0, 1]])
    return Camera(extrinsic, intrinsic, DEPTH_MIN, DEPTH_INTERVAL, DEPTH_NUM)


def camera_centers(num_views: int, distance: float = 600.0) -> np.ndarray:
    """Centres on a spiral over the upper hemisphere (elevation 35..60 degrees)."""
    index = np.arange(num_views)
    azimuth = np.deg2rad(index * 137.5 / 2.2)
    elevation = np.deg2rad(35.0 + 25.0 * (index % 3) / 2.0)
    return TARGET + distance * np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                         np.sin(elevation)], axis=-1)


def ray_cast(cam: Camera, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth ``(H, W)`` (0 where no surface) and world points ``(H, W, 3)`` seen by ``cam``."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(cam.intrinsic).T  # z = 1
    rays = rays_cam @ cam.rotation  # world directions whose parameter is the depth
    origin = cam.center
    depth = np.full((height, width), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = -origin[2] / rays[..., 2]
        hit = origin + t_plane[..., None] * rays
        on_plane = (t_plane > 0) & (np.abs(hit[..., 0]) <= GROUND_HALF_SIZE) & (np.abs(hit[..., 1]) <= GROUND_HALF_SIZE)
        depth = np.where(on_plane, t_plane, depth)
        offset = origin - SPHERE_CENTER
        a = np.einsum("...i,...i->...", rays, rays)
        b = rays @ offset
        c = offset @ offset - SPHERE_RADIUS ** 2
        disc = b * b - a * c
        t_sphere = (-b - np.sqrt(np.maximum(disc, 0))) / a
        depth = np.where((disc > 0) & (t_sphere > 0) & (t_sphere < depth), t_sphere, depth)
    depth[~np.isfinite(depth)] = 0.0
    return depth, origin + depth[..., None] * rays


def surface_color(points: np.ndarray) -> np.ndarray:
    """A smooth texture (RGB float 0..255) of world points: stripes on the plane and the sphere."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    red = 128 + 90 * np.sin(x / 9.0) * np.cos(y / 13.0)
    green = 128 + 90 * np.sin(z / 7.0 + x / 21.0)
    blue = 128 + 90 * np.cos(y / 11.0 - z / 17.0)
    return np.clip(np.stack([red, green, blue], axis=-1), 0, 255)


def write_analytic_run(out: Path, num_views: int = 8, depth_size: tuple[int, int] = (128, 96), image_scale: int = 4,
                       focal_ratio: float = 2.2, num_sources: int = 6, noise_std: float = 0.0,
                       outlier_fraction: float = 0.0, low_confidence: bool = False, seed: int = 0,
                       image_suffix: str = ".png", gt_points: bool = True) -> AnalyticRun:
    """Write a run folder of the sphere-on-plane scene (see the module docstring)."""
    rng = np.random.default_rng(seed)
    out = Path(out)
    width, height = depth_size
    image_width, image_height = width * image_scale, height * image_scale
    focal = focal_ratio * image_width
    centers = camera_centers(num_views)
    image_cams, depth_cams, gt_depths, depths, outliers = {}, {}, {}, {}, {}
    gt_chunks = []
    for view in range(num_views):
        image_cam = look_at_camera(centers[view], focal, image_width, image_height)
        # The depth map's pixel u is the image's pixel image_scale * u (runtime/geometry/cameras.py), so
        # its principal point is the image's divided by the scale, exactly as depth_map_camera does.
        depth_cam = depth_map_camera(image_cam, image_scale)
        image_cams[view], depth_cams[view] = image_cam, depth_cam
        full_depth, full_points = ray_cast(image_cam, image_width, image_height)
        image = np.where(full_depth[..., None] > 0, surface_color(full_points), 40.0)
        write_image(out / "images" / f"{view:08d}{image_suffix}", np.rint(image).astype(np.uint8))
        if gt_points:
            gt_chunks.append(full_points[full_depth > 0])
        gt_depth, _ = ray_cast(depth_cam, width, height)
        gt_depth = gt_depth.astype(np.float32)
        depth = gt_depth.copy()
        valid = depth > 0
        if noise_std > 0:
            depth[valid] += rng.normal(0.0, noise_std, valid.sum()).astype(np.float32)
        bad = valid & (rng.random(depth.shape) < outlier_fraction)
        depth[bad] = rng.uniform(DEPTH_MIN, DEPTH_MIN + DEPTH_INTERVAL * (DEPTH_NUM - 1), bad.sum())
        confidence = np.ones_like(depth)
        if low_confidence:
            u, v = np.meshgrid(np.arange(width), np.arange(height))
            patch = ((u - width * (0.3 + 0.4 * rng.random())) ** 2 + (v - height * 0.5) ** 2) < (0.12 * width) ** 2
            confidence[patch] = 0.5
        gt_depths[view], depths[view], outliers[view] = gt_depth, depth, bad
        write_cam(out / "cams" / f"{view:08d}_cam.txt", depth_cam)
        write_pfm(out / "depth" / f"{view:08d}.pfm", depth)
        write_pfm(out / "confidence" / f"{view:08d}.pfm", confidence)
        write_pfm(out / "gt" / "depth" / f"{view:08d}.pfm", gt_depth)
    axes = {view: depth_cams[view].rotation[2] for view in depth_cams}
    pairs = {}
    for ref in range(num_views):
        angles = {src: float(np.degrees(np.arccos(np.clip(axes[ref] @ axes[src], -1, 1))))
                  for src in range(num_views) if src != ref}
        best = sorted(angles, key=lambda src: angles[src])[:num_sources]
        pairs[ref] = [(src, round(100.0 / (1.0 + angles[src]), 4)) for src in best]
    write_pairs(out / "pair.txt", pairs)
    if gt_points:
        from m3vsnet.runtime.formats.ply import PointCloud, write_ply

        points = np.concatenate(gt_chunks)
        # Thin to a quarter of the depth-map footprint (much denser than any fused cloud).
        cells = np.floor(points / 0.3).astype(np.int64)
        cells -= cells.min(axis=0)
        keys = (cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]) * (cells[:, 2].max() + 1) + cells[:, 2]
        keep = np.unique(keys, return_index=True)[1]
        write_ply(out / "gt" / "points.ply", PointCloud(points[np.sort(keep)]))
    return AnalyticRun(out, image_cams, depth_cams, gt_depths, depths, outliers)
