"""The analytic surfaces of the synthetic scenes (closed-form or Newton ray intersections, normals,
distances) and how a scene's geometry is drawn from its seed."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Newton iterations allowed for a height-field ray, and the tolerance on the ray parameter (mm).
NEWTON_ITERATIONS, NEWTON_TOLERANCE = 60, 1e-9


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


# --- drawing the geometry -------------------------------------------------------------------------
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


def draw_geometry(rng: np.random.Generator, kind: str) -> list[Surface]:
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
