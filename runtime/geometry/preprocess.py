"""Image + camera operations: every change of the pixels changes the camera the same way.

See :mod:`m3vsnet.runtime.geometry.cameras` for the conventions.  Each function takes an RGB image
``(H, W, C)`` and its :class:`Camera` and returns both changed.
"""

from __future__ import annotations

import cv2
import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera, crop_camera, resize_camera
from m3vsnet.runtime.geometry.constants import SIZE_MULTIPLE


def resize_view(image: np.ndarray, cam: Camera, width: int, height: int) -> tuple[np.ndarray, Camera]:
    """Resize to ``width x height`` (area filter when shrinking, linear when growing); the camera
    follows the pixel-area alignment of ``cv2.resize`` (:func:`cameras.resize_camera`)."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image, cam
    interp = cv2.INTER_AREA if width < w and height < h else cv2.INTER_LINEAR
    resized = cv2.resize(image, (width, height), interpolation=interp)
    if image.ndim == 3 and resized.ndim == 2:
        resized = resized[..., None]
    return resized, resize_camera(cam, width / w, height / h)


def crop_view(image: np.ndarray, cam: Camera, x0: int, y0: int, width: int, height: int) -> tuple[np.ndarray, Camera]:
    """Crop the ``width x height`` window whose top-left pixel is ``(x0, y0)``."""
    h, w = image.shape[:2]
    if x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
        raise ValueError(f"crop {width}x{height}+{x0}+{y0} leaves the {w}x{h} image")
    return image[y0:y0 + height, x0:x0 + width], crop_camera(cam, x0, y0)


def fit_max_side(image: np.ndarray, cam: Camera, max_side: int) -> tuple[np.ndarray, Camera]:
    """Shrink (never grow) so that the longer side is at most ``max_side``, keeping the aspect."""
    h, w = image.shape[:2]
    scale = max_side / max(w, h)
    if scale >= 1:
        return image, cam
    return resize_view(image, cam, max(1, round(w * scale)), max(1, round(h * scale)))


def to_multiple(image: np.ndarray, cam: Camera, multiple: int = SIZE_MULTIPLE,
                mode: str = "crop") -> tuple[np.ndarray, Camera]:
    """Make each side a multiple of ``multiple``.

    ``mode="crop"`` cuts the remainder evenly from both edges (no resampling: pixels stay
    exact); ``mode="resize"`` rescales to the nearest multiple (each axis its own factor).
    """
    h, w = image.shape[:2]
    if mode == "crop":
        new_w, new_h = (w // multiple) * multiple, (h // multiple) * multiple
        if new_w == 0 or new_h == 0:
            raise ValueError(f"a {w}x{h} image is smaller than {multiple} pixels on a side")
        return crop_view(image, cam, (w - new_w) // 2, (h - new_h) // 2, new_w, new_h)
    if mode == "resize":
        new_w = max(multiple, int(round(w / multiple)) * multiple)
        new_h = max(multiple, int(round(h / multiple)) * multiple)
        return resize_view(image, cam, new_w, new_h)
    raise ValueError(f"mode must be 'crop' or 'resize', not {mode!r}")


def cover_view(image: np.ndarray, cam: Camera, width: int, height: int,
               grow_only: bool = False) -> tuple[np.ndarray, Camera]:
    """Scale (aspect kept) so that the view just covers ``width x height``; with ``grow_only`` a view
    that already covers it is left at its own scale."""
    h, w = image.shape[:2]
    scale = max(width / w, height / h)
    if abs(scale - 1) <= 1e-12 or (grow_only and scale < 1):
        return image, cam
    return resize_view(image, cam, max(width, round(w * scale)), max(height, round(h * scale)))


def prepare_view(image: np.ndarray, cam: Camera, width: int, height: int,
                 mode: str = "crop") -> tuple[np.ndarray, Camera]:
    """Bring a view to exactly ``width x height``: scale to cover it keeping the aspect, then
    centre-crop (``mode="crop"``), or resize each axis on its own (``mode="resize"``).

    This is how views of different sizes within one scene are brought to one network input size.
    """
    if mode == "resize":
        return resize_view(image, cam, width, height)
    image, cam = cover_view(image, cam, width, height)
    h, w = image.shape[:2]
    return crop_view(image, cam, (w - width) // 2, (h - height) // 2, width, height)


def network_size(width: int, height: int, max_side: int | None = None, multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """The input size for a ``width x height`` image: shrunk to ``max_side``, then floored to a multiple."""
    if max_side is not None and max(width, height) > max_side:
        scale = max_side / max(width, height)
        width, height = round(width * scale), round(height * scale)
    return max(multiple, width // multiple * multiple), max(multiple, height // multiple * multiple)
