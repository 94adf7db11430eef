"""Scenes in the IDR / NeuS layout, read as they are (no conversion).

::

    SCENE/image/*.png|jpg        the views, in file-name order: view i is the i-th file
    SCENE/mask/                  object masks, optional: view i's is the file of its image's name (any image
                                 suffix), else the i-th file when there are as many as images
    SCENE/cameras.npz            per view i: world_mat_i and scale_mat_i (4x4 each); NeuS's
                                 cameras_sphere.npz is read when there is no cameras.npz

* ``world_mat_i``: its top three rows are the projection ``P = K [R | t]`` of the image as stored, world
  to pixels, up to a factor.  It is decomposed with OpenCV's ``decomposeProjectionMatrix``
  (:func:`m3vsnet.runtime.geometry.cameras.decompose_projection`): K normalised so that ``K[2, 2] = 1``,
  R a proper rotation, ``t = -R C``.  IDR casts its rays through integer pixel coordinates, so K is in the
  project's pixel convention as it stands (no half-pixel shift).  The cameras are in the world frame of
  ``world_mat`` (the capture's, its units), not in the unit sphere's.
* ``scale_mat_i``: the world-from-unit-sphere transform; the object lies inside the sphere it maps the unit
  sphere to (centre ``scale_mat[:3, 3]``, radius its largest singular value).  Each view's depth range is
  that sphere's along the view's axis (:func:`m3vsnet.runtime.layouts.bounded.sphere_depth_range`), over
  :data:`~m3vsnet.runtime.geometry.constants.DEFAULT_DEPTH_NUM` planes: seen from outside, a bound of the
  object, not the surfaces' range (``Camera.range_bound``), which ``--depth-sampling auto`` samples linearly.
* Sources: MVSNet's triangulation-angle score over sample points of the sphere
  (:func:`m3vsnet.runtime.layouts.bounded.point_view_selection`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import is_image_file, stored_size
from m3vsnet.runtime.geometry.cameras import Camera, decompose_projection
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM
from m3vsnet.runtime.layouts.bounded import outside_bound, point_view_selection, sphere_depth_range, sphere_samples
from m3vsnet.runtime.layouts.mvsnet import (ProblemLog, Scene, View, attach_masks, check_camera,
                                            drop_principal_point_outliers)

#: The camera files of the layout, the first present is read (IDR's, then NeuS's).
CAMERA_FILES = ("cameras.npz", "cameras_sphere.npz")
IMAGE_FOLDER = "image"
MASK_FOLDER = "mask"


def camera_file(path: str | os.PathLike) -> Path | None:
    """The layout's camera file in ``path`` (:data:`CAMERA_FILES`), None when there is none."""
    return next((Path(path) / name for name in CAMERA_FILES if (Path(path) / name).is_file()), None)


