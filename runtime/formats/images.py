"""Image files: read as 8-bit RGB ``(H, W, 3)`` uint8, whatever the file holds.

Grayscale is promoted to three channels, 16-bit is reduced to 8, alpha is dropped, and EXIF
orientation is **ignored** (pixels are taken as stored), so that the image always matches the
camera that was calibrated on the stored pixels.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_path

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_READ_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as RGB uint8 ``(H, W, 3)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError("image file is missing" if not path.exists() else "image path is not a file", path)
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"image file is unreadable ({exc.__class__.__name__})", path) from None
    try:
        with _decoder_messages() as messages:
            image = cv2.imdecode(data, _READ_FLAGS) if data.size else None
    except cv2.error as exc:  # e.g. a header claiming more pixels than OpenCV accepts
        reason = str(exc).split("error:", 1)[-1].strip() or "decoder error"
        raise InputError(f"image file is unreadable or corrupt ({reason[:120]})", path) from None
    if image is None or image.size == 0:
        reason = f" ({messages[0][:120]})" if messages else ""
        raise InputError(f"image file is unreadable or corrupt{reason}", path)
    return np.ascontiguousarray(image[..., ::-1])


@contextlib.contextmanager
def _decoder_messages():
    """Collect what the C decoders (libpng, libjpeg) print on file descriptor 2 while decoding, instead of
    letting raw ``libpng error:`` lines reach the terminal before our one-line message."""
    messages: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:  # pragma: no cover - no descriptor 2
        yield messages
        return
    sys.stderr.flush()
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield messages
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            for line in sink.read().decode("utf-8", "replace").splitlines():
                # OpenCV's own lines carry a clock and a source line: "[ WARN:0@0.2] global grfmt_png.cpp:855 ..."
                line = re.sub(r"^\[[^\]]*\]\s*(global\s+\S+\s+)?", "", line.strip())
                if line:
                    messages.append(line)


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of an image file."""
    height, width = read_image(path).shape[:2]
    return width, height


def stored_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(height, width)`` of an image file from its JPEG or PNG header (cheap), else by decoding it."""
    with open(path, "rb") as handle:
        head = handle.read(64 * 1024)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    if head[:2] == b"\xff\xd8":
        at = 2
        while at + 9 < len(head) and head[at] == 0xFF:
            marker, length = head[at + 1], int.from_bytes(head[at + 2:at + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                return int.from_bytes(head[at + 5:at + 7], "big"), int.from_bytes(head[at + 7:at + 9], "big")
            at += 2 + length
    return read_image(path).shape[:2]


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an RGB (or grayscale) uint8 image atomically; the format follows the suffix."""
    rgb = np.asarray(rgb)
    bgr = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    with atomic_path(path) as tmp:
        try:
            written = cv2.imwrite(str(tmp), np.ascontiguousarray(bgr))
        except cv2.error:
            written = False
        if not written:
            raise InputError("could not write image", path)


def sample_colors(image: np.ndarray, pixels_u: np.ndarray, pixels_v: np.ndarray, scale_x: float,
                  scale_y: float) -> np.ndarray:
    """Bilinear colours ``(N, 3)`` uint8 at image pixels ``(u * scale_x, v * scale_y)`` (clamped to the image)."""
    count = pixels_u.size
    if count == 0:
        return np.zeros((0, 3), np.uint8)
    cols = 1024
    rows = -(-count // cols)
    maps = np.empty((2, rows * cols), np.float32)  # x and y maps, each laid out in rows of 1024 pixels
    maps[:, count:] = 0
    for map_, pixels, scale, size in ((maps[0], pixels_u, scale_x, image.shape[1]),
                                      (maps[1], pixels_v, scale_y, image.shape[0])):
        np.clip(pixels if scale == 1 else pixels * np.float32(scale), 0, size - 1, out=map_[:count])
    sampled = cv2.remap(image, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols),
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1, 3)[:count]


def depth_pixel_colors(image: np.ndarray, full_size: tuple[int, int], depth_shape: tuple[int, int],
                       rows: np.ndarray, cols: np.ndarray, factor: int = 1) -> np.ndarray:
    """Colours ``(N, 3)`` of depth-map pixels ``(rows, cols)`` from a view's image.

    The image's pixel is the depth map's ``(u, v)`` times the ratio of the sizes (``full_size``, the
    stored image's ``(height, width)``, over ``depth_shape``; 4 for the network's outputs,
    runtime/geometry/cameras.py); ``image`` may be that image decoded at ``1/factor`` of its size, which
    puts full-size ``x`` at ``(x - (factor - 1) / 2) / factor``."""
    full_height, full_width = full_size
    ratio_x, ratio_y = full_width / depth_shape[1], full_height / depth_shape[0]
    offset = (factor - 1) / 2.0
    u = (cols.astype(np.float32) * ratio_x - offset) / factor
    v = (rows.astype(np.float32) * ratio_y - offset) / factor
    return sample_colors(image, u, v, 1.0, 1.0)


def depth_colors_map(image: np.ndarray, depth_shape: tuple[int, int]) -> np.ndarray:
    """The image's colour at every pixel of a depth map of ``depth_shape`` ``(h, w, 3)`` uint8: what
    :func:`depth_pixel_colors` gives each pixel (a run's ``colors/`` picture, which fusion reads instead
    of decoding the full image)."""
    height, width = depth_shape
    rows, cols = np.divmod(np.arange(height * width, dtype=np.int64), width)
    return depth_pixel_colors(image, image.shape[:2], depth_shape, rows, cols).reshape(height, width, 3)


def is_image_file(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES and not path.name.startswith(".")


def exif_rotated(path: str | os.PathLike) -> bool:
    """Whether a JPEG carries an EXIF orientation that turns or mirrors it when shown (OpenCV's decode with
    and without the orientation applied differ).  The project reads every image as stored, unrotated."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg"):
        return False
    data = np.fromfile(str(path), np.uint8)
    small = cv2.IMREAD_REDUCED_GRAYSCALE_8
    stored = cv2.imdecode(data, small | cv2.IMREAD_IGNORE_ORIENTATION)
    shown = cv2.imdecode(data, small)
    return stored is not None and shown is not None and (stored.shape != shown.shape
                                                         or not np.array_equal(stored, shown))
