"""The colours of fused points: from a run's ``colors/`` pictures while they are current, else sampled from
the views' images (JPEGs decoded at a reduced size), decoded on a pool of threads."""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import depth_pixel_colors, read_image, stored_size
from m3vsnet.runtime.formats.runfolder import colors_path as run_colors_path

log = logging.getLogger("m3vsnet")


#: OpenCV 4.11+ decodes straight to RGB; older versions decode BGR (reversed here).
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def _reduction(path: Path, ratio: float) -> int:
    """The decode's reduction f: the largest of 8, 4, 2 not above ``ratio`` for a JPEG, else 1."""
    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        return next((candidate for candidate in (8, 4, 2) if ratio >= candidate), 1)
    return 1


def read_image_reduced(path: Path, ratio: float) -> tuple[np.ndarray, int]:
    """An RGB image decoded at 1/f of its size, f the largest of 1, 2, 4, 8 not above ``ratio``.

    JPEG decoders scale in the DCT for free, so an image whose colours are wanted at a depth map of a
    quarter of its size decodes several times faster at f = 4 (and each colour is the 4x4 area average
    the depth pixel covers, rather than one aliased sample).  Other formats decode at full size.
    """
    factor = _reduction(path, ratio)
    if factor == 1:
        return read_image(path), 1
    flag = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[factor]
    if _IMREAD_RGB is not None:  # decoded to RGB by the JPEG library (the same bytes as BGR reversed)
        flag = (flag & ~cv2.IMREAD_COLOR) | _IMREAD_RGB
    decoded = cv2.imdecode(np.fromfile(str(path), np.uint8), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if decoded is None:
        return read_image(path), 1  # read_image raises the InputError naming the file
    # Reversing the channels of a BGR decode is a strided copy that costs half as much as the decode.
    return (decoded if _IMREAD_RGB is not None else np.ascontiguousarray(decoded[..., ::-1])), factor


def view_colors(image_path: Path, depth_shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray,
                full_size: tuple[int, int] | None = None, decode=None) -> np.ndarray:
    """Colours ``(N, 3)`` of depth-map pixels from the view's image of any size.

    The image's pixel is the depth map's ``(u, v)`` times the size ratio (runtime/geometry/cameras.py); a
    reduced decode at 1/f puts full-size ``x`` at ``(x - (f - 1) / 2) / f``.  ``full_size``: the image's
    stored ``(height, width)`` when known; ``decode``: what decodes it (:func:`read_image_reduced`, or
    :func:`decode_reduced` in a thread).
    """
    full_size = full_size or stored_size(image_path)
    ratio = min(full_size[1] / depth_shape[1], full_size[0] / depth_shape[0])
    image, factor = (decode or read_image_reduced)(image_path, ratio)
    return depth_pixel_colors(image, full_size, depth_shape, rows, cols, factor)


def saved_colors(colors_path: Path, depth_shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray
                 ) -> np.ndarray | None:
    """Colours ``(N, 3)`` of depth-map pixels from a run's ``colors/`` picture (the image's colours at
    every depth-map pixel, written with the depth map); None when it does not decode or is not of the
    depth map's size (the caller then samples the image)."""
    try:
        picture, _ = decode_reduced(colors_path, 1.0)
    except (ValueError, OSError, cv2.error):
        return None
    return picture[rows, cols] if picture.shape == (*depth_shape, 3) else None


#: A ``colors/`` picture is taken as the image's while the image is not newer than it by more than this
#: (seconds): an image edited after the run is sampled again; copying a run (new times, in any order) is not
#: mistaken for an edit.
COLORS_STALE_AFTER = 60.0


def current_colors_path(run_dir: Path, view_id: int, image_path: Path | None) -> Path | None:
    """The view's ``colors/`` picture when there is one and its image is not newer (see
    :data:`COLORS_STALE_AFTER`); else None."""
    path = run_colors_path(run_dir, view_id)
    try:
        made = path.stat().st_mtime
        if image_path is not None and image_path.stat().st_mtime > made + COLORS_STALE_AFTER:
            log.info("%s: older than %s; its colours are sampled from the image", path, image_path)
            return None
    except OSError:
        return None
    return path


def decode_reduced(path: Path, ratio: float) -> tuple[np.ndarray, int]:
    """:func:`read_image_reduced`'s pixels, safe to call from several threads at once: OpenCV decodes
    (releasing the GIL) straight to RGB, with no capture of the decoders' messages (that swaps file
    descriptor 2 for the whole process); ValueError when the file does not decode (the caller then
    reads it with :func:`read_image_reduced`, which raises the :class:`InputError` naming it)."""
    factor = _reduction(path, ratio)
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[factor]
    if _IMREAD_RGB is not None:
        flag = (flag & ~cv2.IMREAD_COLOR) | _IMREAD_RGB
    data = np.fromfile(str(path), np.uint8)
    decoded = cv2.imdecode(data, flag | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if decoded is None or decoded.ndim != 3 or decoded.shape[2] != 3:
        raise ValueError(f"{path}: not decoded")
    return (decoded if _IMREAD_RGB is not None else np.ascontiguousarray(decoded[..., ::-1])), factor


def color_workers() -> int:
    """Threads that decode the images for colouring: every CPU this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class ParallelColors:
    """Colours of each view's kept pixels, decoded and sampled on a pool of threads while the caller
    goes on (OpenCV's decoders and ``remap`` release the GIL): :meth:`submit` a view as soon as its kept
    pixels are known, :meth:`result` when its colours are needed.  Only the images being decoded are in
    memory at any time.  A view whose image does not decode in a thread is read again by
    :func:`view_colors` in the caller's thread, which raises the :class:`InputError` naming the file."""

    def __init__(self, workers: int | None = None):
        self.pool = ThreadPoolExecutor(max_workers=workers or color_workers(), thread_name_prefix="m3vsnet-colors")
        self.jobs: dict = {}

    def submit(self, key, image_path: Path | None, depth_shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray,
               colors_path: Path | None = None) -> None:
        """Start the colours of one view: from its ``colors/`` picture when given (and of the depth map's
        size), else from its image."""
        full_size = None
        if image_path is not None:
            try:
                full_size = stored_size(image_path)    # a header read, here: a missing file raises in this thread
            except (OSError, InputError):
                full_size = None
        args = (image_path, depth_shape, rows, cols)
        job = None
        if colors_path is not None or full_size is not None:
            job = self.pool.submit(self._colors, full_size, colors_path, *args)
        self.jobs[key] = (args, job)

    @staticmethod
    def _colors(full_size, colors_path, image_path, depth_shape, rows, cols) -> np.ndarray | None:
        try:
            if colors_path is not None:
                colors = saved_colors(colors_path, depth_shape, rows, cols)
                if colors is not None:
                    return colors
            if full_size is None:
                return None
            return view_colors(image_path, depth_shape, rows, cols, full_size, decode_reduced)
        except (ValueError, OSError, cv2.error):
            return None

    def result(self, key) -> np.ndarray:
        """The colours of a submitted view (white where it has neither a usable picture nor an image)."""
        args, job = self.jobs.pop(key)
        colors = None if job is None else job.result()
        if colors is not None:
            return colors
        if args[0] is None:
            return np.full((len(args[2]), 3), 255, np.uint8)
        return view_colors(*args)

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