def is_idr_scene(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like an IDR / NeuS scene (``image/`` and ``cameras.npz``)."""
    return (Path(path) / IMAGE_FOLDER).is_dir() and camera_file(path) is not None


def image_files(root: Path) -> list[Path]:
    """The view images in file-name order (view i is the i-th)."""
    return sorted(p for p in (root / IMAGE_FOLDER).iterdir() if is_image_file(p))


def mask_files(root: Path, images: list[Path]) -> dict[int, Path]:
    """View index -> its mask in ``mask/``: the file of its image's name (any image suffix), else, when the
    folder holds as many images as ``image/`` (IDR's DTU: ``000000.png`` and ``000.png``), the i-th."""
    folder = root / MASK_FOLDER
    if not folder.is_dir():
        return {}
    files = sorted(p for p in folder.iterdir() if is_image_file(p))
    by_stem = {p.stem: p for p in files}
    named = {i: by_stem[image.stem] for i, image in enumerate(images) if image.stem in by_stem}
    if len(named) == len(images) or len(files) != len(images):
        return named
    return dict(enumerate(files))


def read_cameras_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a camera file (:class:`InputError` naming it when it is not a readable ``.npz``)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: np.asarray(data[key], dtype=np.float64) for key in data.files}
    except (OSError, ValueError, EOFError) as err:
        raise InputError(f"not a readable NumPy .npz file ({err.__class__.__name__})", path) from None


def sphere_of(scale_mat: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the sphere ``scale_mat`` maps the unit sphere to (its largest singular value)."""
    return scale_mat[:3, 3].copy(), float(np.linalg.norm(scale_mat[:3, :3], 2))


def idr_camera(arrays: dict[str, np.ndarray], index: int, depth_num: int = DEFAULT_DEPTH_NUM
               ) -> tuple[Camera, np.ndarray, float]:
    """The camera of view ``index`` (depth range from its sphere) and that sphere's centre and radius;
    :class:`InputError` (message only) when its matrices are missing or malformed."""
    matrices = []
    for key in (f"world_mat_{index}", f"scale_mat_{index}"):
        if key not in arrays:
            raise InputError(f"view {index} has no {key}")
        value = arrays[key]
        if value.shape not in ((4, 4), (3, 4)):
            raise InputError(f"{key} must be a 4x4 (or 3x4) matrix, not of shape {value.shape}")
        if not np.issubdtype(value.dtype, np.number) or not np.all(np.isfinite(value)):
            bad = "not numbers" if not np.issubdtype(value.dtype, np.number) else \
                f"{int(np.count_nonzero(~np.isfinite(value)))} of its entries are not finite (NaN or infinite)"
            raise InputError(f"{key} must be a finite matrix: {bad}")
        matrices.append(value)
    world_mat, scale_mat = matrices
    if scale_mat.shape != (4, 4):
        raise InputError(f"scale_mat_{index} must be 4x4")
    try:
        intrinsic, extrinsic, _ = decompose_projection(world_mat[:3, :4])
    except InputError as err:
        raise InputError(f"world_mat_{index}: {err.message}") from None
    centre, radius = sphere_of(scale_mat)
    if not radius > 0:
        raise InputError(f"scale_mat_{index} maps the unit sphere to a point")
    probe = Camera(extrinsic, intrinsic, 1.0, 1.0)
    depth_range = sphere_depth_range(probe, centre, radius)
    if depth_range is None:
        raise InputError(f"view {index}: the bounding sphere of scale_mat_{index} lies behind the camera")
    near, far = depth_range
    bound = "sphere" if outside_bound(probe.center, sphere=(centre, radius)) else None
    return (Camera(extrinsic, intrinsic, near, (far - near) / (depth_num - 1), depth_num, far, range_bound=bound),
            centre, radius)


def load_idr_scene(root: str | os.PathLike, strict: bool = True) -> Scene:
    """Load and validate an IDR / NeuS scene (module docstring); ``strict`` as in
    :func:`m3vsnet.runtime.layouts.mvsnet.load_scene`."""
    root = Path(root)
    fault = ProblemLog(strict)
    problems = fault.problems

    cameras_path = camera_file(root)
    if cameras_path is None or not (root / IMAGE_FOLDER).is_dir():
        raise InputError(f"not an IDR / NeuS scene: needs {IMAGE_FOLDER}/ and {' or '.join(CAMERA_FILES)}", root)
    arrays = read_cameras_npz(cameras_path)
    images = image_files(root)
    if not images:
        raise InputError("scene has no views (no images)", root / IMAGE_FOLDER)
    views: dict[int, View] = {}
    spheres = []
    for index, image_path in enumerate(images):
        try:
            cam, centre, radius = idr_camera(arrays, index)
        except InputError as err:
            fault(InputError(f"{err.message} (the camera of {image_path.name})", cameras_path))
            continue
        try:
            height, width = stored_size(image_path)
            check_camera(cam, (width, height), cameras_path, image_path, f"view {index}")
        except InputError as err:
            fault(err)
            continue
        views[index] = View(index, image_path, cam, (width, height), cameras_path)
        spheres.append((centre, radius))
    drop_principal_point_outliers(views, fault)
    attach_masks(views, mask_files(root, images), fault)
    if not views:
        if strict:
            raise InputError("scene has no valid views", root)
        return Scene(root, views, {}, problems)
    centre, radius = spheres[0]
    pairs = point_view_selection({i: v.cam for i, v in views.items()}, {i: v.size for i, v in views.items()},
                                 sphere_samples(centre, radius))
    return Scene(root, views, pairs, problems)
