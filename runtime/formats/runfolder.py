"""The run folder of :func:`m3vsnet.runtime.engine.driver.infer_scene`: where each view's outputs go,
the records beside them, and what a resumed run compares.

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

import json
import os
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from m3vsnet.runtime.formats.atomic import atomic_write_text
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


#: The run's record of the model that made its depth maps (fusion reads its confidence threshold).
MODEL_RECORD = "model.json"


def write_model_record(out_dir: Path, info) -> None:
    """``RUN/model.json``: the model's file, D and its measured fusion confidence threshold (or null)."""
    path = getattr(info, "path", None)
    record = {"model": str(path) if path is not None else None, "depth_num": info.depth_num,
              "confidence_threshold": getattr(info, "confidence_threshold", None)}
    atomic_write_text(out_dir / MODEL_RECORD, json.dumps(record, indent=1) + "\n")


def model_confidence_threshold(run_dir: str | os.PathLike) -> float | None:
    """The confidence threshold recorded for the model of a run (None: none recorded, or no record)."""
    path = Path(run_dir) / MODEL_RECORD
    try:
        value = json.loads(path.read_text()).get("confidence_threshold")
    except (OSError, ValueError, AttributeError):
        return None
    return float(value) if isinstance(value, (int, float)) and 0.0 <= value <= 1.0 else None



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


#: The file beside a run's outputs recording what its depth maps were made with.
SETTINGS_FILE = "settings.json"
#: The run's output subfolders (where interrupted writes may have left hidden temporary files).
OUTPUT_FOLDERS = ("images", "colors", "cams", "depth", "confidence", "preview")


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's content (a model of a few MB hashes in milliseconds)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_run_record(out_dir: Path) -> dict | None:
    """A run folder's ``settings.json`` as a dict: ``kind``, the ``inference`` settings and the ``views``
    records (None when there is none or it is unreadable)."""
    try:
        recorded = json.loads((out_dir / SETTINGS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return recorded if isinstance(recorded, dict) else None


def settings_differences(old: dict, new: dict) -> list[str]:
    """``"key old -> new"`` for every setting that differs (the model by content, not only by path)."""
    differences = []
    for key in sorted(set(old) | set(new)):
        if key == "model" and old.get("model_sha256") == new.get("model_sha256"):
            continue  # the same model file, moved or copied
        if old.get(key) != new.get(key):
            before, after = old.get(key), new.get(key)
            if key == "model_sha256":
                before, after = str(before)[:12], str(after)[:12]
            if isinstance(before, list):
                before = "x".join(map(str, before))
            if isinstance(after, list):
                after = "x".join(map(str, after))
            differences.append(f"{key} {before} -> {after}")
    return differences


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

