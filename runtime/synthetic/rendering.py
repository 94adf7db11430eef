"""Synthetic scenes with exact ground truth, rendered by ray casting analytic geometry (NumPy only).

A scene is analytic, textured geometry at DTU scale (millimetres, visible depths within
``425..935``) seen by a ring of calibrated cameras, like the DTU rig:

* ``"object"``: spheres, boxes and cylinders standing on a round, textured table top (the
  ground plane ``z = 0`` within a radius); rays that miss everything are background (depth 0).
* ``"heightfield"``: a smooth terrain ``z = f(x, y)`` (anisotropic Gaussian hills, hollows and
  ridges) that fills every view.
* ``"relief"``: a vertical wall facing the cameras with smooth relief along its normal.

Rendering is exact: every pixel casts the ray through its centre (the conventions of
:mod:`m3vsnet.runtime.geometry.cameras`: pixel ``(u, v)`` is at integer coordinates) and its depth is the
camera ``z`` of the first intersection, solved in closed form (planes, spheres, boxes,
cylinders) or by safeguarded Newton iteration to ``1e-9`` mm (height fields; their slope is kept
below the grazing angle of every camera ray, so each ray meets the surface exactly once and the
root is bracketed).  Colour is a function of the 3-D surface point only (procedural value noise,
stripes and Lambertian shading under a fixed light), so every view sees the same colour at the
same point: the images are photo-consistent up to 8-bit quantisation.  The texture is
band-limited to the image size (detail under ~3 pixels at the rig's nominal depth fades out, the
same for all views of a scene), so that small renderings are not aliased.

:func:`~m3vsnet.runtime.synthetic.writing.make_synthetic_scene` writes a scene in MVSNet layout plus ground truth::

    OUT/images/{id:08d}.png            OUT/gt/depth/{id:08d}.pfm     full resolution, 0 = no surface
    OUT/cams/{id:08d}_cam.txt          OUT/gt/depth_4/{id:08d}.pfm   at depth_map_camera(cam), exact
    OUT/pair.txt                       OUT/gt/masks/{id:08d}.png     255 where there is a surface
                                       OUT/gt/points.ply             points on the visible surfaces
                                       OUT/gt/scene.json             seed, kind, every parameter

:class:`SyntheticScene` is the analytic scene itself (cameras, ray casting, rendering, the
distance of points to the surfaces) for tests and for callers that want images in memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.synthetic.rig import (DEPTH_MARGIN, DEPTH_MAX, DEPTH_MIN, RigCamera, draw_rig, limit_slopes,
                                           normalised_rays)
from m3vsnet.runtime.synthetic.surfaces import HeightSurface, Surface, draw_geometry
from m3vsnet.runtime.synthetic.texture import Texture, draw_light, draw_texture

KINDS = ("object", "heightfield", "relief")
#: Size limits of a scene's images (pixels; renderings may be smaller) and of the camera rig.
MIN_SIZE, MAX_SIZE = 32, 8192
MIN_VIEWS, MAX_VIEWS = 2, 64
#: Typical depth (mm) of the rig's views, at which the texture is band-limited to the pixel size.
NOMINAL_DEPTH = 650.0
#: Colour of pixels that see no surface (RGB in [0, 1]).
BACKGROUND = (0.06, 0.06, 0.07)
#: Rays cast together: small enough for the CPU caches, and for OpenBLAS to keep the thin (N, 3) x (3, 3)
#: products on one thread (its threads cost far more than they save there, above all on a busy machine).
RAY_CHUNK = 16384


class RayHits(NamedTuple):
    """What rays hit: ``depth`` (N,) camera z (0 on a miss), ``points`` (N, 3) world (NaN on a
    miss), ``normals`` (N, 3) unit (0 on a miss), ``surface`` (N,) surface index (-1 on a miss)."""

    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    surface: np.ndarray


class Rendering(NamedTuple):
    """An image ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float64 (0 = no surface) and unit
    ``normals`` (H, W, 3) float64 in world coordinates (0 = no surface)."""

    rgb: np.ndarray
    depth: np.ndarray
    normals: np.ndarray


@dataclass
class SyntheticScene:
    """Analytic geometry, texture, light and a camera rig, all drawn from ``seed``.

    Build one with :meth:`from_seed`.  ``cameras(width, height)`` gives the calibrated views;
    ``render(cam, width, height)`` the exact image, depth and normals of any camera;
    ``cast(cam, pixels)`` the exact hits of rays through arbitrary (sub-)pixel positions;
    ``distance(points)`` how far points are from the nearest surface.
    """

    seed: int
    kind: str
    surfaces: list[Surface]
    texture: Texture
    light: np.ndarray
    rig: list[RigCamera]
    aspect: float
    ambient: float = 0.3

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def from_seed(cls, seed: int, kind: str | None = None, num_views: int = 10, aspect: float = 0.8,
                  max_attempts: int = 200) -> "SyntheticScene":
        """The scene of ``seed`` (``kind=None``: ``KINDS[seed % 3]``) seen by ``num_views`` cameras
        whose images have ``height / width = aspect``.

        Parameters are drawn until every camera sees only depths within ``DEPTH_MIN..DEPTH_MAX``
        (with ``DEPTH_MARGIN``) and every ray meets the height fields at a single point; the
        redraws come from the same seeded generator, so the result is deterministic.
        """
        seed = int(seed)
        kind = KINDS[seed % len(KINDS)] if kind is None else kind
        if kind not in KINDS:
            raise InputError(f"unknown synthetic scene kind {kind!r}; choose one of {', '.join(KINDS)}")
        if not MIN_VIEWS <= num_views <= MAX_VIEWS:
            raise InputError(f"the number of views must be {MIN_VIEWS}..{MAX_VIEWS}, not {num_views}")
        if not 0.1 <= aspect <= 10:
            raise InputError(f"the image aspect (height / width) must be 0.1..10, not {aspect:g}")
        rng = np.random.default_rng([seed & 0xFFFFFFFF, seed >> 32 & 0xFFFFFFFF, KINDS.index(kind), num_views])
        for _ in range(max_attempts):
            rig = draw_rig(rng, kind, num_views)
            surfaces = draw_geometry(rng, kind)
            if not limit_slopes(surfaces, rig, aspect):
                continue
            scene = cls(seed, kind, surfaces, draw_texture(rng, len(surfaces)), draw_light(rng, kind), rig, aspect)
            if scene._depths_in_range():
                return scene
        raise RuntimeError(f"no valid synthetic scene for seed {seed} ({kind}) in {max_attempts} draws")

    def _depths_in_range(self, samples: int = 33) -> bool:
        """Whether every camera sees depths within the range (on a grid reaching the image borders)."""
        xn, yn = np.meshgrid(np.linspace(0.0, 1.0, samples), np.linspace(0.0, 1.0, samples))
        for rig_cam in self.rig:
            dirs = normalised_rays(rig_cam, xn.ravel(), yn.ravel(), self.aspect)
            depth = self._cast_world(rig_cam.extrinsic, dirs).depth
            seen = depth[depth > 0]
            if seen.size == 0 or seen.min() < DEPTH_MIN + DEPTH_MARGIN or seen.max() > DEPTH_MAX - DEPTH_MARGIN:
                return False
        return True

    # --- cameras ----------------------------------------------------------------------------------
    @property
    def num_views(self) -> int:
        return len(self.rig)

    def camera(self, index: int, width: int, height: int) -> Camera:
        """The calibrated camera of view ``index`` for a ``width x height`` image."""
        return self.rig[index].camera(width, height)

    def cameras(self, width: int, height: int) -> list[Camera]:
        """All calibrated cameras for ``width x height`` images."""
        return [rig_cam.camera(width, height) for rig_cam in self.rig]

    # --- ray casting ------------------------------------------------------------------------------
    def _cast_world(self, extrinsic: np.ndarray, dirs: np.ndarray, guess: np.ndarray | None = None) -> RayHits:
        """Cast rays from the camera centre along world directions ``dirs`` (camera z = 1)."""
        rot, trans = extrinsic[:3, :3], extrinsic[:3, 3]
        origin = -rot.T @ trans
        best = np.full(len(dirs), np.inf)
        which = np.full(len(dirs), -1)
        for index, surface in enumerate(self.surfaces):
            t = surface.intersect(origin, dirs, t_min=1.0, guess=guess)
            closer = t < best
            best[closer] = t[closer]
            which[closer] = index
        hit = np.isfinite(best)
        depth = np.where(hit, best, 0.0)
        with np.errstate(invalid="ignore"):
            points = origin + best[:, None] * dirs
        points[~hit] = np.nan
        normals = np.zeros((len(dirs), 3))
        for index, surface in enumerate(self.surfaces):
            rows = which == index
            if rows.any():
                normals[rows] = surface.normals(points[rows])
        return RayHits(depth, points, normals, which)

    def cast(self, cam: Camera, pixels: np.ndarray, guess: np.ndarray | None = None) -> RayHits:
        """Exact hits of the rays through pixel positions ``(N, 2)`` (``(u, v)``, centres at integers).

        ``guess`` ``(N,)``: approximate depths (0 = none) where iterative solvers start; it changes
        the work, not the result.
        """
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        to_world = np.linalg.inv(cam.intrinsic).T @ cam.rotation  # pixel (u, v, 1) to a world ray with camera z = 1
        parts = []
        for i in range(0, len(pixels), RAY_CHUNK):
            dirs = pixels[i:i + RAY_CHUNK] @ to_world[:2] + to_world[2]
            parts.append(self._cast_world(cam.extrinsic, dirs, None if guess is None else guess[i:i + RAY_CHUNK]))
        if len(parts) == 1:
            return parts[0]
        return RayHits(*(np.concatenate(field) for field in zip(*parts)))

    def footprint(self, width: int) -> float:
        """Size (mm) of a pixel of a ``width``-wide image at the rig's nominal depth: the scale below
        which the texture fades out, the same for every view, so the views stay photo-consistent."""
        return NOMINAL_DEPTH / (float(np.mean([c.focal for c in self.rig])) * width)

    def shade(self, points: np.ndarray, normals: np.ndarray, surface: np.ndarray, footprint: float = 0.0
              ) -> np.ndarray:
        """Linear RGB ``(N, 3)`` in [0, 1] of surface points: albedo (band-limited to ``footprint`` mm,
        0 = full detail) times ``ambient + (1 - ambient) max(0, n.l)``; the background colour where
        ``surface`` is -1."""
        out = np.empty((len(points), 3), dtype=np.float32)
        out[:] = BACKGROUND
        hit = surface >= 0
        if hit.any():
            lambert = np.maximum(normals[hit] @ self.light, 0.0)
            light = self.ambient + (1.0 - self.ambient) * lambert
            albedo = self.texture.albedo(points[hit], surface[hit], footprint)
            out[hit] = albedo * light[:, None].astype(np.float32)
        return np.clip(out, 0.0, 1.0)

    def render(self, cam: Camera, width: int, height: int, colour: bool = True,
               footprint: float | None = None) -> Rendering:
        """Image, depth and normals of ``cam`` at ``width x height`` (``colour=False``: rgb all zero).

        The texture is band-limited to ``footprint`` (mm; default :meth:`footprint` of ``width``).
        """
        check_size(width, height)
        footprint = self.footprint(width) if footprint is None else footprint
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pixels = np.stack([u.ravel(), v.ravel()], axis=1)
        guess = None
        if width * height >= 4096 and any(isinstance(s, HeightSurface) for s in self.surfaces):
            guess = self._coarse_depth(cam, width, height).ravel()
        hits = self.cast(cam, pixels, guess)
        rgb = np.zeros((width * height, 3), dtype=np.uint8)
        if colour:
            for i in range(0, len(pixels), RAY_CHUNK):
                rows = slice(i, i + RAY_CHUNK)
                rgb[rows] = to_uint8(self.shade(hits.points[rows], hits.normals[rows], hits.surface[rows], footprint))
        return Rendering(rgb.reshape(height, width, 3), hits.depth.reshape(height, width),
                         hits.normals.reshape(height, width, 3))

    def _coarse_depth(self, cam: Camera, width: int, height: int, step: int = 4) -> np.ndarray:
        """Depth at every pixel interpolated (bilinearly) from exact depths on every ``step``-th pixel:
        a starting point for the iterative solvers of a full rendering."""
        cols, rows = -(-(width - 1) // step) + 1, -(-(height - 1) // step) + 1
        cu, cv = np.meshgrid(np.arange(cols) * float(step), np.arange(rows) * float(step))
        coarse = self.cast(cam, np.stack([cu.ravel(), cv.ravel()], axis=1)).depth.reshape(rows, cols)
        x = np.arange(width) / step
        y = np.arange(height) / step
        x0 = np.minimum(x.astype(int), cols - 2)
        y0 = np.minimum(y.astype(int), rows - 2)
        fx, fy = (x - x0)[None, :], (y - y0)[:, None]
        c00, c01 = coarse[y0][:, x0], coarse[y0][:, x0 + 1]
        c10, c11 = coarse[y0 + 1][:, x0], coarse[y0 + 1][:, x0 + 1]
        interp = (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy
        valid = np.minimum(np.minimum(c00, c01), np.minimum(c10, c11)) > 0
        return np.where(valid, interp, 0.0)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance ``(N,)`` of world points ``(N, 3)`` to the nearest surface."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.min([surface.distance(points) for surface in self.surfaces], axis=0)

    def parameters(self) -> dict:
        """Everything that defines the scene, JSON-ready."""
        return {"seed": self.seed, "kind": self.kind, "units": "mm", "up": [0.0, 0.0, 1.0],
                "surfaces": [s.parameters() for s in self.surfaces], "texture": self.texture.parameters(),
                "light_direction": self.light.tolist(), "ambient": self.ambient, "background": list(BACKGROUND),
                "shading": "albedo * (ambient + (1 - ambient) * max(0, n . light)), then round(255 * rgb)",
                "cameras": [{"extrinsic": c.extrinsic.tolist(), "focal_over_width": c.focal,
                             "principal_point_over_size": [c.center_x, c.center_y]} for c in self.rig],
                "aspect": self.aspect}


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Quantise linear RGB in [0, 1] to uint8 (rounding)."""
    return np.clip(np.rint(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)


def check_size(width: int, height: int, smallest: int = 1) -> None:
    for name, value in (("width", width), ("height", height)):
        if not isinstance(value, (int, np.integer)) or not smallest <= value <= MAX_SIZE:
            raise InputError(f"the image {name} must be an integer in {smallest}..{MAX_SIZE}, not {value!r}")
