"""The network in stages and tiles: bounded memory at any resolution, the same depth as untiled.

The model's feature stage runs once on all views (2D, small); then the depth map is covered by
tiles: for each, the variance volume of a *window* (the tile grown by ``margin`` pixels of the depth
map on every side, clipped at the map's borders) is built in NumPy
(:func:`~m3vsnet.runtime.costvolume.variance_volume`) and the head (3D U-Net, soft-argmin,
confidence) runs on it; only the tile's own pixels are kept.  The normal-depth refinement then runs
once on the whole map (its own stage, in fp32).

Why the margin makes tiling exact: a depth pixel depends only on the cost volume within the head's
receptive field, 32 pixels of the depth map by the layers (3D U-Net with three halvings, then the
3x3 refinement).  Measured on the trained model (320x256 input, tiles of 16), the tiled depth
differs from the untiled by up to 2.4e-2 (relative) with a margin of 16, 9e-4 with 24 and 4.5e-7
(float rounding) with 32, the default :data:`DEFAULT_MARGIN`.  Windows are multiples of 8 (the
U-Net halves them three times): tiles start on multiples of 8 and margins are multiples of 8, so
every window's stride-2 grids are the whole map's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from m3vsnet.runtime.cameras import crop_intrinsic
from m3vsnet.runtime.costvolume import SourceFeatures, Window, variance_volume

#: Pixels of the depth map added around each tile (see the module docstring); a multiple of 8.
DEFAULT_MARGIN = 32
#: Windows and tiles are multiples of this (the 3D U-Net's three halvings).
WINDOW_MULTIPLE = 8


@dataclass(frozen=True)
class Tile:
    """One piece of the depth map: ``core`` is kept, ``window`` (``core`` plus margins) is computed."""

    core: Window
    window: Window

    @property
    def core_in_window(self) -> tuple[slice, slice]:
        """``(rows, columns)`` of the core within the window's outputs."""
        x, y = self.core.x0 - self.window.x0, self.core.y0 - self.window.y0
        return slice(y, y + self.core.height), slice(x, x + self.core.width)


def _side(tile: int | tuple[int, int]) -> tuple[int, int]:
    """A tile size ``(width, height)`` from one side or a pair, rounded up to multiples of 8."""
    tw, th = (tile, tile) if isinstance(tile, int) else tile
    up = lambda v: max(WINDOW_MULTIPLE, math.ceil(v / WINDOW_MULTIPLE) * WINDOW_MULTIPLE)  # noqa: E731
    return up(tw), up(th)


def window_size(width: int, height: int, tile: int | tuple[int, int], margin: int = DEFAULT_MARGIN) -> tuple[int, int]:
    """The one window size ``(w, h)`` of :func:`plan_tiles`: the tile plus a margin on each side that has
    a neighbour (one side with two tiles along an axis, two with more), at most the map."""
    tw, th = _side(tile)

    def along(side: int, total: int) -> int:
        count = math.ceil(total / side)
        return min(total, side + margin * min(2, count - 1))
    return along(tw, width), along(th, height)


def plan_tiles(width: int, height: int, tile: int | tuple[int, int] | None,
               margin: int = DEFAULT_MARGIN) -> list[Tile]:
    """Tiles of ``tile`` (a side or ``(width, height)`` in depth-map pixels, rounded up to multiples
    of 8) covering a ``width x height`` depth map, each with its window; one tile (no margin) when
    ``tile`` is None or covers the map.  ``width`` and ``height`` must be multiples of 8.

    Every window has the same size (:func:`window_size`): at the map's borders it is shifted
    inwards, which only adds context, so each core keeps at least ``margin`` pixels (or the map's
    border) around it and one window's memory serves all tiles.
    """
    if width % WINDOW_MULTIPLE or height % WINDOW_MULTIPLE:
        raise ValueError(f"the depth map {width}x{height} is not a multiple of {WINDOW_MULTIPLE}")
    if margin < 0 or margin % WINDOW_MULTIPLE:
        raise ValueError(f"the tile margin must be a non-negative multiple of {WINDOW_MULTIPLE}, not {margin}")
    whole = Window(0, 0, width, height)
    if tile is None:
        return [Tile(whole, whole)]
    tw, th = _side(tile)
    if tw >= width and th >= height:
        return [Tile(whole, whole)]
    window_w, window_h = window_size(width, height, (tw, th), margin)
    tiles = []
    for y0 in range(0, height, th):
        for x0 in range(0, width, tw):
            core = Window(x0, y0, min(tw, width - x0), min(th, height - y0))
            wx0 = min(max(0, x0 - margin), width - window_w)
            wy0 = min(max(0, y0 - margin), height - window_h)
            tiles.append(Tile(core, Window(wx0, wy0, window_w, window_h)))
    return tiles


