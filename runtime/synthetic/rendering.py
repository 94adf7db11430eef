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

:func:`make_synthetic_scene` writes a scene in MVSNet layout plus ground truth::

    OUT/images/{id:08d}.png            OUT/gt/depth/{id:08d}.pfm     full resolution, 0 = no surface
    OUT/cams/{id:08d}_cam.txt          OUT/gt/depth_4/{id:08d}.pfm   at depth_map_camera(cam), exact
    OUT/pair.txt                       OUT/gt/masks/{id:08d}.png     255 where there is a surface
                                       OUT/gt/points.ply             points on the visible surfaces
                                       OUT/gt/scene.json             seed, kind, every parameter

:class:`SyntheticScene` is the analytic scene itself (cameras, ray casting, rendering, the
distance of points to the surfaces) for tests and for callers that want images in memory.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, look_at
from m3vsnet.runtime.layouts.colmap import triangulation_score  # MVSNet's view-selection score
from m3vsnet.runtime.errors import InputError

KINDS = ("object", "heightfield", "relief")
#: The depth range of every synthetic camera (DTU's): ``DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX``.
DEPTH_MIN, DEPTH_MAX, DEPTH_NUM = 425.0, 935.0, 192
DEPTH_INTERVAL = (DEPTH_MAX - DEPTH_MIN) / (DEPTH_NUM - 1)
#: Visible depths keep at least this far (mm) inside ``DEPTH_MIN..DEPTH_MAX``.
DEPTH_MARGIN = 12.0
#: Size limits of a scene's images (pixels; renderings may be smaller) and of the camera rig.
MIN_SIZE, MAX_SIZE = 32, 8192
MIN_VIEWS, MAX_VIEWS = 2, 64
#: Newton iterations allowed for a height-field ray, and the tolerance on the ray parameter (mm).
NEWTON_ITERATIONS, NEWTON_TOLERANCE = 60, 1e-9
#: Typical depth (mm) of the rig's views, at which the texture is band-limited to the pixel size.
NOMINAL_DEPTH = 650.0
#: Colour of pixels that see no surface (RGB in [0, 1]).
BACKGROUND = (0.06, 0.06, 0.07)
#: Side of the voxel (mm) that thins the ground-truth point cloud to about one point per voxel.
POINT_SPACING = 1.0

_NOISE_SIDE = 64  # lattice of the value noise, periodic with this many cells
#: Rays cast together: small enough for the CPU caches, and for OpenBLAS to keep the thin (N, 3) x (3, 3)
#: products on one thread (its threads cost far more than they save there, above all on a busy machine).
_CHUNK = 16384


