"""Conversion of a COLMAP project to an MVSNet-layout scene (``images/``, ``cams/``, ``pair.txt``).

Non-pinhole cameras are undistorted to a pinhole ``K`` (:mod:`m3vsnet.runtime.sources.undistort`);
depth ranges and sources come from the sparse points (:mod:`m3vsnet.runtime.sources.views`).
The MVSNet cams written here follow the project's convention (centre of the top-left pixel at
``(0, 0)``, see :mod:`m3vsnet.runtime.geometry.cameras`), so the principal point is shifted by half a
pixel on conversion.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from tqdm import tqdm

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.images import read_image, stored_size, write_image
from m3vsnet.runtime.formats.pairfile import write_pairs
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM
from m3vsnet.runtime.layouts.colmap import find_images_dir, read_model
from m3vsnet.runtime.sources.undistort import Undistortion
from m3vsnet.runtime.sources.views import PlannedView, plan_views

log = logging.getLogger("m3vsnet")


def convert_colmap(project_dir: str | os.PathLike, out_dir: str | os.PathLike, images_dir: str | os.PathLike | None = None,
                   max_sources: int = 10, depth_num: int = DEFAULT_DEPTH_NUM, margin: float = 0.25, alpha: float = 0.0,
                   image_format: str = "jpg", progress: bool = True, into_existing: bool = False) -> Path:
    """Convert a COLMAP project to an MVSNet-layout scene at ``out_dir`` (images/, cams/, pair.txt).

    Views are numbered in image-name order; ``out_dir/image_names.txt`` maps each id to the
    COLMAP image name.  Images are undistorted to pinhole cameras; cam files carry the 4-number
    depth line ``DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX``.  Views whose depth range cannot be
    estimated are skipped with a warning.  Every file is written atomically.

    ``out_dir`` must be absent or empty: everything (images present, of their cameras' sizes) is
    checked first, and the scene is built beside it and renamed into place, so a failed or
    interrupted conversion leaves nothing half-built.  ``into_existing`` writes into a folder that
    holds other things (the SfM workspace of :func:`m3vsnet.runtime.sources.sfm.images_to_scene`).
    """
    if depth_num < 2:
        raise InputError(f"--depth-num must be at least 2, not {depth_num}")
    if image_format not in ("jpg", "png"):
        raise InputError(f"image format must be jpg or png, not {image_format!r}")
    project = Path(project_dir)
    model = read_model(project)
    if not model.images:
        raise InputError("the COLMAP model has no registered images", model.path)
    images_root = Path(images_dir) if images_dir is not None else find_images_dir(project, model.path)
    if not images_root.is_dir():
        raise InputError("images folder of the COLMAP project is missing (pass --images)", images_root)
    kept = convertible_views(plan_views(model, margin), model.path)
    final = Path(out_dir)
    check_output_folder(final, into_existing)
    check_images(kept, images_root)  # everything checked before anything is written
    # Built beside the target and renamed at the end: an interrupted conversion leaves no half scene.
    out = final if into_existing else _partial_folder(final)
    write_scene(out, kept, images_root, depth_num, max_sources, alpha, image_format, progress)
    if not into_existing:
        if final.is_dir():
            final.rmdir()  # empty (checked above)
        os.replace(out, final)
    return final


def convertible_views(views: list[PlannedView], model_path: Path) -> list[PlannedView]:
    """The planned views without problems (the others are skipped with a warning); :class:`InputError`
    when none is left."""
    kept = [v for v in views if not v.problems]
    for view in views:
        if view.problems:
            log.warning("%s: skipped (%s)", view.image.name, "; ".join(view.problems))
    if not kept:
        raise InputError("no view of the COLMAP model can be converted", model_path)
    return kept


def check_output_folder(out: Path, into_existing: bool) -> None:
    """:class:`InputError` unless ``out`` is absent or an empty folder (any folder with ``into_existing``)."""
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not into_existing)):
        raise InputError("output folder is not empty (give a new or empty folder)" if out.is_dir()
                         else "is a file, not a folder", out)


def check_images(views: list[PlannedView], images_root: Path) -> None:
    """:class:`InputError` when a view's image file is missing or not of its camera's size."""
    for view in views:
        image_path = images_root / view.image.name
        if not image_path.is_file():
            raise InputError("image file named by the COLMAP model is missing", image_path)
        height, width = stored_size(image_path)
        if (width, height) != (view.camera.width, view.camera.height):
            raise InputError(f"the image is {width}x{height} but its COLMAP camera {view.camera.camera_id} is "
                             f"{view.camera.width}x{view.camera.height}", image_path)


def _partial_folder(final: Path) -> Path:
    """The hidden folder beside ``final`` a scene is built in (a leftover of an earlier attempt removed)."""
    out = final.parent / f".{final.name}.partial"
    if out.exists():
        shutil.rmtree(out)
    return out


def write_scene(out: Path, views: list[PlannedView], images_root: Path, depth_num: int, max_sources: int,
                alpha: float, image_format: str, progress: bool) -> None:
    """Write the converted views into ``out``: undistorted images, cams, pair.txt and image_names.txt
    (last: its presence marks a finished conversion)."""
    new_ids = {v.view_id: i for i, v in enumerate(views)}
    undistortions: dict[int, Undistortion] = {}
    pairs = {}
    iterator = views
    if progress:
        iterator = tqdm(views, desc="convert", unit="view", leave=False)
    for view in iterator:
        view_id = new_ids[view.view_id]
        image_path = images_root / view.image.name
        undistortion = undistortions.get(view.camera.camera_id)
        if undistortion is None:
            undistortion = undistortions[view.camera.camera_id] = Undistortion(view.camera, alpha)
        image = read_image(image_path)
        try:
            image = undistortion.undistort_image(image)
        except InputError as err:
            raise InputError(err.message, image_path) from None
        near, far = view.depth_range
        cam = Camera(view.image.extrinsic, undistortion.new_intrinsic, near, (far - near) / (depth_num - 1),
                     depth_num, far)
        write_image(out / "images" / f"{view_id:08d}.{image_format}", image)
        write_cam(out / "cams" / f"{view_id:08d}_cam.txt", cam)
        pairs[view_id] = [(new_ids[src], score) for src, score in view.sources if src in new_ids][:max_sources]
    write_pairs(out / "pair.txt", pairs)
    atomic_write_text(out / "image_names.txt",
                      "".join(f"{new_ids[v.view_id]:08d} {v.image.name}\n" for v in views))
