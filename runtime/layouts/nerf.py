"""Scenes in the NeRF / instant-ngp / nerfstudio ``transforms.json`` layout, read as they are (no conversion).

::

    SCENE/transforms.json        (else transforms_train.json: the original NeRF's training split)
    SCENE/<file_path of each frame>   the views, in the file's frame order (a path without a suffix gets .png)

* **Poses.** Each frame's ``transform_matrix`` is camera-to-world in OpenGL's camera axes (x right, y up,
  the camera looking along -z).  The project's world-to-camera extrinsic (x right, y down, z forward) is
  ``inverse(transform_matrix @ diag(1, -1, -1, 1))``; the world frame and units are the file's.
* **Intrinsics**, per frame or shared (a frame's own keys win): ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``,
  ``h``; without focal lengths, ``camera_angle_x`` (and ``camera_angle_y``): ``fl = 0.5 w / tan(angle / 2)``;
  without ``cx``/``cy``, the image centre.  instant-ngp and nerfstudio put pixel centres at ``i + 0.5``, so
  the principal point moves by half a pixel into the project's convention (:mod:`..geometry.cameras`).
* **Distortion**: the keys instant-ngp writes, ``k1 k2 p1 p2`` (and ``k3``), OpenCV's standard model: the
  images are undistorted with OpenCV to a pinhole camera of the same size
  (:class:`m3vsnet.runtime.geometry.distortion.PinholeUndistortion`, ``alpha = 0`` as for COLMAP
  projects); fisheye models are refused.
* **Depth range**: from the file's sparse points when it names them (nerfstudio's ``ply_file_path``):
  the 1st..99th percentile of the depths of the points a view sees, widened by 25 % (the rule of COLMAP
  projects); else from the scene's box (:func:`scene_box`) along the view's axis
  (:func:`m3vsnet.runtime.layouts.bounded.box_depth_range`), over 192 planes.  A box seen from outside
  bounds an object, its range is not the surfaces' (``Camera.range_bound``): ``--depth-sampling auto``
  samples it linearly.
* **Sources**: MVSNet's triangulation-angle score over the sparse points, else over a grid inside the box
  (:func:`m3vsnet.runtime.layouts.bounded.point_view_selection`).
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import IMAGE_SUFFIXES, stored_size
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM
from m3vsnet.runtime.geometry.distortion import PinholeUndistortion
from m3vsnet.runtime.geometry.selection import percentile_depth_range
from m3vsnet.runtime.layouts.bounded import (box_coverage, box_depth_range, box_samples, outside_bound,
                                             point_view_selection, visible)
from m3vsnet.runtime.layouts.mvsnet import ProblemLog, Scene, View, check_camera, drop_principal_point_outliers

log = logging.getLogger("m3vsnet")

#: The least share of a view's image (the median view's) the scene's box must fill when it gives the
#: depth ranges: a smaller one is not what the cameras look at (an un-normalised capture).
MIN_BOX_COVERAGE = 0.05
#: The file of the layout, the first present is read (the original NeRF's synthetic scenes have no
#: transforms.json, only per-split files).
TRANSFORMS_FILES = ("transforms.json", "transforms_train.json")
#: OpenGL camera axes (y up, z backward) to the project's (y down, z forward).
OPENGL_TO_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])
#: instant-ngp's defaults for a file that gives no ``scale``, ``offset`` or ``aabb_scale``.
NGP_SCALE, NGP_OFFSET, NGP_AABB_SCALE = 0.33, (0.5, 0.5, 0.5), 1.0
#: The standard-model distortion keys, in OpenCV's order.
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
#: Keys of other camera models, refused.
FISHEYE_KEYS = ("k4",)


def transforms_file(path: str | os.PathLike) -> Path | None:
    """The layout's file in ``path`` (:data:`TRANSFORMS_FILES`), None when there is none."""
    return next((Path(path) / name for name in TRANSFORMS_FILES if (Path(path) / name).is_file()), None)