def window_inverse_intrinsics(intrinsic: np.ndarray, window: Window) -> np.ndarray:
    """``inv(K)`` of the depth map's camera cropped to ``window`` (``(1, 3, 3)`` float32)."""
    return np.linalg.inv(crop_intrinsic(intrinsic, window.x0, window.y0)).astype(np.float32)[None]


def run_tiled(model, images: np.ndarray, proj_matrices: np.ndarray, depth_values: np.ndarray,
              intrinsic: np.ndarray, tile: int | tuple[int, int] | None = None, margin: int = DEFAULT_MARGIN,
              threads: int = 1, buffers: dict | None = None) -> dict[str, np.ndarray]:
    """The network's outputs ``(1, h, w)`` through ``model``'s stages, tile by tile.

    ``model`` is a :class:`~m3vsnet.runtime.model.DepthModel` with stages; ``images`` ``(1, N, 3, H, W)``
    normalised, ``proj_matrices`` ``(1, N-1, 4, 4)`` and ``depth_values`` ``(1, D)`` as for the whole
    network; ``intrinsic`` the depth map's K ``(3, 3)`` (each window's inverse is derived from it).
    ``buffers`` (a dict kept by the caller between views) holds the volume memory for reuse.
    """
    features, guides = model.run_features(images[0])
    _, channels, height, width = features.shape
    tiles = plan_tiles(width, height, tile, margin)
    sources = [SourceFeatures(f) for f in features[1:]]
    values = np.asarray(depth_values, np.float32).reshape(1, -1)
    outputs = {name: np.zeros((1, height, width), np.float32) for name in ("depth", "depth_initial", "confidence")}
    plane = tiles[0].window.width * tiles[0].window.height * channels    # one window size for all tiles
    depth_num = values.shape[1]
    size = (depth_num + 2) * plane
    buffers = {} if buffers is None else buffers
    if buffers.get("volume") is None or buffers["volume"].size < size or buffers["volume"].size > 2 * size:
        buffers["volume"] = None  # free the old one before the new one is allocated
        buffers["volume"] = np.empty(size, np.float32)
    padded = buffers["volume"][:size]
    padded[:plane] = 0.0                       # planes -1 and D: the first convolution's padding
    padded[-plane:] = 0.0
    for piece in tiles:
        window = piece.window
        variance_volume(features[0], sources, proj_matrices[0], values[0], window, threads, padded[plane:-plane])
        rows, cols = window.slices
        guide = np.ascontiguousarray(guides[:1, :, rows, cols])
        variance = padded.reshape(depth_num + 2, window.height, window.width, channels)
        out = model.run_head(variance, values, window_inverse_intrinsics(intrinsic, window), guide)
        core_rows, core_cols = piece.core_in_window
        dest_rows, dest_cols = piece.core.slices
        for name, value in out.items():
            outputs[name][0, dest_rows, dest_cols] = value[0, core_rows, core_cols]
    if "depth" not in out:  # the refinement stage, on the whole map at once (a head of an earlier export refines)
        inverse = np.linalg.inv(intrinsic).astype(np.float32)[None]
        outputs["depth"] = model.run_refine(outputs["depth_initial"], inverse, guides[:1])
    return outputs
