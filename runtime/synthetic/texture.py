"""The synthetic scenes' appearance: procedural texture (value noise, stripes), band-limited to the
pixel size, and the light, drawn from the scene's seed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_NOISE_SIDE = 64  # lattice of the value noise, periodic with this many cells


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


# --- drawing the texture and the light ------------------------------------------------------------
def draw_texture(rng: np.random.Generator, count: int) -> Texture:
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


def draw_light(rng: np.random.Generator, kind: str) -> np.ndarray:
    if kind == "relief":  # from in front of the wall, obliquely (so that the relief shows)
        light = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0), -0.7, rng.uniform(0.4, 1.0)])
    else:
        azimuth, elevation = rng.uniform(0.0, 2 * np.pi), rng.uniform(np.radians(35.0), np.radians(70.0))
        light = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return light / np.linalg.norm(light)