def is_nerf_scene(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a ``transforms.json`` (or ``transforms_train.json``)."""
    return transforms_file(path) is not None


def read_transforms(path: Path) -> dict:
    """The parsed file (:class:`InputError` naming it when it is not JSON with a list of frames)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(f"not a readable JSON file ({err.__class__.__name__})", path) from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise InputError("has no \"frames\" list (a NeRF transforms file names its views there)", path)
    return data


def scene_box(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of the scene's box in the file's frame: its ``aabb`` (``[[x, y, z], [x, y, z]]``)
    when given, else instant-ngp's: the cube of side ``aabb_scale`` about ``(0.5, 0.5, 0.5)`` in ngp's
    space, which a file point ``x`` reaches as ``x * scale + offset`` per axis (instant-ngp then cycles
    the axes, which a cube about that centre does not see)."""
    if "aabb" in data:
        box = np.asarray(data["aabb"], dtype=np.float64)
        if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
            raise InputError(f"\"aabb\" must be [[xmin, ymin, zmin], [xmax, ymax, zmax]], not {data['aabb']!r}")
        return box[0], box[1]
    scale = _number(data, "scale", NGP_SCALE)
    side = _number(data, "aabb_scale", NGP_AABB_SCALE)
    offset = np.asarray(data.get("offset", NGP_OFFSET), dtype=np.float64)
    if not (scale > 0 and side > 0) or offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise InputError("\"scale\" and \"aabb_scale\" must be positive and \"offset\" three numbers")
    return (0.5 - side / 2 - offset) / scale, (0.5 + side / 2 - offset) / scale


def _number(entry: dict, key: str, default: float | None = None) -> float | None:
    value = entry.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"\"{key}\" must be a finite number, not {value!r}")
    return float(value)


def frame_image(root: Path, frame: dict) -> Path:
    """The image file a frame names (``file_path`` relative to the scene; a path without a suffix gets .png)."""
    name = frame.get("file_path")
    if not isinstance(name, str) or not name:
        raise InputError("has no \"file_path\"")
    path = root / name
    if path.is_file():
        return path
    if path.suffix.lower() in IMAGE_SUFFIXES:
        raise InputError(f"its image {name} is missing")
    suffixes = [suffix for lower in IMAGE_SUFFIXES for suffix in (lower, lower.upper())]
    found = [path.with_name(path.name + suffix) for suffix in suffixes if path.with_name(path.name + suffix).is_file()]
    if len(found) > 1:
        raise InputError(f"its image {name} is several files ({', '.join(p.name for p in found)}); keep one")
    if not found:
        raise InputError(f"its image {name} is missing (tried {name} and {name} with "
                         f"{', '.join(IMAGE_SUFFIXES)}, in either case)")
    return found[0]


def frame_extrinsic(frame: dict) -> np.ndarray:
    """World-to-camera 4x4 (project axes) of a frame's OpenGL camera-to-world ``transform_matrix``."""
    matrix = np.asarray(frame.get("transform_matrix", []), dtype=np.float64)
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise InputError("its \"transform_matrix\" is not a finite 4x4 matrix")
    c2w = matrix @ OPENGL_TO_CAMERA
    rotation = c2w[:3, :3].T
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rotation
    extrinsic[:3, 3] = -rotation @ c2w[:3, 3]
    return extrinsic


def frame_intrinsics(data: dict, frame: dict, stored: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(K, distortion)`` of a frame (its own keys over the file's) for its stored ``(width, height)`` image;
    K in the project's pixel convention."""
    entry = {**data, **frame}
    width, height = stored
    for key, size in (("w", width), ("h", height)):
        given = _number(entry, key)
        if given is not None and round(given) != size:
            raise InputError(f"\"{key}\" is {given:g} but the image is {width}x{height}")
    fl_x, fl_y = _number(entry, "fl_x"), _number(entry, "fl_y")
    angle_x, angle_y = _number(entry, "camera_angle_x"), _number(entry, "camera_angle_y")
    for key, angle in (("camera_angle_x", angle_x), ("camera_angle_y", angle_y)):
        if angle is not None and not 0 < angle < math.pi:
            raise InputError(f"\"{key}\" must be a field of view in radians between 0 and pi, not {angle:g}")
    if fl_x is None and angle_x is not None:
        fl_x = 0.5 * width / math.tan(0.5 * angle_x)
    if fl_y is None and angle_y is not None:
        fl_y = 0.5 * height / math.tan(0.5 * angle_y)
    if fl_x is None and fl_y is None:
        raise InputError("no focal length (fl_x, fl_y or camera_angle_x)")
    fl_x, fl_y = fl_x if fl_x is not None else fl_y, fl_y if fl_y is not None else fl_x
    if not (fl_x > 0 and fl_y > 0):
        raise InputError(f"the focal length must be positive, not fl_x={fl_x:g}, fl_y={fl_y:g}")
    cx, cy = _number(entry, "cx", width / 2), _number(entry, "cy", height / 2)
    if entry.get("is_fisheye") or str(entry.get("camera_model", "OPENCV")).upper() not in ("OPENCV", "PINHOLE") \
            or any(_number(entry, key, 0.0) for key in FISHEYE_KEYS):
        raise InputError(f"camera model {entry.get('camera_model', 'fisheye')} is not read (OpenCV's standard "
                         f"model k1 k2 p1 p2 k3 is)")
    intrinsic = np.array([[fl_x, 0.0, cx - 0.5], [0.0, fl_y, cy - 0.5], [0.0, 0.0, 1.0]])
    return intrinsic, np.array([_number(entry, key, 0.0) for key in DISTORTION_KEYS])


def sparse_points(root: Path, data: dict) -> np.ndarray | None:
    """The file's sparse points ``(P, 3)`` (nerfstudio's ``ply_file_path``), None when it names none."""
    name = data.get("ply_file_path")
    if not name:
        return None
    path = root / str(name)
    if not path.is_file():
        raise InputError("the sparse points named by \"ply_file_path\" are missing", path)
    return read_ply(path).points.astype(np.float64)


def load_nerf_scene(root: str | os.PathLike, strict: bool = True, depth_num: int = DEFAULT_DEPTH_NUM) -> Scene:
    """Load and validate a NeRF-layout scene (module docstring); ``strict`` as in
    :func:`m3vsnet.runtime.layouts.mvsnet.load_scene`."""
    root = Path(root)
    fault = ProblemLog(strict)
    problems = fault.problems

    path = transforms_file(root)
    if path is None:
        raise InputError(f"not a NeRF scene: no {' or '.join(TRANSFORMS_FILES)}", root)
    data = read_transforms(path)
    try:
        points = sparse_points(root, data)
        box = scene_box(data)
    except InputError as err:
        raise InputError(err.message, err.path or path) from None
    views: dict[int, View] = {}
    for index, frame in enumerate(data["frames"]):
        try:
            view = _frame_view(root, path, index, frame, data, points, box, depth_num)
        except InputError as err:
            fault(err)
            continue
        views[index] = view
    drop_principal_point_outliers(views, fault)
    drop_repeated_images(views, path, fault)
    if not views:
        if strict:
            raise InputError("scene has no valid views", root)
        return Scene(root, views, {}, problems)
    check_distinct_poses(views, path, fault)
    if points is None:
        check_box_seen(views, box, data, path, fault)
    samples = points if points is not None and len(points) else box_samples(*box)
    pairs = point_view_selection({i: v.cam for i, v in views.items()}, {i: v.size for i, v in views.items()}, samples)
    return Scene(root, views, pairs, problems)


def drop_repeated_images(views: dict[int, View], path: Path, fault: ProblemLog) -> None:
    """Frames that name an image an earlier frame names: dropped with a warning when they repeat its
    camera, a problem for ``fault`` when they give it another (one of the two poses is wrong)."""
    first: dict[str, int] = {}
    for index in sorted(views):
        key = os.path.realpath(views[index].image_path)
        if key not in first:
            first[key] = index
            continue
        view, earlier = views.pop(index), views[first[key]]
        name = view.image_path.relative_to(path.parent) if path.parent in view.image_path.parents else view.image_path
        if np.allclose(view.cam.extrinsic, earlier.cam.extrinsic, rtol=1e-7, atol=1e-9) and \
                np.allclose(view.cam.intrinsic, earlier.cam.intrinsic, rtol=1e-7, atol=1e-9):
            log.warning("%s: frames %d and %d name the same image %s with the same camera: read once", path,
                        first[key], index, name)
        else:
            fault(InputError(f"frames {first[key]} and {index} name the same image {name} with different cameras: "
                             f"one of them is wrong; remove it", path))


def check_distinct_poses(views: dict[int, View], path: Path, fault: ProblemLog) -> None:
    """A problem for ``fault`` when every frame's camera stands at one place: no two views see the scene
    from different places, so no depth can be triangulated."""
    if len(views) < 2:
        return
    centres = np.array([view.cam.center for view in views.values()])
    spread = float(np.linalg.norm(centres - centres[0], axis=1).max())
    far = float(np.median([view.cam.resolved_depth_max() for view in views.values()]))
    if spread <= 1e-6 * far:
        place = ", ".join(f"{c:.4g}" for c in centres[0])
        fault(InputError(f"all {len(views)} frames have their camera at one place ({place}): no two views see "
                         f"the scene from different places, so no depth can be triangulated; each frame's "
                         f"\"transform_matrix\" must be its own pose", path))


def check_box_seen(views: dict[int, View], box: tuple[np.ndarray, np.ndarray], data: dict, path: Path,
                   fault: ProblemLog) -> None:
    """A problem for ``fault`` when the scene's box, which gives the depth ranges, fills too little of the
    views' images (:data:`MIN_BOX_COVERAGE`, median view) to be what they look at."""
    low, high = box
    coverage = float(np.median([box_coverage(v.cam, v.size, low, high) for v in views.values()]))
    if coverage >= MIN_BOX_COVERAGE:
        return
    centre = (low + high) / 2
    distance = float(np.median([np.linalg.norm(v.cam.center - centre) for v in views.values()]))
    source = ("the \"aabb\" box" if "aabb" in data else
              f"instant-ngp's box (no \"aabb\"; \"scale\" {_number(data, 'scale', NGP_SCALE):g}, \"aabb_scale\" "
              f"{_number(data, 'aabb_scale', NGP_AABB_SCALE):g})")
    fault(InputError(f"{source} spans {float((high - low).max()):.3g} units and the cameras stand {distance:.3g} "
                     f"units from it: it fills {100 * coverage:.1f} % of a view's image (median), so it is not what "
                     f"they look at and its depth ranges would miss the scene (an un-normalised capture?); give the "
                     f"scene's box (\"aabb\": [[xmin, ymin, zmin], [xmax, ymax, zmax]], or \"scale\" and "
                     f"\"offset\" that map it into instant-ngp's unit cube) or its sparse points (\"ply_file_path\")",
                     path))


def _frame_view(root: Path, path: Path, index: int, frame: dict, data: dict, points: np.ndarray | None,
                box: tuple[np.ndarray, np.ndarray], depth_num: int) -> View:
    """One frame as a view (:class:`InputError` naming the file and the frame)."""
    if not isinstance(frame, dict):
        raise InputError(f"frame {index} is not an object", path)
    try:
        image_path = frame_image(root, frame)
    except InputError as err:
        raise InputError(f"frame {index}: {err.message}", path) from None
    height, width = stored_size(image_path)
    try:
        extrinsic = frame_extrinsic(frame)
        intrinsic, distortion = frame_intrinsics(data, frame, (width, height))
        correction = PinholeUndistortion(intrinsic, distortion, (width, height))
    except InputError as err:
        raise InputError(f"frame {index} ({frame.get('file_path')}): {err.message}", path) from None
    probe = Camera(extrinsic, correction.new_intrinsic, 1.0, 1.0)
    depth_range, bound = None, None
    if points is not None:
        seen = points[visible(probe, (width, height), points)]
        depth_range = percentile_depth_range((seen @ probe.rotation.T + probe.translation)[:, 2])
    if depth_range is None:
        depth_range, bound = box_depth_range(probe, *box), "box" if outside_bound(probe.center, box=box) else None
    if depth_range is None:
        raise InputError(f"frame {index} ({frame.get('file_path')}): the scene's box lies behind the camera", path)
    near, far = depth_range
    cam = Camera(extrinsic, correction.new_intrinsic, near, (far - near) / (depth_num - 1), depth_num, far,
                 range_bound=bound)
    check_camera(cam, (width, height), path, image_path, f"frame {index}")
    return View(index, image_path, cam, (width, height), path, None if correction.identity else correction)
