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
    from m3vsnet.runtime.formats.atomic import atomic_path

    rgb = np.asarray(rgb)
    bgr = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    with atomic_path(path) as tmp:
        try:
            written = cv2.imwrite(str(tmp), np.ascontiguousarray(bgr))
        except cv2.error:
            written = False
        if not written:
            raise InputError("could not write image", path)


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
