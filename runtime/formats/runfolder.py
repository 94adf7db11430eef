"""The run folder of :func:`m3vsnet.runtime.engine.driver.infer_scene`: where each view's outputs go, and
how they are written (the records beside them: :mod:`m3vsnet.runtime.runs.records`).

Layout, every file written atomically::

    RUN/images/{id:08d}.png        the reference image as the network saw it
    RUN/colors/{id:08d}.png        its colour at each depth-map pixel (what fusion colours points with)
    RUN/cams/{id:08d}_cam.txt      the camera of the depth map (1/4 of the network input)
    RUN/depth/{id:08d}.pfm         refined depth (1/4 of the network input); written last
    RUN/confidence/{id:08d}.pfm    probability mass around the depth
    RUN/preview/{id:08d}_depth.png, {id:08d}_confidence.png
    RUN/pair.txt                   the view selection used
    RUN/settings.json              what the depth maps were made with (compared on resume)
    RUN/model.json                 the model file, D and its fusion confidence threshold
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.images import depth_colors_map, write_image
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.geometry.cameras import Camera


class ViewResult(Protocol):
    """What :func:`write_view` writes of one view's result (a ``DepthResult``)."""

    depth: np.ndarray
    confidence: np.ndarray
    camera: Camera
    image: np.ndarray


def view_outputs(out_dir: Path, view_id: int) -> dict[str, Path]:
    """The files one reference view writes (all of them exist once the view is complete)."""
    name = f"{view_id:08d}"
    return {"image": out_dir / "images" / f"{name}.png", "cam": out_dir / "cams" / f"{name}_cam.txt",
            "confidence": out_dir / "confidence" / f"{name}.pfm",
            "preview_depth": out_dir / "preview" / f"{name}_depth.png",
            "preview_confidence": out_dir / "preview" / f"{name}_confidence.png",
            "depth": out_dir / "depth" / f"{name}.pfm"}


def colors_path(out_dir: Path, view_id: int) -> Path:
    """A view's ``colors/`` picture: the image's colour at each depth-map pixel, exactly what fusion samples
    from the image, so that fusion reads a picture of the depth map's size instead of decoding the whole
    image.  Optional (runs made before it, depth maps from elsewhere): not one of :func:`view_outputs`."""
    return out_dir / "colors" / f"{view_id:08d}.png"


#: The run's output subfolders (where interrupted writes may have left hidden temporary files).
OUTPUT_FOLDERS = ("images", "colors", "cams", "depth", "confidence", "preview")


def views_on_disk(out_dir: Path) -> list[int]:
    """Ids of the views that have a depth map in a run folder (complete or not)."""
    depth_dir = out_dir / "depth"
    if not depth_dir.is_dir():
        return []
    return sorted(int(p.stem) for p in depth_dir.glob("*.pfm") if p.stem.isdigit() and not p.name.startswith("."))


def remove_stale_temporaries(out_dir: Path) -> int:
    """Remove the hidden temporary files an interrupted run (kill -9) left in a run's folders; returns
    how many.  Only names of :func:`m3vsnet.runtime.formats.atomic.atomic_path`'s form (``.NAME.XXXX.ext``)."""
    removed = 0
    for folder in (out_dir, *(out_dir / name for name in OUTPUT_FOLDERS)):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if path.name.startswith(".") and path.name.count(".") >= 3 and path.is_file():
                path.unlink()
                removed += 1
    return removed


def colour_depth(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """An RGB picture of a depth map over ``near..far`` (OpenCV's turbo colormap; invalid pixels black)."""
    scaled = np.clip((depth - near) / max(far - near, 1e-12), 0, 1)
    picture = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    picture[~np.isfinite(depth) | (depth <= 0)] = 0
    return picture


def colour_confidence(confidence: np.ndarray) -> np.ndarray:
    """An RGB picture of a confidence map in [0, 1] (OpenCV's viridis colormap)."""
    scaled = (np.clip(np.nan_to_num(confidence), 0, 1) * 255).astype(np.uint8)
    return cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()


def write_view(out_dir: Path, view_id: int, result: ViewResult) -> None:
    """Write one view's outputs atomically, the depth map last (its presence marks a complete view)."""
    paths = view_outputs(out_dir, view_id)
    write_image(paths["image"], result.image)
    write_image(colors_path(out_dir, view_id), depth_colors_map(result.image, result.depth.shape))
    write_cam(paths["cam"], result.camera)
    write_pfm(paths["confidence"], result.confidence.astype(np.float32))
    write_image(paths["preview_depth"], colour_depth(result.depth, result.camera.depth_min,
                                                     result.camera.resolved_depth_max()))
    write_image(paths["preview_confidence"], colour_confidence(result.confidence))
    write_pfm(paths["depth"], result.depth.astype(np.float32))

