"""The synthetic scenes' camera rig: DTU-like rows of cameras on a sphere, independent of the image
size, their depth range, and the limit they put on the height fields' slopes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera, look_at
from m3vsnet.runtime.synthetic.surfaces import HeightSurface, Surface

#: The depth range of every synthetic camera (DTU's): ``DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX``.
DEPTH_MIN, DEPTH_MAX, DEPTH_NUM = 425.0, 935.0, 192
DEPTH_INTERVAL = (DEPTH_MAX - DEPTH_MIN) / (DEPTH_NUM - 1)
#: Visible depths keep at least this far (mm) inside ``DEPTH_MIN..DEPTH_MAX``.
DEPTH_MARGIN = 12.0


@dataclass(frozen=True)
class RigCamera:
    """A camera of the rig, independent of the image size: pose plus normalised intrinsics.

    ``fx = focal * width``, ``fy = focal * width`` (square pixels), ``cx = center_x * width - 0.5``,
    ``cy = center_y * height - 0.5`` (so the normalised principal point is resolution-independent).
    """

    extrinsic: np.ndarray
    focal: float
    center_x: float
    center_y: float

    def camera(self, width: int, height: int) -> Camera:
        k = np.array([[self.focal * width, 0.0, self.center_x * width - 0.5],
                      [0.0, self.focal * width, self.center_y * height - 0.5],
                      [0.0, 0.0, 1.0]])
        return Camera(self.extrinsic.copy(), k, DEPTH_MIN, DEPTH_INTERVAL, DEPTH_NUM, DEPTH_MAX)


def normalised_rays(rig_cam: RigCamera, xn: np.ndarray, yn: np.ndarray, aspect: float) -> np.ndarray:
    """World directions (camera z = 1) through normalised image positions (0..1 across the image)."""
    x = (xn - rig_cam.center_x) / rig_cam.focal
    y = (yn - rig_cam.center_y) * aspect / rig_cam.focal
    cam_dirs = np.stack([x, y, np.ones_like(x)], axis=1)
    return cam_dirs @ rig_cam.extrinsic[:3, :3]


# --- drawing the rig ------------------------------------------------------------------------------
#: Up to this many views the rig keeps its full spacing; larger rigs are packed closer together.
_DENSE_RIG = 14


def _row_counts(num_views: int) -> list[int]:
    """Cameras per row: one row below 6 views, rows of up to 7 up to ``_DENSE_RIG`` views, then
    about ``sqrt(2 n)`` per row (wider than tall, like DTU's rig)."""
    if num_views < 6:
        rows = 1
    elif num_views <= _DENSE_RIG:
        rows = max(2, math.ceil(num_views / 7))
    else:
        rows = math.ceil(num_views / math.ceil(math.sqrt(2 * num_views)))
    return [num_views // rows + (1 if r < num_views % rows else 0) for r in range(rows)]


def draw_rig(rng: np.random.Generator, kind: str, num_views: int) -> list[RigCamera]:
    """Cameras in rows on a sphere around the scene, like the DTU rig: neighbours about 10-13 degrees
    apart (closer in rigs of more than ``_DENSE_RIG`` views), all looking at (a jittered) scene centre."""
    if kind == "relief":
        base_azimuth, elevation0 = 0.0, rng.uniform(6.0, 14.0)
        step, row_step, distances = rng.uniform(9.0, 11.0), 6.0, (540.0, 600.0)
        target0 = np.array([0.0, -rng.uniform(0.0, 20.0), 0.0])
    else:
        base_azimuth, elevation0 = rng.uniform(0.0, 360.0), rng.uniform(59.0, 64.0)
        step, row_step, distances = rng.uniform(11.0, 13.0), 6.0, (590.0, 670.0)
        target0 = np.array([0.0, 0.0, rng.uniform(10.0, 40.0) if kind == "object" else rng.uniform(0.0, 20.0)])
    focal = rng.uniform(1.1, 1.3)
    counts = _row_counts(num_views)
    if num_views > _DENSE_RIG:  # keep the rig within the cone where every depth stays in range
        packing = math.sqrt(_DENSE_RIG / num_views)
        step, row_step = step * packing, row_step * packing
    rig = []
    for row, count in enumerate(counts):
        elevation = elevation0 + (row - (len(counts) - 1) / 2) * row_step
        shift = (0.25 if row % 2 else -0.25) * step if len(counts) > 1 else 0.0
        for j in range(count):
            azimuth = math.radians(base_azimuth + (j - (count - 1) / 2) * step + shift + rng.uniform(-1.0, 1.0))
            el = math.radians(elevation + rng.uniform(-1.0, 1.0))
            direction = np.array([math.cos(el) * math.sin(azimuth), -math.cos(el) * math.cos(azimuth), math.sin(el)])
            target = target0 + np.append(rng.normal(0.0, 6.0, 2), 0.0)
            center = target + rng.uniform(*distances) * direction
            extrinsic = look_at(center, target, roll=math.radians(rng.uniform(-2.0, 2.0)))
            rig.append(RigCamera(extrinsic, float(focal * rng.uniform(0.995, 1.005)),
                                 float(0.5 + rng.uniform(-0.015, 0.015)), float(0.5 + rng.uniform(-0.015, 0.015))))
    return rig


def limit_slopes(surfaces: list[Surface], rig: list[RigCamera], aspect: float, safety: float = 0.8) -> bool:
    """Scale every height field down until each camera ray meets it once (slope below the grazing
    ratio ``-dz' / |dxy'|`` of the image corners); False if some camera looks at it edge-on."""
    corners = np.array([0.0, 1.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0, 1.0])
    for surface in surfaces:
        if not isinstance(surface, HeightSurface):
            continue
        ratios = []
        for rig_cam in rig:
            local = normalised_rays(rig_cam, *corners, aspect) @ surface.rotation.T
            horizontal = np.linalg.norm(local[:, :2], axis=1)
            ratios.append(np.min(-local[:, 2] / np.maximum(horizontal, 1e-12)))
        allowed = safety * min(ratios)
        if allowed <= 0:
            return False
        bound = surface.slope_bound(half_extent=900.0, step=3.0)
        if bound > allowed:
            scale = allowed / bound
            surface.bump_heights = surface.bump_heights * scale
    return True
