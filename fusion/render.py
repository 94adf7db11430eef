"""Pictures of point clouds: NumPy z-buffer splatting from a camera, written as PNG with OpenCV.

Each point is projected with the camera (conventions of :mod:`m3vsnet.runtime.geometry.cameras`) and
drawn as a square of ``2 * radius + 1`` pixels; at every pixel the nearest point wins.
"""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np

from m3vsnet.runtime.formats.images import write_image
from m3vsnet.runtime.geometry.cameras import Camera, scale_camera

BACKGROUND = (255, 255, 255)


#: An empty pixel of the z-buffer of keys (larger than every point's key).
_EMPTY = np.int64(np.iinfo(np.int64).max)
#: Which of a key's two uint32 words is its low half in memory.
_LOW = 0 if sys.byteorder == "little" else 1
#: Padded images of fewer pixels than this index their z-buffer in float32 (exact below 2^24).
_FLOAT32_INDEX_LIMIT = 1 << 24
#: Points projected at a time.
_RENDER_BLOCK = 1 << 18


def render_points(points: np.ndarray, colors: np.ndarray, camera: Camera, size: tuple[int, int],
                  radius: int = 1, background: tuple[int, int, int] = BACKGROUND) -> np.ndarray:
    """An RGB uint8 image ``(H, W, 3)`` of coloured points seen by ``camera``; ``size`` is ``(width, height)``.

    A z-buffer in one pass over the points: each point's key is its depth's float32 bit pattern
    (ordered like the depths, as they are positive) above its index, and ``np.minimum.at`` keeps the
    smallest key per pixel it projects to, which is the nearest point and, on equal depths, the first.
    The squares of ``radius`` are then a minimum over the ``(2 radius + 1)^2`` shifts of that
    per-pixel buffer: the same as drawing every point's square and keeping the nearest at each pixel
    (a brute-force test checks it), at the cost of the image instead of the points.
    """
    width, height = size
    image = np.empty((height, width, 3), np.uint8)
    image[:] = background
    points = np.asarray(points).reshape(-1, 3)
    colors = np.asarray(colors).reshape(-1, 3)
    if len(points) == 0:
        return image
    if len(points) >= 2 ** 31:
        raise ValueError(f"cannot render {len(points)} points (at most 2^31 - 1)")
    pad_w, pad_h = width + 2 * radius, height + 2 * radius            # the image with a border of radius
    nearest = np.full(pad_w * pad_h, _EMPTY)
    # The flat index in the padded buffer is computed from the rounded float pixels: exact in float32
    # for images under 2^24 pixels (every value is an integer below it), in float64 beyond.
    index_type = np.float32 if pad_w * pad_h < _FLOAT32_INDEX_LIMIT else np.float64
    offset = index_type(radius * pad_w + radius)
    key = np.empty((min(len(points), _RENDER_BLOCK), 2), np.uint32)  # (point, depth bits): an int64 key
    # In blocks of points: every temporary stays a few MB, reused from block to block, instead of
    # ~150 MB of fresh memory for 3 M points (slow to fault in, the more so on a VM backing it lazily).
    for start in range(0, len(points), _RENDER_BLOCK):
        cols, rows, depth = _project(points[start:start + _RENDER_BLOCK], camera)
        with np.errstate(invalid="ignore"):
            # points whose square reaches the image, in front of the camera
            keep = ((depth > 1e-6) & (cols >= -radius) & (cols < width + radius) & (rows >= -radius)
                    & (rows < height + radius))
        chosen = np.flatnonzero(keep)
        index = rows[chosen].astype(index_type, copy=False)
        index *= index_type(pad_w)
        index += cols[chosen]
        index += offset
        # The high word (the depth's bits, ordered like the positive depths) decides, then the point.
        pair = key[:chosen.size]
        pair[:, _LOW] = chosen
        pair[:, _LOW] += start
        pair[:, 1 - _LOW] = depth[chosen].view(np.uint32)
        np.minimum.at(nearest, index.astype(np.int64), pair.view(np.int64).reshape(-1))
    nearest = nearest.reshape(pad_h, pad_w)
    best = nearest[:height, :width].copy()
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            if dy or dx:
                np.minimum(best, nearest[dy:dy + height, dx:dx + width], out=best)
    drawn = np.flatnonzero(best != _EMPTY)
    image.reshape(-1, 3)[drawn] = colors[best.reshape(-1)[drawn] & 0xFFFFFFFF]
    return image


