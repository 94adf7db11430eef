"""Pictures of point clouds: NumPy z-buffer splatting from a camera, written as PNG with OpenCV.

Each point is projected with the camera (conventions of :mod:`m3vsnet.runtime.cameras`) and
drawn as a square of ``2 * radius + 1`` pixels; at every pixel the nearest point wins.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from m3vsnet.runtime.cameras import Camera

BACKGROUND = (255, 255, 255)


def render_points(points: np.ndarray, colors: np.ndarray, camera: Camera, size: tuple[int, int],
                  radius: int = 1, background: tuple[int, int, int] = BACKGROUND) -> np.ndarray:
    """An RGB uint8 image ``(H, W, 3)`` of coloured points seen by ``camera``; ``size`` is ``(width, height)``."""
    width, height = size
    image = np.empty((height, width, 3), np.uint8)
    image[:] = background
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors).reshape(-1, 3)
    if len(points) == 0:
        return image
    pixels, depth = camera.project(points)
    front = np.isfinite(depth) & (depth > 1e-6) & np.all(np.isfinite(pixels), axis=-1)
    cols = np.rint(pixels[front, 0]).astype(np.int64)
    rows = np.rint(pixels[front, 1]).astype(np.int64)
    depth, colors = depth[front], colors[front]
    offsets = np.arange(-radius, radius + 1)
    all_index, all_depth, all_source = [], [], []
    source = np.arange(len(depth))
    for dy in offsets:
        for dx in offsets:
            r, c = rows + dy, cols + dx
            inside = (r >= 0) & (r < height) & (c >= 0) & (c < width)
            all_index.append(r[inside] * width + c[inside])
            all_depth.append(depth[inside])
            all_source.append(source[inside])
    index = np.concatenate(all_index)
    if index.size == 0:
        return image
    depth_all = np.concatenate(all_depth)
    source_all = np.concatenate(all_source)
    order = np.lexsort((depth_all, index))  # by pixel, then nearest first
    index, source_all = index[order], source_all[order]
    first = np.ones(index.size, dtype=bool)
    first[1:] = index[1:] != index[:-1]
    image.reshape(-1, 3)[index[first]] = colors[source_all[first]]
    return image


def error_colors(errors: np.ndarray, max_error: float) -> np.ndarray:
    """RGB uint8 colours of per-point errors: blue (0) through red (``max_error`` and above)."""
    errors = np.asarray(errors, dtype=np.float64)
    scaled = np.clip(np.nan_to_num(errors, nan=max_error, posinf=max_error) / max(max_error, 1e-12), 0, 1)
    bgr = cv2.applyColorMap(np.rint(scaled * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET)
    return bgr.reshape(-1, 3)[:, ::-1].copy()


def camera_image_size(camera: Camera) -> tuple[int, int]:
    """A plausible ``(width, height)`` for a camera whose image size is unknown: twice its principal point plus one, rounded down
    (exact for centred principal points at full size and for their 1/4 depth-map cameras)."""
    return int(np.floor(2 * camera.intrinsic[0, 2] + 1)), int(np.floor(2 * camera.intrinsic[1, 2] + 1))


def write_render(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray, camera: Camera,
                 size: tuple[int, int] | None = None, radius: int = 1) -> np.ndarray:
    """Render a cloud from ``camera`` and write it as a PNG (atomically); returns the image."""
    from m3vsnet.runtime.images import write_image

    image = render_points(points, colors, camera, size or camera_image_size(camera), radius)
    write_image(path, image)
    return image
