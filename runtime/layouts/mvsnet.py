"""Scenes in the MVSNet test layout, and their validation.

::

    SCENE/images/{id:08d}.jpg|png
    SCENE/cams/{id:08d}_cam.txt
    SCENE/pair.txt
    SCENE/masks/{id:08d}.png        optional object masks (non-zero: the object), each of its image's size

A scene with a bad part is reported with :class:`InputError` naming the file and the fault.
``load_scene(..., strict=False)`` collects every problem instead (``m3vsnet info`` shows them all).
Images of different sizes within a scene are valid: each camera refers to its own image.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import collected_depth_line_notes, read_cam
from m3vsnet.runtime.formats.images import IMAGE_SUFFIXES, read_image
from m3vsnet.runtime.formats.pairfile import Pairs, read_pairs, select_sources
from m3vsnet.runtime.geometry.cameras import Camera, principal_point_outliers

_CAM_NAME = re.compile(r"^(\d+)_cam\.txt$")


class ImageCorrection(Protocol):
    """What a layout's view may apply to its stored image before use (an undistortion to its pinhole camera)."""

    def undistort_image(self, image: np.ndarray) -> np.ndarray: ...


@dataclass
class View:
    """One view: its id, image file, camera, the image's ``(width, height)`` and the file its camera is in
    (a cam file, or the layout's camera file).  ``correction`` is applied to the stored image by
    :meth:`read_image` (None: the image is used as stored)."""

    id: int
    image_path: Path
    cam: Camera
    size: tuple[int, int]
    cam_path: Path | None = None
    correction: ImageCorrection | None = None
    mask_path: Path | None = None  # the layout's object mask of the view (None: it has none)

    def read_image(self) -> np.ndarray:
        """The view's RGB uint8 image as its camera describes it (undistorted where the layout says so)."""
        image = read_image(self.image_path)
        return image if self.correction is None else self.correction.undistort_image(image)

    def read_mask(self) -> np.ndarray | None:
        """The view's object mask as an RGB uint8 image (255: the object, 0: the rest), like its image;
        None when it has none."""
        if self.mask_path is None:
            return None
        mask = np.where(read_image(self.mask_path).max(axis=2, keepdims=True) > 127, 255, 0).astype(np.uint8)
        mask = np.repeat(mask, 3, axis=2)
        return mask if self.correction is None else self.correction.undistort_image(mask)


#: The folder of the MVSNet layout's optional object masks (the DTU scenes of the MVSNet test layout).
MASKS_FOLDER = "masks"


def attach_masks(views: dict[int, "View"], masks: dict[int, Path], fault: "ProblemLog") -> None:
    """Give each view its mask file of ``masks`` (view id -> file); a mask of another size than its image
    is a problem for ``fault`` and the view keeps none."""
    from m3vsnet.runtime.formats.images import stored_size

    for view_id, path in masks.items():
        view = views.get(view_id)
        if view is None:
            continue
        try:
            height, width = stored_size(path)
        except InputError as err:
            fault(err)
            continue
        if (width, height) != view.size:
            fault(InputError(f"the mask of view {view_id} is {width}x{height}, its image "
                             f"{view.size[0]}x{view.size[1]}", path))
            continue
        view.mask_path = path


@dataclass
class Scene:
    """A loaded scene.  ``problems`` is filled only by ``load_scene(strict=False)``."""

    root: Path
    views: dict[int, View]
    pairs: Pairs
    problems: list[InputError] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def view_ids(self) -> list[int]:
        return sorted(self.views)

    def sources(self, ref: int, count: int | None = None) -> list[int]:
        """The best ``count`` source views of ``ref`` from pair.txt (never ``ref`` itself)."""
        return select_sources(self.pairs, ref, count, available=set(self.views))


def is_mvsnet_scene(path: Path) -> bool:
    """Whether ``path`` looks like an MVSNet-layout scene (has ``cams/`` and ``images/``)."""
    return (path / "cams").is_dir() and (path / "images").is_dir()


def find_image(images_dir: Path, view_id: int) -> Path | None:
    """The image of ``view_id`` in ``images_dir`` (``{id:08d}`` with any image suffix), None when there is
    none; two files for one view (``00000000.jpg`` and ``00000000.png``) are an :class:`InputError` naming both."""
    stem = f"{view_id:08d}"
    candidates = sorted(p for p in images_dir.glob(f"{stem}.*")
                        if p.suffix.lower() in IMAGE_SUFFIXES and p.stem == stem and p.is_file())
    if len(candidates) > 1:
        raise InputError(f"view {view_id} has {len(candidates)} images ({', '.join(p.name for p in candidates)}); "
                         f"keep one", images_dir)
    return candidates[0] if candidates else None