def _project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rounded pixel columns, rows and float32 depths of world points ``(N, 3)``: one float32 affine
    transform (``cv2.transform``, 0.01 s for 3 M points; NumPy's ``(N, 3) @ (3, 4)`` is many times
    slower).  float32 is ample: a DTU point's pixel comes out within about 1e-4 px of float64's."""
    proj = camera.projection[:3].astype(np.float32)
    homogeneous = cv2.transform(np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 3), proj).reshape(-1, 3)
    depth = np.ascontiguousarray(homogeneous[:, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.float32(1.0) / depth
        cols, rows = homogeneous[:, 0] * inverse, homogeneous[:, 1] * inverse
        return np.rint(cols, out=cols), np.rint(rows, out=rows), depth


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
                 size: tuple[int, int] | None = None, radius: int = 1, scale: float = 1.0) -> np.ndarray:
    """Render a cloud from ``camera`` and write it as a PNG (atomically); returns the image.

    ``size`` is the camera's image ``(width, height)`` (default :func:`camera_image_size`); ``scale``
    renders at that multiple of it, with the camera scaled to match (a 1/4 depth-map camera at 2: a
    picture twice the depth map's size).
    """
    if not scale > 0:
        raise ValueError(f"the render scale must be positive, not {scale}")
    width, height = size or camera_image_size(camera)
    out = (max(1, round(width * scale)), max(1, round(height * scale)))
    if out != (width, height):
        camera = scale_camera(camera, out[0] / width, out[1] / height)
    image = render_points(points, colors, camera, out, radius)
    write_image(path, image)
    return image


def sample_triangles(vertices: np.ndarray, faces: np.ndarray, count: int,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``count`` points uniformly distributed by area on triangles: points ``(N, 3)``, the face of each,
    and its barycentric weights ``(N, 3)``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    corners = vertices[np.asarray(faces, dtype=np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), size=count, p=area / area.sum()) if area.sum() > 0 else np.zeros(0, np.int64)
    r1, r2 = np.sqrt(rng.random(len(face))), rng.random(len(face))
    weights = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    points = np.einsum("nk,nkj->nj", weights, corners[face])
    return points, face, weights


def render_mesh(mesh, camera: Camera, size: tuple[int, int], colors: bool = False) -> np.ndarray:
    """An RGB image of a triangle mesh seen by ``camera``: the surface sampled densely and splatted
    (:func:`render_points`), shaded by a light at the camera (``colors``: the vertex colours shaded,
    else a light grey)."""
    width, height = size
    # About 20 samples per pixel of surface: few enough pixels stay empty to go unseen.
    points, face, weights = sample_triangles(mesh.vertices, mesh.faces, 20 * width * height)
    corners = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces, dtype=np.int64)]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    rays = points - camera.center[None, :]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-30)
    shade = 0.25 + 0.75 * np.abs(np.einsum("ij,ij->i", normals[face], rays))
    if colors and getattr(mesh, "colors", None) is not None:
        base = np.einsum("nk,nkj->nj", weights, mesh.colors[np.asarray(mesh.faces, dtype=np.int64)[face]].astype(np.float64))
    else:
        base = np.full((len(points), 3), 225.0)
    return render_points(points, np.clip(base * shade[:, None], 0, 255).astype(np.uint8), camera, size, radius=0)


def write_mesh_render(path: str | os.PathLike, mesh, camera: Camera, size: tuple[int, int],
                      colors: bool = False) -> np.ndarray:
    """Render a mesh from ``camera`` (:func:`render_mesh`) and write it as a PNG (atomically); returns the image."""
    image = render_mesh(mesh, camera, size, colors)
    write_image(path, image)
    return image
