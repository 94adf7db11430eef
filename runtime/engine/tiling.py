"""The network in stages and tiles: bounded memory at any resolution, the same depth as untiled.

The model's feature stage runs once on all views (2D, small); then the depth map is covered by
tiles: for each, the variance volume of a *window* (the tile grown by ``margin`` pixels of the depth
map on every side, clipped at the map's borders) is built in NumPy
(:func:`~m3vsnet.runtime.engine.costvolume.variance_volume`) and the head (3D U-Net, soft-argmin,
confidence) runs on it; only the tile's own pixels are kept.  The normal-depth refinement then runs
once on the whole map (its own stage, in fp32).

Why the margin makes tiling exact: a depth pixel depends only on the cost volume within the head's
receptive field, 32 pixels of the depth map by the layers (3D U-Net with three halvings, then the
3x3 refinement).  Measured on the trained model (320x256 input, tiles of 16), the tiled depth
differs from the untiled by up to 2.4e-2 (relative) with a margin of 16, 9e-4 with 24 and 4.5e-7
(float rounding) with 32, the default :data:`DEFAULT_MARGIN`.  Windows are multiples of 8 (the
U-Net halves them three times): tiles start on multiples of 8 and margins are multiples of 8, so
every window's stride-2 grids are the whole map's.

Every window's head runs on its margins too; the cost volume need not: a voxel's variance
depends only on its own pixel and plane, so the tiles run in a snake (:func:`order_tiles`,
each window next to the last one) and the part of the volume a window shares with the last one is
moved to its place in the buffer instead of being computed again (:func:`shift_volume`); only the
new strip is built.  A 2400x1568 view (a 600x392 map) in 2 x 2 windows of 336x232 runs the head on
1.33 times the map and builds 1.05 times its volume (:func:`volume_work`); in 3 x 2 windows of 264x232,
1.56 and 1.10 times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from m3vsnet.runtime.engine.costvolume import SourceFeatures, Window, variance_volume
from m3vsnet.runtime.geometry.cameras import crop_intrinsic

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


def window_step(previous: Window, window: Window) -> tuple[int, int] | None:
    """``(dx, dy)`` from ``previous`` to ``window`` when the two have one size and share a strip (a
    shift along one axis by less than the window), else None."""
    dx, dy = window.x0 - previous.x0, window.y0 - previous.y0
    if (previous.width, previous.height) != (window.width, window.height) or (dx and dy):
        return None
    if abs(dx) >= window.width or abs(dy) >= window.height:
        return None
    return dx, dy


def fresh_area(previous: Window | None, window: Window) -> int:
    """Pixels of ``window`` whose volume is not in ``previous``'s (all of them without a shared strip)."""
    step = None if previous is None else window_step(previous, window)
    if step is None:
        return window.width * window.height
    return abs(step[0]) * window.height + abs(step[1]) * window.width


def order_tiles(tiles: list[Tile]) -> list[Tile]:
    """``tiles`` (row-major, as :func:`plan_tiles` gives them) in the order whose windows share the most
    volume with the one before: a snake along the rows or along the columns (every window next to
    the last), whichever computes less of the volume (ties: along the rows)."""
    rows = sorted({t.core.y0 for t in tiles})
    cols = sorted({t.core.x0 for t in tiles})
    by_row = [sorted((t for t in tiles if t.core.y0 == y), key=lambda t: t.core.x0) for y in rows]
    by_col = [sorted((t for t in tiles if t.core.x0 == x), key=lambda t: t.core.y0) for x in cols]
    snakes = [[t for i, line in enumerate(lines) for t in (line if i % 2 == 0 else line[::-1])]
              for lines in (by_row, by_col)]
    return min(snakes, key=_computed_area)


def _computed_area(order: list[Tile]) -> int:
    """Pixels of volume built for the tiles in ``order``: the first window whole, then the fresh strips."""
    return sum(fresh_area(None if i == 0 else order[i - 1].window, t.window) for i, t in enumerate(order))


def volume_work(tiles: list[Tile]) -> float:
    """The cost volume computed for ``tiles`` in the order of :func:`order_tiles` over the map's (1.0
    untiled): the first window whole, then each window's fresh strip."""
    whole = max(t.core.x0 + t.core.width for t in tiles) * max(t.core.y0 + t.core.height for t in tiles)
    return _computed_area(order_tiles(tiles)) / whole