class ProblemLog:
    """The problems a scene loader finds: ``fault(err)`` raises at once when ``strict``, else keeps ``err``
    in ``problems`` and the loader goes on with the valid views."""

    def __init__(self, strict: bool):
        self.strict = strict
        self.problems: list[InputError] = []

    def __call__(self, err: InputError) -> None:
        if self.strict:
            raise err
        self.problems.append(err)


def drop_principal_point_outliers(views: dict[int, "View"], fault: ProblemLog) -> None:
    """Remove from ``views`` those whose principal point lies far from where the other views have theirs
    (an image resized after calibration), each one a problem for ``fault``."""
    for view_id, message in principal_point_outliers({i: (v.cam, v.size) for i, v in views.items()}).items():
        fault(InputError(message, views.pop(view_id).image_path))


def check_camera(cam: Camera, size: tuple[int, int], cam_path: Path, image_path: Path,
                 label: str | None = None) -> None:
    """:class:`InputError` when the camera is invalid (naming ``cam_path``) or not of its ``(width, height)``
    image (naming the image); ``label`` says which camera of a file holding several (``view 3``)."""
    prefix = f"{label}: " if label else ""
    bad = cam.problems(size)
    if bad:
        raise InputError(prefix + "; ".join(bad), cam_path)
    bad = cam.scale_problems(size)
    if bad:  # the image and its camera disagree: both named
        raise InputError(f"its camera ({label or cam_path.name}): {'; '.join(bad)}", image_path)


def load_scene(root: str | os.PathLike, depth_line: str = "auto", strict: bool = True,
               pair_path: str | os.PathLike | None = None) -> Scene:
    """Load and validate an MVSNet-layout scene.

    ``strict=True`` raises the first problem as :class:`InputError`; ``strict=False`` returns a
    scene of the valid views with every problem in ``scene.problems``.
    """
    root = Path(root)
    fault = ProblemLog(strict)
    problems = fault.problems

    if not root.is_dir():
        raise InputError("scene folder does not exist", root)
    cams_dir, images_dir = root / "cams", root / "images"
    for folder in (cams_dir, images_dir):
        if not folder.is_dir():
            raise InputError(f"not an MVSNet-layout scene: the folder {folder.name}/ is missing", root)

    cam_ids = sorted(int(m.group(1)) for p in cams_dir.iterdir() if (m := _CAM_NAME.match(p.name)))
    image_ids = sorted(int(p.stem) for p in images_dir.iterdir()
                       if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit() and not p.name.startswith("."))
    if not cam_ids and not image_ids:
        raise InputError("scene has no views (no cams/*_cam.txt and no images/)", root)

    views: dict[int, View] = {}
    with collected_depth_line_notes(cams_dir):  # one warning for the scene, not one per cam file
        for view_id in sorted(set(cam_ids) | set(image_ids)):
            cam_path = cams_dir / f"{view_id:08d}_cam.txt"
            try:
                image_path = find_image(images_dir, view_id)
                if image_path is None:
                    raise InputError(f"no image {view_id:08d}.jpg/.png/... for view {view_id} "
                                     f"(its cam file exists)", images_dir)
                cam = read_cam(cam_path, depth_line)
                height, width = read_image(image_path).shape[:2]
                check_camera(cam, (width, height), cam_path, image_path)
            except InputError as err:
                fault(err)
                continue
            views[view_id] = View(view_id, image_path, cam, (width, height), cam_path)

    drop_principal_point_outliers(views, fault)
    masks_dir = root / MASKS_FOLDER
    if masks_dir.is_dir():
        masks = {}
        for view_id in views:
            try:
                found = find_image(masks_dir, view_id)
            except InputError as err:
                fault(err)
                continue
            if found is not None:
                masks[view_id] = found
        attach_masks(views, masks, fault)

    pair_file = Path(pair_path) if pair_path is not None else root / "pair.txt"
    pairs: Pairs = {}
    try:
        pairs = read_pairs(pair_file)
    except InputError as err:
        fault(err)
    known = set(cam_ids) | set(image_ids)
    for ref, entries in pairs.items():
        unknown = sorted({src for src, _ in entries if src not in known} | ({ref} - known))
        if unknown:
            fault(InputError(f"the entry of view {ref} names views that do not exist: {unknown}", pair_file))
    if not views and strict:
        raise InputError("scene has no valid views", root)
    return Scene(root, views, pairs, problems)