# --- surfaces -------------------------------------------------------------------------------------
class Surface:
    """One analytic surface.  Rays are ``origin + t * dirs``; ``t`` is returned as ``inf`` on a miss.

    With ``dirs`` scaled to camera ``z = 1`` (as :meth:`SyntheticScene.cast` does), ``t`` is depth.
    """

    kind = "surface"

    def intersect(self, origin: np.ndarray, dirs: np.ndarray, t_min: float,
                  guess: np.ndarray | None = None) -> np.ndarray:
        """Ray parameters ``(N,)`` of the first hits beyond ``t_min`` (``guess``: a starting value for
        iterative solvers, ignored by closed-form ones)."""
        raise NotImplementedError

    def normals(self, points: np.ndarray) -> np.ndarray:
        """Unit outward normals ``(N, 3)`` at points ``(N, 3)`` lying on the surface."""
        raise NotImplementedError

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance ``(N,)`` of points to the surface (to first order for height fields)."""
        raise NotImplementedError

    def parameters(self) -> dict:
        raise NotImplementedError


@dataclass
class Disc(Surface):
    """The ground plane ``z = 0`` within ``radius`` of the origin (``inf``: the whole plane), normal ``+z``."""

    radius: float
    kind = "disc"

    def intersect(self, origin, dirs, t_min, guess=None):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / dirs[:, 2]
        x = origin[0] + t * dirs[:, 0]
        y = origin[1] + t * dirs[:, 1]
        hit = (t > t_min) & (x * x + y * y <= self.radius ** 2)
        return np.where(hit, t, np.inf)

    def normals(self, points):
        out = np.zeros_like(points)
        out[:, 2] = 1.0
        return out

    def distance(self, points):
        radial = np.hypot(points[:, 0], points[:, 1])
        return np.hypot(points[:, 2], np.maximum(radial - self.radius, 0.0))

    def parameters(self):
        return {"type": self.kind, "radius": self.radius}


@dataclass
class Sphere(Surface):
    center: np.ndarray
    radius: float
    kind = "sphere"

    def intersect(self, origin, dirs, t_min, guess=None):
        oc = origin - self.center
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = dirs @ oc
        c = oc @ oc - self.radius ** 2
        disc = b * b - a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        near = (-b - root) / a
        far = (-b + root) / a
        t = np.where(near > t_min, near, far)
        return np.where((disc >= 0) & (t > t_min), t, np.inf)

    def normals(self, points):
        return (points - self.center) / self.radius

    def distance(self, points):
        return np.abs(np.linalg.norm(points - self.center, axis=1) - self.radius)

    def parameters(self):
        return {"type": self.kind, "center": self.center.tolist(), "radius": self.radius}


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box(Surface):
    """A box with half sizes ``half``, turned by ``yaw`` (radians) about the vertical through ``center``."""

    center: np.ndarray
    half: np.ndarray
    yaw: float
    kind = "box"

    @property
    def _rot(self) -> np.ndarray:  # box frame -> world
        return _rot_z(self.yaw)

    def intersect(self, origin, dirs, t_min, guess=None):
        o = (origin - self.center) @ self._rot
        d = dirs @ self._rot
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-self.half - o) / d
            t2 = (self.half - o) / d
        t_near = np.fmax.reduce(np.fmin(t1, t2), axis=1)  # fmin/fmax skip the NaN of 0/0
        t_far = np.fmin.reduce(np.fmax(t1, t2), axis=1)
        hit = (t_near <= t_far) & (t_near > t_min)
        return np.where(hit, t_near, np.inf)

    def normals(self, points):
        local = (points - self.center) @ self._rot
        axis = np.argmax(np.abs(local) / self.half, axis=1)
        out = np.zeros_like(local)
        rows = np.arange(len(local))
        out[rows, axis] = np.sign(local[rows, axis])
        return out @ self._rot.T

    def distance(self, points):
        local = np.abs((points - self.center) @ self._rot) - self.half
        outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
        inside = np.minimum(local.max(axis=1), 0.0)
        return np.abs(outside + inside)

    def parameters(self):
        return {"type": self.kind, "center": self.center.tolist(), "half_size": self.half.tolist(),
                "yaw_radians": self.yaw}


@dataclass
class Cylinder(Surface):
    """A vertical cylinder of ``radius`` around ``(x, y)`` from ``z = 0`` to ``height``, with caps."""

    x: float
    y: float
    radius: float
    height: float
    kind = "cylinder"

    def intersect(self, origin, dirs, t_min, guess=None):
        ox, oy = origin[0] - self.x, origin[1] - self.y
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - self.radius ** 2
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        z_side = origin[2] + side * dz
        side_ok = (disc >= 0) & (a > 0) & (side > t_min) & (z_side >= 0) & (z_side <= self.height)
        best = np.where(side_ok, side, np.inf)
        for z_cap in (self.height, 0.0):
            with np.errstate(divide="ignore", invalid="ignore"):
                cap = (z_cap - origin[2]) / dz
            cx, cy = ox + cap * dx, oy + cap * dy
            cap_ok = (cap > t_min) & (cx * cx + cy * cy <= self.radius ** 2)
            best = np.where(cap_ok & (cap < best), cap, best)
        return best

    def normals(self, points):
        rel = points - np.array([self.x, self.y, 0.0])
        radial = np.hypot(rel[:, 0], rel[:, 1])
        on_top = np.abs(rel[:, 2] - self.height) < 1e-6 * max(self.height, 1.0)
        on_bottom = np.abs(rel[:, 2]) < 1e-6 * max(self.height, 1.0)
        out = np.zeros_like(points)
        side = ~(on_top | on_bottom)
        out[side, 0] = rel[side, 0] / radial[side]
        out[side, 1] = rel[side, 1] / radial[side]
        out[on_top, 2] = 1.0
        out[on_bottom, 2] = -1.0
        return out

    def distance(self, points):
        rel = points - np.array([self.x, self.y, self.height / 2])
        d_radial = np.hypot(rel[:, 0], rel[:, 1]) - self.radius
        d_axial = np.abs(rel[:, 2]) - self.height / 2
        outside = np.hypot(np.maximum(d_radial, 0.0), np.maximum(d_axial, 0.0))
        inside = np.minimum(np.maximum(d_radial, d_axial), 0.0)
        return np.abs(outside + inside)

    def parameters(self):
        return {"type": self.kind, "center_xy": [self.x, self.y], "radius": self.radius, "height": self.height}


@dataclass
class HeightSurface(Surface):
    """``z' = f(x', y')`` in a local frame (``(x', y', z') = rotation @ (X - origin)``), a sum of
    anisotropic Gaussian bumps (round hills, elongated ridges and grooves)::

        f(p) = sum_i A_i exp(-1/2 (p - m_i)^T Q_i (p - m_i)),   Q_i = R(a_i) diag(s_i1^-2, s_i2^-2) R(a_i)^T

    Rays must descend (``dz' < 0``) with ``|grad f| |d_xy'| < -dz'``: then ``z' - f`` is strictly
    decreasing along the ray, there is exactly one intersection, and it is bracketed by the
    heights ``f`` can take.  :class:`SyntheticScene` keeps the slope below what its cameras need.
    """

    rotation: np.ndarray       # world -> local
    origin: np.ndarray
    bump_centers: np.ndarray   # (B, 2) m_i
    bump_sigmas: np.ndarray    # (B, 2) s_i1, s_i2 (mm)
    bump_angles: np.ndarray    # (B,) a_i (radians)
    bump_heights: np.ndarray   # (B,) A_i (mm)
    kind = "height"

    @property
    def precisions(self) -> np.ndarray:
        """``(B, 2, 2)`` matrices ``Q_i``."""
        c, s = np.cos(self.bump_angles), np.sin(self.bump_angles)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        return rot @ (np.eye(2) / self.bump_sigmas[:, None, :] ** 2) @ np.swapaxes(rot, 1, 2)

    def height(self, xy: np.ndarray, with_gradient: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """``f`` at local points ``(N, 2)`` and (optionally) its gradient ``(N, 2)``."""
        f, gx, gy = self._height_xy(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), with_gradient)
        return f, (np.stack([gx, gy], axis=1) if with_gradient else None)

    def _height_xy(self, x: np.ndarray, y: np.ndarray, with_gradient: bool = True):
        """``f``, ``df/dx``, ``df/dy`` at contiguous coordinate arrays (gradients ``None`` if not wanted)."""
        count = len(x)
        f = np.zeros(count)
        gx, gy = (np.zeros(count), np.zeros(count)) if with_gradient else (None, None)
        dx, dy, qx, qy, value = (np.empty(count) for _ in range(5))
        for (mx, my), q, amp in zip(self.bump_centers, self.precisions, self.bump_heights):
            np.subtract(x, mx, out=dx)
            np.subtract(y, my, out=dy)
            np.multiply(dx, q[0, 0], out=qx)            # (qx, qy) = Q (p - m)
            qx += q[0, 1] * dy
            np.multiply(dy, q[1, 1], out=qy)
            qy += q[1, 0] * dx
            np.multiply(dx, qx, out=value)
            value += dy * qy
            value *= -0.5
            np.exp(value, out=value)
            value *= amp
            f += value
            if with_gradient:
                qx *= value
                qy *= value
                gx -= qx
                gy -= qy
        return f, gx, gy

    @property
    def height_bounds(self) -> tuple[float, float]:
        """Lower and upper bounds of ``f`` everywhere."""
        return float(np.minimum(self.bump_heights, 0).sum()), float(np.maximum(self.bump_heights, 0).sum())

    def slope_bound(self, half_extent: float, step: float = 2.0) -> float:
        """An upper bound of ``|grad f|`` over the square ``|x'|, |y'| <= half_extent``: the largest
        gradient on a grid of spacing ``step`` plus a bound of the Hessian (``sum |A_i| max eig Q_i``)
        times the grid's half diagonal."""
        axis = np.arange(-half_extent, half_extent + step, step)
        gx, gy = np.meshgrid(axis, axis)
        _, grad = self.height(np.stack([gx.ravel(), gy.ravel()], axis=1))
        hessian = float(np.sum(np.abs(self.bump_heights) / self.bump_sigmas.min(axis=1) ** 2))
        return float(np.linalg.norm(grad, axis=1).max()) + hessian * step / math.sqrt(2.0)

    def _to_local(self, points: np.ndarray) -> np.ndarray:
        return (points - self.origin) @ self.rotation.T

    def intersect(self, origin, dirs, t_min, guess=None):
        o = self.rotation @ (origin - self.origin)
        d = dirs @ self.rotation.T
        result = np.full(len(d), np.inf)
        low, high = self.height_bounds
        if o[2] <= high and o[2] <= self._height_xy(o[:1], o[1:2], False)[0][0]:
            return result  # the camera is below the surface
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = np.maximum((high - o[2]) / dz, t_min)   # z' = high: g >= 0
            hi = (low - o[2]) / dz                       # z' = low:  g <= 0
        rays = np.nonzero((dz < -1e-12) & (hi > t_min))[0]
        if rays.size < len(d):
            lo, hi, dz = lo[rays], hi[rays], dz[rays]
        dx, dy = np.ascontiguousarray(d[rays, 0]), np.ascontiguousarray(d[rays, 1])
        t = -o[2] / dz                                   # start on the plane z' = 0, or at the guess
        if guess is not None:
            start = guess[rays]
            t = np.where(start > 0, start, t)
        t = np.clip(t, lo, hi)
        active = None  # all rays; an index array once most have converged
        for _ in range(NEWTON_ITERATIONS):
            if active is None:
                ta, la, ha, dza, dxa, dya = t, lo, hi, dz, dx, dy
            else:
                ta, la, ha, dza, dxa, dya = t[active], lo[active], hi[active], dz[active], dx[active], dy[active]
            f, gx, gy = self._height_xy(o[0] + ta * dxa, o[1] + ta * dya)
            g = o[2] + ta * dza - f
            slope = dza - gx * dxa - gy * dya            # dg/dt < 0 under the slope limit
            above = g > 0
            la = np.where(above, ta, la)
            ha = np.where(above, ha, ta)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.where(slope < 0, -g / slope, np.inf)
            new = ta + step
            converged = np.abs(step) <= NEWTON_TOLERANCE
            bisect = ~converged & ((new < la) | (new > ha))   # Newton left the bracket
            new = np.where(bisect, 0.5 * (la + ha), new)
            if active is None:
                t, lo, hi = new, la, ha
                remaining = np.nonzero(~converged)[0]
            else:
                t[active], lo[active], hi[active] = new, la, ha
                remaining = active[~converged]
            if remaining.size == 0:
                break
            if active is not None or remaining.size < len(t) // 4:
                active = remaining
        result[rays] = t
        return result

    def normals(self, points):
        local = self._to_local(points)
        _, grad = self.height(local[:, :2])
        n_local = np.concatenate([-grad, np.ones((len(grad), 1))], axis=1)
        n_local /= np.linalg.norm(n_local, axis=1, keepdims=True)
        return n_local @ self.rotation

    def distance(self, points):
        local = self._to_local(points)
        f, grad = self.height(local[:, :2])
        return np.abs(local[:, 2] - f) / np.sqrt(1.0 + np.sum(grad ** 2, axis=1))

    def parameters(self):
        return {"type": self.kind, "formula": "z' = sum_i A_i exp(-1/2 (p - m_i)^T Q_i (p - m_i)), p = (x', y'), "
                "(x', y', z') = rotation @ (X - origin), Q_i = R(a_i) diag(s_i1^-2, s_i2^-2) R(a_i)^T",
                "rotation": self.rotation.tolist(), "origin": self.origin.tolist(),
                "bump_centers": self.bump_centers.tolist(), "bump_sigmas": self.bump_sigmas.tolist(),
                "bump_angles": self.bump_angles.tolist(), "bump_heights": self.bump_heights.tolist(),
                "bump_precisions": self.precisions.tolist()}


# --- texture --------------------------------------------------------------------------------------
@dataclass
class Texture:
    """Albedo of a surface point: two colours per surface mixed by coarse value noise, modulated by
    multi-octave value noise and stripes, all evaluated at the world point (so it is view-independent)."""

    colour_a: np.ndarray       # (S, 3) per surface
    colour_b: np.ndarray       # (S, 3)
    stripe_dirs: np.ndarray    # (S, 3) unit vectors
    stripe_periods: np.ndarray  # (S,) mm
    stripe_weights: np.ndarray  # (S,)
    lattice: np.ndarray        # (_NOISE_SIDE ** 3,) float32 in [0, 1]
    octave_cells: np.ndarray   # (O,) mm
    octave_weights: np.ndarray  # (O,)
    octave_rotations: np.ndarray  # (O, 3, 3)
    octave_offsets: np.ndarray  # (O, 3) in cells

    def _noise(self, points: np.ndarray, cell: float, rotation: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Smooth value noise in [0, 1] at float32 points ``(N, 3)``: trilinear interpolation, with
        smoothstep weights, of a periodic random lattice of spacing ``cell`` (mm), turned by ``rotation``."""
        p = points @ (rotation.T / cell).astype(np.float32)
        p += offset.astype(np.float32)
        base = np.floor(p)
        w = p - base
        w = w * w * (3.0 - 2.0 * w)
        i = base.astype(np.int32) % _NOISE_SIDE
        j = (i + 1) % _NOISE_SIDE
        side = _NOISE_SIDE
        xs = (i[:, 0] * (side * side), j[:, 0] * (side * side))
        ys = (i[:, 1] * side, j[:, 1] * side)
        zs = (i[:, 2], j[:, 2])
        lat = self.lattice
        wx, wy, wz = (np.ascontiguousarray(w[:, k]) for k in range(3))
        result = np.zeros(len(p), dtype=np.float32)
        for a in (0, 1):
            fx = wx if a else 1.0 - wx
            for b in (0, 1):
                fxy = fx * (wy if b else 1.0 - wy)
                xy = xs[a] + ys[b]
                near, far = lat[xy + zs[0]], lat[xy + zs[1]]
                far -= near
                far *= wz
                far += near
                far *= fxy
                result += far
        return result

    def albedo(self, points: np.ndarray, surface: np.ndarray, footprint: float = 0.0) -> np.ndarray:
        """RGB albedo ``(N, 3)`` in [0, 1] of world points ``(N, 3)`` on surfaces ``surface`` ``(N,)``.

        ``footprint`` (mm per pixel) band-limits the texture like a camera's optics: detail finer than
        about 3 pixels fades out (none is dropped at 0), so that images are not aliased.
        """
        points = np.asarray(points, dtype=np.float32)
        detail = np.zeros(len(points), dtype=np.float32)
        mix = None
        total = 0.0
        for o, (cell, weight) in enumerate(zip(self.octave_cells, self.octave_weights)):
            weight = weight * _band_limit(cell, footprint)
            if mix is None:  # the coarsest octave also mixes the two colours
                mix = self._noise(points, cell, self.octave_rotations[o], self.octave_offsets[o])
                octave = mix
            elif weight > 0:
                octave = self._noise(points, cell, self.octave_rotations[o], self.octave_offsets[o])
            else:
                continue
            detail += np.float32(weight) * octave
            total += weight
        detail /= np.float32(max(total, 1e-6))
        detail = np.clip((detail - 0.5) * 2.2 + 0.5, 0.0, 1.0)  # restore the contrast the sum averaged out
        mix = np.clip((mix - 0.5) * 2.5 + 0.5, 0.0, 1.0)[:, None]
        colour = self.colour_a[surface] * (1.0 - mix) + self.colour_b[surface] * mix
        wave = (2 * np.pi / self.stripe_periods[:, None] * self.stripe_dirs).astype(np.float32)[surface]
        phase = np.einsum("ij,ij->i", points, wave)
        fade = np.array([_band_limit(period, footprint) for period in self.stripe_periods], dtype=np.float32)
        weight = (self.stripe_weights * fade).astype(np.float32)[surface]
        stripes = 1.0 - weight + weight * (0.5 + 0.5 * np.sin(phase))
        luminance = (0.25 + 0.75 * detail) * stripes
        return (colour * luminance[:, None]).astype(np.float32)

    def parameters(self) -> dict:
        return {"colour_a": self.colour_a.tolist(), "colour_b": self.colour_b.tolist(),
                "stripe_directions": self.stripe_dirs.tolist(), "stripe_periods_mm": self.stripe_periods.tolist(),
                "stripe_weights": self.stripe_weights.tolist(), "octave_cells_mm": self.octave_cells.tolist(),
                "octave_weights": self.octave_weights.tolist(), "mix": "the first (coarsest) octave",
                "noise": f"value noise on a periodic {_NOISE_SIDE}^3 lattice drawn from the seed"}


def _band_limit(size: float, footprint: float) -> float:
    """Weight of texture detail of ``size`` (mm) in pixels of ``footprint`` (mm): 1 from 4 pixels up,
    0 below 2, linear between."""
    if footprint <= 0:
        return 1.0
    return float(np.clip((size / footprint - 2.0) / 2.0, 0.0, 1.0))


# --- cameras --------------------------------------------------------------------------------------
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


# --- the scene ------------------------------------------------------------------------------------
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
            rig = _draw_rig(rng, kind, num_views)
            surfaces = _draw_geometry(rng, kind)
            if not _limit_slopes(surfaces, rig, aspect):
                continue
            scene = cls(seed, kind, surfaces, _draw_texture(rng, len(surfaces)), _draw_light(rng, kind), rig, aspect)
            if scene._depths_in_range():
                return scene
        raise RuntimeError(f"no valid synthetic scene for seed {seed} ({kind}) in {max_attempts} draws")

    def _depths_in_range(self, samples: int = 33) -> bool:
        """Whether every camera sees depths within the range (on a grid reaching the image borders)."""
        xn, yn = np.meshgrid(np.linspace(0.0, 1.0, samples), np.linspace(0.0, 1.0, samples))
        for rig_cam in self.rig:
            dirs = _normalised_rays(rig_cam, xn.ravel(), yn.ravel(), self.aspect)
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
        for i in range(0, len(pixels), _CHUNK):
            dirs = pixels[i:i + _CHUNK] @ to_world[:2] + to_world[2]
            parts.append(self._cast_world(cam.extrinsic, dirs, None if guess is None else guess[i:i + _CHUNK]))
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
        _check_size(width, height)
        footprint = self.footprint(width) if footprint is None else footprint
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pixels = np.stack([u.ravel(), v.ravel()], axis=1)
        guess = None
        if width * height >= 4096 and any(isinstance(s, HeightSurface) for s in self.surfaces):
            guess = self._coarse_depth(cam, width, height).ravel()
        hits = self.cast(cam, pixels, guess)
        rgb = np.zeros((width * height, 3), dtype=np.uint8)
        if colour:
            for i in range(0, len(pixels), _CHUNK):
                rows = slice(i, i + _CHUNK)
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


def _normalised_rays(rig_cam: RigCamera, xn: np.ndarray, yn: np.ndarray, aspect: float) -> np.ndarray:
    """World directions (camera z = 1) through normalised image positions (0..1 across the image)."""
    x = (xn - rig_cam.center_x) / rig_cam.focal
    y = (yn - rig_cam.center_y) * aspect / rig_cam.focal
    cam_dirs = np.stack([x, y, np.ones_like(x)], axis=1)
    return cam_dirs @ rig_cam.extrinsic[:3, :3]


def _check_size(width: int, height: int, smallest: int = 1) -> None:
    for name, value in (("width", width), ("height", height)):
        if not isinstance(value, (int, np.integer)) or not smallest <= value <= MAX_SIZE:
            raise InputError(f"the image {name} must be an integer in {smallest}..{MAX_SIZE}, not {value!r}")


# --- drawing the parameters -----------------------------------------------------------------------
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


def _draw_rig(rng: np.random.Generator, kind: str, num_views: int) -> list[RigCamera]:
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


def _draw_height_surface(rng: np.random.Generator, rotation: np.ndarray, bumps: int, spread: float,
                         sigmas: tuple[float, float], heights: tuple[float, float], ridges: int) -> HeightSurface:
    """``bumps`` round-ish hills and hollows plus ``ridges`` long, narrow ridges or grooves."""
    count = bumps + ridges
    sigma = rng.uniform(*sigmas, (count, 2))
    sigma[:bumps, 1] = sigma[:bumps, 0] * rng.uniform(0.7, 1.0, bumps)
    sigma[bumps:, 0] = rng.uniform(2.5, 5.0, ridges) * sigma[bumps:, 1]
    sigma[bumps:, 1] *= 0.4
    height = rng.uniform(*heights, count)
    height[bumps:] *= 0.5
    return HeightSurface(rotation, np.zeros(3), rng.uniform(-spread, spread, (count, 2)), sigma,
                         rng.uniform(0.0, np.pi, count), height)


def _draw_geometry(rng: np.random.Generator, kind: str) -> list[Surface]:
    if kind == "heightfield":
        return [_draw_height_surface(rng, np.eye(3), int(rng.integers(5, 9)), 260.0, (35.0, 110.0),
                                     (-30.0, 70.0), int(rng.integers(1, 4)))]
    if kind == "relief":
        # Local frame: x' = world x, y' = world z (up), z' = -world y (the wall's normal, towards the rig).
        rotation = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
        return [_draw_height_surface(rng, rotation, int(rng.integers(6, 11)), 220.0, (20.0, 70.0),
                                     (-15.0, 40.0), int(rng.integers(2, 5)))]
    surfaces: list[Surface] = [Disc(float(rng.uniform(260.0, 380.0)))]
    for _ in range(int(rng.integers(2, 6))):
        x, y = rng.uniform(-130.0, 130.0, 2)
        shape = rng.choice(["sphere", "box", "cylinder"])
        if shape == "sphere":
            radius = rng.uniform(35.0, 70.0)
            surfaces.append(Sphere(np.array([x, y, radius * rng.uniform(0.6, 1.0)]), float(radius)))
        elif shape == "box":
            half = rng.uniform([25.0, 25.0, 15.0], [60.0, 60.0, 60.0])
            surfaces.append(Box(np.array([x, y, half[2]]), half, float(rng.uniform(0.0, np.pi))))
        else:
            surfaces.append(Cylinder(float(x), float(y), float(rng.uniform(25.0, 50.0)),
                                     float(rng.uniform(50.0, 130.0))))
    return surfaces


def _limit_slopes(surfaces: list[Surface], rig: list[RigCamera], aspect: float, safety: float = 0.8) -> bool:
    """Scale every height field down until each camera ray meets it once (slope below the grazing
    ratio ``-dz' / |dxy'|`` of the image corners); False if some camera looks at it edge-on."""
    corners = np.array([0.0, 1.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0, 1.0])
    for surface in surfaces:
        if not isinstance(surface, HeightSurface):
            continue
        ratios = []
        for rig_cam in rig:
            local = _normalised_rays(rig_cam, *corners, aspect) @ surface.rotation.T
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


def _draw_texture(rng: np.random.Generator, count: int) -> Texture:
    def colours() -> np.ndarray:
        hue = rng.uniform(0.0, 1.0, count)[:, None]
        saturation = rng.uniform(0.25, 0.8, count)[:, None]
        value = rng.uniform(0.75, 1.0, count)[:, None]
        rgb = np.clip(np.abs((hue * 6.0 + np.array([0.0, 4.0, 2.0])) % 6.0 - 3.0) - 1.0, 0.0, 1.0)
        return (value * (1.0 - saturation + saturation * rgb)).astype(np.float32)

    def rotation() -> np.ndarray:
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        return q * np.sign(np.diag(r))

    dirs = rng.normal(size=(count, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    octaves = 3
    return Texture(colours(), colours(), dirs, rng.uniform(6.0, 20.0, count), rng.uniform(0.0, 0.35, count),
                   rng.random(_NOISE_SIDE ** 3, dtype=np.float32), np.array([28.0, 11.0, 4.5]),
                   np.array([0.4, 0.35, 0.25]), np.stack([rotation() for _ in range(octaves)]),
                   rng.uniform(0.0, _NOISE_SIDE, (octaves, 3)))


def _draw_light(rng: np.random.Generator, kind: str) -> np.ndarray:
    if kind == "relief":  # from in front of the wall, obliquely (so that the relief shows)
        light = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0), -0.7, rng.uniform(0.4, 1.0)])
    else:
        azimuth, elevation = rng.uniform(0.0, 2 * np.pi), rng.uniform(np.radians(35.0), np.radians(70.0))
        light = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return light / np.linalg.norm(light)


# --- view selection and the ground-truth cloud ----------------------------------------------------
def view_selection(cams: list[Camera], depths: list[np.ndarray], max_sources: int = 10, samples: int = 40,
                   consistency: float = 0.005) -> dict[int, list[tuple[int, float]]]:
    """pair.txt entries from exact depth maps: for each reference, the sum over a ``samples``-wide grid
    of its surface points that a source also sees (same depth within ``consistency``, relative) of
    MVSNet's score ``exp(-(theta - 5)^2 / (2 sigma^2))`` (theta the triangulation angle in degrees,
    sigma 1 below 5 degrees, 10 above), best first, at most ``max_sources``."""
    pairs: dict[int, list[tuple[int, float]]] = {}
    for ref, (cam, depth) in enumerate(zip(cams, depths)):
        height, width = depth.shape
        step = max(1, width // samples)
        v, u = np.mgrid[step // 2:height:step, step // 2:width:step]
        d = depth[v, u]
        ok = d > 0
        points = cam.unproject(np.stack([u[ok], v[ok]], axis=1).astype(np.float64), d[ok])
        scores = []
        for src, (src_cam, src_depth) in enumerate(zip(cams, depths)):
            if src == ref:
                continue
            pix, z = src_cam.project(points)
            col, row = np.rint(pix[:, 0]), np.rint(pix[:, 1])
            h, w = src_depth.shape
            inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
            seen = np.zeros(len(points), dtype=bool)
            found = src_depth[row[inside].astype(int), col[inside].astype(int)]
            seen[inside] = np.abs(found - z[inside]) <= consistency * z[inside]
            if not seen.any():
                continue
            score = triangulation_score(cam.center - points[seen], src_cam.center - points[seen])
            if score > 0:
                scores.append((src, score))
        scores.sort(key=lambda item: -item[1])
        pairs[ref] = scores[:max_sources]
    return pairs


def surface_points(cams: list[Camera], renderings: list[Rendering], spacing: float = POINT_SPACING
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, normals and colours of the surface points of the pixels of every view (every
    ``stride``-th pixel, the stride making about 320 samples across), thinned to the first point in
    each voxel of side ``spacing`` (mm): a cloud on exactly the surfaces the views see."""
    all_points, all_normals, all_colours = [], [], []
    for cam, rendering in zip(cams, renderings):
        stride = max(1, round(rendering.depth.shape[1] / 320))
        depth = rendering.depth[::stride, ::stride]
        v, u = np.nonzero(depth > 0)
        pixels = np.stack([u, v], axis=1) * float(stride)
        all_points.extend(cam.unproject(pixels[i:i + _CHUNK], depth[v[i:i + _CHUNK], u[i:i + _CHUNK]])
                          for i in range(0, len(pixels), _CHUNK))
        all_normals.append(rendering.normals[::stride, ::stride][v, u])
        all_colours.append(rendering.rgb[::stride, ::stride][v, u])
    points = np.concatenate(all_points)
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    cells = np.clip(np.floor(points / spacing).astype(np.int64) + (1 << 20), 0, (1 << 21) - 1)
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    _, first = np.unique(keys, return_index=True)
    first.sort()
    return points[first], np.concatenate(all_normals)[first], np.concatenate(all_colours)[first]


def write_points_ply(path: str | os.PathLike, points: np.ndarray, normals: np.ndarray, colours: np.ndarray) -> None:
    """Write a binary little-endian PLY ``x y z nx ny nz red green blue`` atomically."""
    from plyfile import PlyData, PlyElement

    from m3vsnet.runtime.formats.atomic import atomic_path

    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
                                          ("nz", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, name in enumerate("xyz"):
        vertex[name] = points[:, i]
        vertex["n" + name] = normals[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = colours[:, i]
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<",
                  comments=["m3vsnet synthetic ground truth (mm)"])
    with atomic_path(path) as tmp:
        ply.write(str(tmp))


# --- writing a scene ------------------------------------------------------------------------------
_OWN_PATTERNS = (("images", "*.png"), ("cams", "*_cam.txt"), ("gt/depth", "*.pfm"), ("gt/depth_4", "*.pfm"),
                 ("gt/masks", "*.png"))


def _prepare_folder(out: Path) -> None:
    """Make ``out`` ready: new or empty, or a previous synthetic scene (whose view files are removed)."""
    if out.exists() and not out.is_dir():
        raise InputError("the output of a synthetic scene must be a folder, but a file is there", out)
    if out.is_dir() and any(out.iterdir()):
        if not (out / "gt" / "scene.json").is_file():
            raise InputError("the output folder is not empty and holds no synthetic scene to replace", out)
        for folder, pattern in _OWN_PATTERNS:
            for stale in (out / folder).glob(pattern):
                stale.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder ({exc.strerror})", out) from None


def make_synthetic_scene(out: str | os.PathLike, seed: int, kind: str | None = None, width: int = 640,
                         height: int = 512, num_views: int = 10, progress: bool = False) -> Path:
    """Render the synthetic scene of ``seed`` into ``out`` (MVSNet layout plus ``gt/``); returns ``out``.

    ``kind`` is one of :data:`KINDS` (``None``: chosen by the seed).  The same arguments always
    give the same files.  ``out`` must be new, empty, or a synthetic scene written before (which
    is replaced).  The ground truth at 1/4 is rendered at ``depth_map_camera(cam)`` with
    ``width // 4 x height // 4`` pixels, whose pixel ``(u, v)`` is the full image's ``(4u, 4v)``.
    """
    from tqdm import tqdm

    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.formats.camfile import write_cam
    from m3vsnet.runtime.formats.images import write_image
    from m3vsnet.runtime.formats.pairfile import write_pairs
    from m3vsnet.runtime.formats.pfm import write_pfm

    out = Path(out)
    _check_size(width, height, MIN_SIZE)
    scene = SyntheticScene.from_seed(seed, kind, num_views, aspect=height / width)
    _prepare_folder(out)
    cams = scene.cameras(width, height)
    renderings = []
    for view, cam in enumerate(tqdm(cams, desc=f"synth {scene.kind} {seed}", unit="view", disable=not progress)):
        rendering = scene.render(cam, width, height)
        quarter = scene.render(depth_map_camera(cam), width // 4, height // 4, colour=False)
        name = f"{view:08d}"
        write_image(out / "images" / f"{name}.png", rendering.rgb)
        write_cam(out / "cams" / f"{name}_cam.txt", cam)
        write_pfm(out / "gt" / "depth" / f"{name}.pfm", rendering.depth.astype(np.float32))
        write_pfm(out / "gt" / "depth_4" / f"{name}.pfm", quarter.depth.astype(np.float32))
        write_image(out / "gt" / "masks" / f"{name}.png", np.where(rendering.depth > 0, 255, 0).astype(np.uint8))
        renderings.append(rendering)
    depths = [r.depth for r in renderings]
    write_pairs(out / "pair.txt", view_selection(cams, depths))
    points, normals, colours = surface_points(cams, renderings)
    write_points_ply(out / "gt" / "points.ply", points, normals, colours)
    seen = np.concatenate([d[d > 0] for d in depths])
    info = {"format": "m3vsnet-synthetic", "version": 1, "width": width, "height": height, "num_views": num_views,
            "depth_min": DEPTH_MIN, "depth_max": DEPTH_MAX, "depth_num": DEPTH_NUM,
            "depth_seen": [float(seen.min()), float(seen.max())] if seen.size else None,
            "valid_fraction": float(np.mean([np.mean(d > 0) for d in depths])), "points": int(len(points)),
            "point_spacing_mm": POINT_SPACING, "depth_4_camera": "depth_map_camera(cam): K rows 1-2 divided by 4",
            **scene.parameters()}
    atomic_write_text(out / "gt" / "scene.json", json.dumps(info, indent=1) + "\n")
    return out


def synthetic_views(width: int, height: int, num_views: int, seed: int = 7) -> tuple[list[np.ndarray], list[Camera]]:
    """A synthetic scene's first view and its ``num_views - 1`` best sources at ``width x height``:
    (uint8 RGB images, Cameras), rendered in a temporary folder and read back as the runtime reads a
    scene (the export's verification and calibration views: real surfaces, textures, a DTU-like rig)."""
    import tempfile

    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    with tempfile.TemporaryDirectory(prefix="m3vsnet-views-") as tmp:
        root = make_synthetic_scene(Path(tmp) / "scene", seed=seed, width=width, height=height,
                                    num_views=max(num_views, 3))
        scene = load_scene(root)
        ref = scene.view_ids[0]
        ids = [ref] + scene.sources(ref, num_views - 1)
        return [read_image(scene.views[i].image_path) for i in ids], [scene.views[i].cam for i in ids]