def shift_volume(volume: np.ndarray, previous: Window, window: Window) -> tuple[Window, tuple[slice, slice]] | None:
    """Move the voxels ``window`` shares with ``previous`` (whose volume ``volume`` ``(D, h, w, C)``
    holds) to their place in ``window``'s; returns the part still to compute, as a window of the map
    and ``(rows, columns)`` of the volume.  None (nothing moved) when the two share no strip."""
    step = window_step(previous, window)
    if step is None:
        return None
    dx, dy = step
    height, width = window.height, window.width
    if not (dx or dy):                        # the same window (two tiles at a border): all of it is there
        return Window(window.x0, window.y0, 0, 0), (slice(0, 0), slice(0, 0))
    if dx:
        keep = width - abs(dx)
        for plane in volume:                   # one plane at a time: NumPy copies overlapping parts via a plane-sized temporary
            if dx > 0:
                plane[:, :keep] = plane[:, dx:]
            else:
                plane[:, -dx:] = plane[:, :keep]
        cols = slice(keep, width) if dx > 0 else slice(0, -dx)
        return Window(window.x0 + cols.start, window.y0, abs(dx), height), (slice(0, height), cols)
    keep = height - abs(dy)
    for plane in volume:
        if dy > 0:
            plane[:keep] = plane[dy:]
        else:
            plane[-dy:] = plane[:keep]
    rows = slice(keep, height) if dy > 0 else slice(0, -dy)
    return Window(window.x0, window.y0 + rows.start, width, abs(dy)), (rows, slice(0, width))


def tile_volumes(ref_features: np.ndarray, sources: list[SourceFeatures], proj_matrices: np.ndarray,
                 depth_values: np.ndarray, tiles: list[Tile], volume: np.ndarray, threads: int = 1):
    """Yield each of ``tiles`` (in the given order) once ``volume`` ``(D, h, w, C)`` holds its window's
    variance volume (:func:`~m3vsnet.runtime.engine.costvolume.variance_volume`): the strip a window shares
    with the last one is moved (:func:`shift_volume`), only the rest is computed."""
    previous = None
    for piece in tiles:
        window = piece.window
        todo = None if previous is None else shift_volume(volume, previous, window)
        if todo is None:
            variance_volume(ref_features, sources, proj_matrices, depth_values, window, threads, out=volume)
        elif todo[0].width and todo[0].height:
            strip, (rows, cols) = todo
            variance_volume(ref_features, sources, proj_matrices, depth_values, strip, threads,
                            out=volume[:, rows, cols])
        previous = window
        yield piece


def run_tiled(model, images: np.ndarray, proj_matrices: np.ndarray, depth_values: np.ndarray,
              intrinsic: np.ndarray, tile: int | tuple[int, int] | None = None, margin: int = DEFAULT_MARGIN,
              threads: int = 1, buffers: dict | None = None) -> dict[str, np.ndarray]:
    """The network's outputs ``(1, h, w)`` through ``model``'s stages, tile by tile.

    ``model`` is a :class:`~m3vsnet.runtime.engine.model.DepthModel` with stages; ``images`` ``(1, N, 3, H, W)``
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
    variance = padded.reshape(depth_num + 2, tiles[0].window.height, tiles[0].window.width, channels)
    if hasattr(model, "prepare"):  # the head and refinement compile while the first volume is built
        model.prepare(variance.shape, (tiles[0].window.height, tiles[0].window.width), (height, width))
    for piece in tile_volumes(features[0], sources, proj_matrices[0], values[0], order_tiles(tiles), variance[1:-1],
                              threads):
        window = piece.window
        rows, cols = window.slices
        guide = np.ascontiguousarray(guides[:1, :, rows, cols])
        out = model.run_head(variance, values, window_inverse_intrinsics(intrinsic, window), guide)
        core_rows, core_cols = piece.core_in_window
        dest_rows, dest_cols = piece.core.slices
        for name, value in out.items():
            outputs[name][0, dest_rows, dest_cols] = value[0, core_rows, core_cols]
    if "depth" not in out:  # the refinement stage, on the whole map at once (a head of an earlier export refines)
        inverse = np.linalg.inv(intrinsic).astype(np.float32)[None]
        outputs["depth"] = model.run_refine(outputs["depth_initial"], inverse, guides[:1])
    return outputs
