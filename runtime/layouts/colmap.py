"""COLMAP sparse models: reading (text and binary), undistortion, and conversion to MVSNet layout.

A COLMAP project is a folder with ``images/`` and a sparse model in ``sparse/0/`` or ``sparse/``
(``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``; binary is preferred when both
exist, as COLMAP does).  The readers here are small and self-contained (numpy + struct), so the
runtime needs no pycolmap; the tests check them against pycolmap's own reader.

Conversion (:func:`convert_colmap`) follows the usual MVSNet recipe (``colmap2mvsnet``):

* non-pinhole cameras are undistorted through OpenCV to a pinhole ``K`` (:class:`Undistortion`);
* each view's depth range is the 1st..99th percentile of the depths of the sparse points it
  observes, widened by a margin (:func:`depth_range`);
* source views are ranked by a triangulation-angle score summed over shared points,
  ``exp(-(theta - theta0)^2 / (2 sigma^2))`` with ``sigma1`` for ``theta <= theta0`` and
  ``sigma2`` above (:func:`view_selection_scores`).

COLMAP's poses are world-to-camera (``x_cam = R(q) x_world + t``) and its pixel convention puts
the centre of the top-left pixel at ``(0.5, 0.5)``; the MVSNet cams written here follow the
project's convention (centre of the top-left pixel at ``(0, 0)``, see :mod:`cameras`), so the
principal point is shifted by half a pixel on conversion.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.errors import InputError

log = logging.getLogger("m3vsnet")

#: COLMAP camera models: id -> (name, number of parameters).
CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
    12: ("SIMPLE_DIVISION", 4),
    13: ("DIVISION", 5),
    14: ("SIMPLE_FISHEYE", 3),
    15: ("FISHEYE", 4),
    16: ("EUCM", 6),
    17: ("EQUIRECTANGULAR", 2),
}
MODEL_IDS = {name: model_id for model_id, (name, _) in CAMERA_MODELS.items()}
MODEL_PARAM_COUNTS = {name: count for name, count in CAMERA_MODELS.values()}

#: COLMAP's "no 3D point" id (-1 in text, 2^64 - 1 in binary).
INVALID_POINT3D = -1

#: The view-selection recipe of MVSNet's colmap2mvsnet.
THETA0_DEG = 5.0
SIGMA1_DEG = 1.0
SIGMA2_DEG = 10.0


# --- the model ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ColmapCamera:
    """A COLMAP camera: model name, image size and the model's parameters (COLMAP pixel convention)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def pinhole(self) -> np.ndarray:
        """``K`` from the model's focal length(s) and principal point (COLMAP pixel convention)."""
        p = self.params
        if self.model == "EQUIRECTANGULAR":
            raise InputError("an EQUIRECTANGULAR camera has no pinhole intrinsics")
        if self.model in _SINGLE_FOCAL:
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def is_pinhole(self) -> bool:
        return self.model in ("SIMPLE_PINHOLE", "PINHOLE")


_SINGLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                 "SIMPLE_DIVISION", "SIMPLE_FISHEYE"}


@dataclass
class ColmapImage:
    """A registered COLMAP image: pose ``qvec`` (w, x, y, z) and ``tvec`` (world-to-camera),
    its camera, file name, and its 2D observations with the ids of their 3D points (-1: none)."""

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def rotation(self) -> np.ndarray:
        return quaternion_to_rotation(self.qvec)

    @property
    def extrinsic(self) -> np.ndarray:
        """4x4 world-to-camera matrix."""
        ext = np.eye(4)
        ext[:3, :3] = self.rotation
        ext[:3, 3] = self.tvec
        return ext

    @property
    def center(self) -> np.ndarray:
        return -self.rotation.T @ self.tvec


@dataclass
class ColmapPoints:
    """The sparse points as arrays: ``ids (M,)``, ``xyz (M, 3)``, ``rgb (M, 3)`` uint8, ``error (M,)``,
    and each point's track as ``(image_id, point2D_idx)`` pairs."""

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    tracks: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class ColmapModel:
    """A sparse model as read from ``path`` (``format`` is ``"binary"`` or ``"text"``)."""

    path: Path
    format: str
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints

    def point_index(self) -> dict[int, int]:
        """Point id -> row in ``points``."""
        return {int(pid): row for row, pid in enumerate(self.points.ids)}


def quaternion_to_rotation(qvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (normalised first)."""
    w, x, y, z = np.asarray(qvec, dtype=np.float64) / np.linalg.norm(qvec)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# --- checks shared by both readers ------------------------------------------------------------
def _check_camera(camera_id: int, model: str, width: int, height: int, params: list[float], where: str,
                  path) -> ColmapCamera:
    if model not in MODEL_PARAM_COUNTS:
        raise InputError(f"{where}: unknown camera model {model[:40]!r}", path)
    if len(params) != MODEL_PARAM_COUNTS[model]:
        raise InputError(f"{where}: a {model} camera has {MODEL_PARAM_COUNTS[model]} parameters, "
                         f"found {len(params)}", path)
    if width <= 0 or height <= 0:
        raise InputError(f"{where}: camera {camera_id} has an empty size {width}x{height}", path)
    if not all(math.isfinite(v) for v in params):
        raise InputError(f"{where}: camera {camera_id} has a non-finite parameter", path)
    return ColmapCamera(camera_id, model, width, height, np.array(params, dtype=np.float64))


def _check_pose(image_id: int, qvec: list[float], tvec: list[float], where: str, path) -> None:
    if not all(math.isfinite(v) for v in list(qvec) + list(tvec)):
        raise InputError(f"{where}: image {image_id} has a non-finite pose", path)
    if not 1e-6 < math.sqrt(sum(v * v for v in qvec)) < 1e6:
        raise InputError(f"{where}: image {image_id} has a degenerate quaternion", path)


def _text_lines(text: str):
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield lineno, line


# --- text readers -----------------------------------------------------------------------------
def parse_cameras_text(text: str, path=None) -> dict[int, ColmapCamera]:
    """``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`` per line."""
    cameras: dict[int, ColmapCamera] = {}
    for lineno, line in _text_lines(text):
        parts = line.split()
        where = f"line {lineno}"
        try:
            camera_id, model, width, height = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except (ValueError, IndexError):
            raise InputError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS, found {line[:60]!r}",
                             path) from None
        if camera_id in cameras:
            raise InputError(f"{where}: camera {camera_id} is listed twice", path)
        cameras[camera_id] = _check_camera(camera_id, model, width, height, params, where, path)
    return cameras


def parse_images_text(text: str, path=None) -> dict[int, ColmapImage]:
    """``images.txt``: per image a pose line ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``
    and a line of ``X Y POINT3D_ID`` triples (possibly empty)."""
    images: dict[int, ColmapImage] = {}
    # The observation line may be empty, so blank lines count here: only comments are skipped.
    lines = [(n, ln.strip()) for n, ln in enumerate(text.splitlines(), 1) if not ln.lstrip().startswith("#")]
    while lines and not lines[-1][1]:
        lines.pop()
    i = 0
    while i < len(lines):
        lineno, line = lines[i]
        if not line:  # blank line between entries (not after a pose line)
            i += 1
            continue
        parts = line.split(maxsplit=9)
        where = f"line {lineno}"
        try:
            image_id = int(parts[0])
            qvec = [float(v) for v in parts[1:5]]
            tvec = [float(v) for v in parts[5:8]]
            camera_id = int(parts[8])
            name = parts[9]
        except (ValueError, IndexError):
            raise InputError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                             f"found {line[:60]!r}", path) from None
        _check_pose(image_id, qvec, tvec, where, path)
        obs_line = lines[i + 1][1] if i + 1 < len(lines) else ""
        values = obs_line.split()
        if len(values) % 3:
            raise InputError(f"line {lineno + 1}: observations must be X Y POINT3D_ID triples", path)
        try:
            triples = np.array([float(v) for v in values], dtype=np.float64).reshape(-1, 3)
            ids = np.array([int(v) for v in values[2::3]], dtype=np.int64)
        except (ValueError, OverflowError):
            raise InputError(f"line {lineno + 1}: malformed observations {obs_line[:60]!r}", path) from None
        if not np.all(np.isfinite(triples[:, :2])):
            raise InputError(f"line {lineno + 1}: non-finite observation", path)
        if image_id in images:
            raise InputError(f"{where}: image {image_id} is listed twice", path)
        images[image_id] = ColmapImage(image_id, np.array(qvec), np.array(tvec), camera_id, name,
                                       triples[:, :2].copy(), ids)
        i += 2
    return images


def parse_points3d_text(text: str, path=None) -> ColmapPoints:
    """``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR TRACK[]`` with ``(IMAGE_ID, POINT2D_IDX)`` pairs."""
    ids, xyz, rgb, error, tracks = [], [], [], [], []
    for lineno, line in _text_lines(text):
        parts = line.split()
        try:
            point_id = int(parts[0])
            coords = [float(v) for v in parts[1:4]]
            colour = [int(v) for v in parts[4:7]]
            err = float(parts[7])
            track = [int(v) for v in parts[8:]]
        except (ValueError, IndexError):
            raise InputError(f"line {lineno}: expected POINT3D_ID X Y Z R G B ERROR TRACK, found {line[:60]!r}",
                             path) from None
        if len(coords) != 3 or len(colour) != 3 or len(track) % 2:
            raise InputError(f"line {lineno}: malformed point {line[:60]!r}", path)
        if not all(math.isfinite(v) for v in coords):
            raise InputError(f"line {lineno}: point {point_id} has a non-finite coordinate", path)
        if not all(0 <= c <= 255 for c in colour):
            raise InputError(f"line {lineno}: point {point_id} has a colour outside 0..255", path)
        ids.append(point_id)
        xyz.append(coords)
        rgb.append(colour)
        error.append(err)
        try:
            tracks.append(np.array(track, dtype=np.int64).reshape(-1, 2))
        except OverflowError:
            raise InputError(f"line {lineno}: track id out of range", path) from None
    return _points(ids, xyz, rgb, error, tracks, path)


def _points(ids, xyz, rgb, error, tracks, path) -> ColmapPoints:
    try:
        id_array = np.array(ids, dtype=np.int64)
    except OverflowError:
        raise InputError("point id out of range", path) from None
    if len(set(id_array.tolist())) != len(id_array):
        raise InputError("a 3D point id is listed twice", path)
    return ColmapPoints(id_array, np.array(xyz, dtype=np.float64).reshape(-1, 3),
                        np.array(rgb, dtype=np.uint8).reshape(-1, 3), np.array(error, dtype=np.float64), tracks)


# --- binary readers ---------------------------------------------------------------------------
class _Reader:
    """Little-endian struct reads over bytes that raise :class:`InputError` when data runs out."""

    def __init__(self, data: bytes, path) -> None:
        self.data, self.offset, self.path = data, 0, path

    def read(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.offset + size > len(self.data):
            raise InputError(f"binary model file is truncated at byte {self.offset}", self.path)
        values = struct.unpack_from("<" + fmt, self.data, self.offset)
        self.offset += size
        return values

    def array(self, dtype: str, count: int) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        if count < 0 or self.offset + size > len(self.data):
            raise InputError(f"binary model file is truncated at byte {self.offset}", self.path)
        values = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.offset)
        self.offset += size
        return values

    def string(self) -> str:
        end = self.data.find(b"\x00", self.offset)
        if end < 0:
            raise InputError(f"binary model file is truncated in a name at byte {self.offset}", self.path)
        raw = self.data[self.offset:end]
        self.offset = end + 1
        return raw.decode("utf-8", errors="surrogateescape")

    def finish(self) -> None:
        if self.offset != len(self.data):
            raise InputError(f"binary model file has {len(self.data) - self.offset} bytes after its last entry",
                             self.path)


def parse_cameras_binary(data: bytes, path=None) -> dict[int, ColmapCamera]:
    """``cameras.bin``: ``uint64 n``, then per camera ``int32 id, int32 model, uint64 w, uint64 h, double[]``."""
    reader = _Reader(data, path)
    (count,) = reader.read("Q")
    cameras: dict[int, ColmapCamera] = {}
    for index in range(count):
        camera_id, model_id, width, height = reader.read("iiQQ")
        where = f"camera #{index}"
        if model_id not in CAMERA_MODELS:
            raise InputError(f"{where}: unknown camera model id {model_id}", path)
        name, num_params = CAMERA_MODELS[model_id]
        params = reader.array("<f8", num_params).tolist()
        if camera_id in cameras:
            raise InputError(f"{where}: camera {camera_id} is listed twice", path)
        cameras[camera_id] = _check_camera(camera_id, name, width, height, params, where, path)
    reader.finish()
    return cameras


def parse_images_binary(data: bytes, path=None) -> dict[int, ColmapImage]:
    """``images.bin``: ``uint64 n``, then per image ``uint32 id, double qvec[4], double tvec[3],
    uint32 camera_id, name\\0, uint64 n2d, (double x, double y, int64 point3D_id)[n2d]``."""
    reader = _Reader(data, path)
    (count,) = reader.read("Q")
    images: dict[int, ColmapImage] = {}
    for index in range(count):
        image_id, *pose, camera_id = reader.read("I7dI")
        name = reader.string()
        (num_points,) = reader.read("Q")
        if num_points > len(data):
            raise InputError(f"image #{index}: {num_points} observations cannot fit in the file", path)
        obs = reader.array(np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")]), num_points)
        where = f"image #{index}"
        _check_pose(image_id, pose[:4], pose[4:], where, path)
        xys = np.stack([obs["x"], obs["y"]], axis=1).astype(np.float64)
        if not np.all(np.isfinite(xys)):
            raise InputError(f"{where}: non-finite observation", path)
        if image_id in images:
            raise InputError(f"{where}: image {image_id} is listed twice", path)
        images[image_id] = ColmapImage(image_id, np.array(pose[:4]), np.array(pose[4:]), camera_id, name,
                                       xys, obs["id"].astype(np.int64))
    reader.finish()
    return images


def parse_points3d_binary(data: bytes, path=None) -> ColmapPoints:
    """``points3D.bin``: ``uint64 n``, then per point ``uint64 id, double xyz[3], uint8 rgb[3],
    double error, uint64 track_length, (uint32 image_id, uint32 point2D_idx)[track_length]``."""
    reader = _Reader(data, path)
    (count,) = reader.read("Q")
    ids, xyz, rgb, error, tracks = [], [], [], [], []
    for index in range(count):
        point_id, x, y, z, r, g, b, err, length = reader.read("Q3d3BdQ")
        if length > len(data):
            raise InputError(f"point #{index}: a track of {length} cannot fit in the file", path)
        track = reader.array("<u4", 2 * length).astype(np.int64).reshape(-1, 2)
        if not all(math.isfinite(v) for v in (x, y, z)):
            raise InputError(f"point #{index}: point {point_id} has a non-finite coordinate", path)
        if point_id >= 2 ** 63:
            raise InputError(f"point #{index}: point id {point_id} out of range", path)
        ids.append(point_id)
        xyz.append((x, y, z))
        rgb.append((r, g, b))
        error.append(err)
        tracks.append(track)
    reader.finish()
    return _points(ids, xyz, rgb, error, tracks, path)


# --- finding and reading a model ----------------------------------------------------------------
_MODEL_FILES = ("cameras", "images", "points3D")


def _has_model(folder: Path) -> bool:
    return any((folder / f"cameras{ext}").is_file() for ext in (".bin", ".txt"))


def find_model_dir(project: str | os.PathLike) -> Path:
    """The sparse model folder of a COLMAP project: the folder itself, ``sparse/0``, ``sparse``,
    or the only model under ``sparse/``."""
    project = Path(project)
    if not project.is_dir():
        raise InputError("COLMAP project folder does not exist", project)
    for candidate in (project, project / "sparse" / "0", project / "sparse"):
        if _has_model(candidate):
            return candidate
    for candidate in (project, project / "sparse" / "0", project / "sparse"):
        present = sorted(p.name for p in candidate.glob("*") if p.stem in ("images", "points3D")
                         and p.suffix in (".bin", ".txt")) if candidate.is_dir() else []
        if present:
            raise InputError(f"the COLMAP sparse model has {', '.join(present)} but no cameras.bin or cameras.txt",
                             candidate)
    sparse = project / "sparse"
    if sparse.is_dir():
        models = sorted(p for p in sparse.iterdir() if p.is_dir() and _has_model(p))
        if len(models) == 1:
            return models[0]
        if models:
            raise InputError(f"several sparse models ({', '.join(p.name for p in models)}); name one", sparse)
    raise InputError("no COLMAP sparse model (cameras.bin/.txt in sparse/0/, sparse/ or here)", project)


def is_colmap_project(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds (or is) a COLMAP sparse model."""
    try:
        find_model_dir(path)
    except InputError:
        return False
    return True


def read_model(path: str | os.PathLike) -> ColmapModel:
    """Read a COLMAP sparse model from a project folder or a model folder (binary preferred)."""
    folder = find_model_dir(path)
    fmt = "binary" if (folder / "cameras.bin").is_file() else "text"
    ext = ".bin" if fmt == "binary" else ".txt"
    parsed = []
    for stem, text_parser, bin_parser in (("cameras", parse_cameras_text, parse_cameras_binary),
                                          ("images", parse_images_text, parse_images_binary),
                                          ("points3D", parse_points3d_text, parse_points3d_binary)):
        file = folder / f"{stem}{ext}"
        try:
            data = file.read_bytes()
        except FileNotFoundError:
            raise InputError(f"COLMAP model file is missing (the model has cameras{ext})", file) from None
        except OSError as exc:
            raise InputError(f"COLMAP model file is unreadable ({exc.__class__.__name__})", file) from None
        if fmt == "binary":
            parsed.append(bin_parser(data, file))
        else:
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError:
                raise InputError("COLMAP text file is not UTF-8", file) from None
            parsed.append(text_parser(text, file))
    cameras, images, points = parsed
    for image in images.values():
        if image.camera_id not in cameras:
            raise InputError(f"image {image.image_id} ({image.name}) uses camera {image.camera_id}, "
                             f"which is not in cameras{ext}", folder / f"images{ext}")
    return ColmapModel(folder, fmt, cameras, images, points)


# --- distortion models and undistortion ---------------------------------------------------------
_OPENCV_STANDARD = {"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}
_OPENCV_FISHEYE = {"OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE"}
_NUMPY_MODELS = {"FOV", "SIMPLE_DIVISION", "DIVISION"}
#: Models whose images :class:`Undistortion` can bring to a pinhole camera.
UNDISTORTABLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"} | _OPENCV_STANDARD | _OPENCV_FISHEYE | _NUMPY_MODELS


def opencv_distortion(camera: ColmapCamera) -> np.ndarray:
    """OpenCV distortion coefficients of a COLMAP camera (``k1 k2 p1 p2 [k3 k4 k5 k6]`` for the
    standard model, ``k1 k2 k3 k4`` for the fisheye model)."""
    p, m = camera.params, camera.model
    if m in ("SIMPLE_PINHOLE", "PINHOLE"):
        return np.zeros(4)
    if m == "SIMPLE_RADIAL":
        return np.array([p[3], 0, 0, 0])
    if m == "RADIAL":
        return np.array([p[3], p[4], 0, 0])
    if m == "OPENCV":
        return p[4:8].copy()
    if m == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = p[4:12]
        return np.array([k1, k2, p1, p2, k3, k4, k5, k6])
    if m == "OPENCV_FISHEYE":
        return p[4:8].copy()
    if m == "SIMPLE_RADIAL_FISHEYE":
        return np.array([p[3], 0, 0, 0])
    if m == "RADIAL_FISHEYE":
        return np.array([p[3], p[4], 0, 0])
    if m in ("SIMPLE_FISHEYE", "FISHEYE"):
        return np.zeros(4)
    raise InputError(f"camera model {m} has no OpenCV distortion coefficients")


def distort_normalized(camera: ColmapCamera, xy: np.ndarray) -> np.ndarray:
    """COLMAP's forward model for the models OpenCV lacks: normalised image-plane points
    ``(..., 2)`` (``x/z, y/z``) to distorted normalised points (before ``K``)."""
    p, m = camera.params, camera.model
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    if m == "FOV":
        omega = p[4]
        if omega * omega < 1e-4:
            factor = (omega * omega * r2) / 3 - omega * omega / 12 + 1
        else:
            tan_half = math.tan(omega / 2)
            r = np.sqrt(r2)
            with np.errstate(divide="ignore", invalid="ignore"):
                factor = np.where(r2 < 1e-4, (-2 * tan_half * (4 * r2 * tan_half ** 2 - 3)) / (3 * omega),
                                  np.arctan(r * 2 * tan_half) / (r * omega))
        return np.stack([x * factor, y * factor], axis=-1)
    if m in ("SIMPLE_DIVISION", "DIVISION"):
        # COLMAP's division model maps undistorted (u, v) to distorted ones by
        # u_d = u * 2 / (1 + sqrt(1 - 4 k r^2)), the inverse of u = u_d / (1 + k r_d^2).
        k = p[3] if m == "SIMPLE_DIVISION" else p[4]
        with np.errstate(invalid="ignore", divide="ignore"):
            disc = 1 - 4 * k * r2
            factor = np.where(np.abs(k * r2) < 1e-12, 1.0, 2 / (1 + np.sqrt(np.maximum(disc, 0))))
            factor = np.where(disc < 0, np.nan, factor)
        return np.stack([x * factor, y * factor], axis=-1)
    raise InputError(f"camera model {m}: no forward model here")


class Undistortion:
    """Undistort the images of one COLMAP camera to a pinhole camera of the same size.

    ``alpha`` (0..1) picks the new ``K`` as OpenCV does: 0 keeps only valid pixels (no black
    border), 1 keeps every source pixel.  Pinhole cameras pass through unchanged.  Intrinsics
    here are in the project's pixel convention (top-left pixel centre at ``(0, 0)``).
    """

    def __init__(self, camera: ColmapCamera, alpha: float = 0.0) -> None:
        if camera.model not in UNDISTORTABLE_MODELS:
            raise InputError(f"camera {camera.camera_id}: undistortion of the {camera.model} model is not supported; "
                             f"undistort with 'colmap image_undistorter' first")
        self.camera = camera
        self.size = (camera.width, camera.height)
        self.intrinsic = camera.pinhole()
        self.intrinsic[:2, 2] -= 0.5  # COLMAP's (0.5, 0.5) pixel centre -> ours (0, 0)
        self.kind = ("pinhole" if camera.is_pinhole else "opencv" if camera.model in _OPENCV_STANDARD
                     else "fisheye" if camera.model in _OPENCV_FISHEYE else "numpy")
        self.new_intrinsic = self._new_intrinsic(alpha)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    def _new_intrinsic(self, alpha: float) -> np.ndarray:
        k = self.intrinsic
        if self.kind == "opencv":
            new_k, _ = cv2.getOptimalNewCameraMatrix(k, opencv_distortion(self.camera), self.size, alpha, self.size)
        elif self.kind == "fisheye":
            new_k = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                k, opencv_distortion(self.camera), self.size, np.eye(3), balance=alpha)
        else:
            new_k = k.copy()
        new_k = np.asarray(new_k, dtype=np.float64)
        if not np.all(np.isfinite(new_k)) or new_k[0, 0] <= 0 or new_k[1, 1] <= 0:
            raise InputError(f"camera {self.camera.camera_id}: its {self.camera.model} distortion cannot be undone "
                             f"into a pinhole camera (parameters {self.camera.params.tolist()})")
        return new_k

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 ``(H, W)``: where in the distorted image each new pixel samples."""
        if self._maps is None:
            w, h = self.size
            k, new_k = self.intrinsic, self.new_intrinsic
            if self.kind in ("opencv", "pinhole"):
                dist = opencv_distortion(self.camera)
                map_x, map_y = cv2.initUndistortRectifyMap(k, dist, None, new_k, self.size, cv2.CV_32FC1)
            elif self.kind == "fisheye":
                map_x, map_y = cv2.fisheye.initUndistortRectifyMap(
                    k, opencv_distortion(self.camera), np.eye(3), new_k, self.size, cv2.CV_32FC1)
            else:
                u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
                pix = self.distort_pixels(np.stack([u, v], axis=-1))
                map_x, map_y = pix[..., 0].astype(np.float32), pix[..., 1].astype(np.float32)
            self._maps = (map_x, map_y)
        return self._maps

    def distort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` of the undistorted image to the distorted (original) image's pixels."""
        pixels = np.asarray(pixels, dtype=np.float64)
        homog = np.concatenate([pixels, np.ones_like(pixels[..., :1])], axis=-1)
        norm = (homog @ np.linalg.inv(self.new_intrinsic).T)[..., :2]
        if self.kind == "pinhole":
            dist_norm = norm
        elif self.kind == "opencv":
            pts = np.concatenate([norm, np.ones_like(norm[..., :1])], axis=-1).reshape(-1, 1, 3)
            out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.intrinsic, opencv_distortion(self.camera))
            return out.reshape(pixels.shape)
        elif self.kind == "fisheye":
            pts = np.concatenate([norm, np.ones_like(norm[..., :1])], axis=-1).reshape(-1, 1, 3)
            out, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), self.intrinsic,
                                               opencv_distortion(self.camera))
            return out.reshape(pixels.shape)
        else:
            dist_norm = distort_normalized(self.camera, norm)
        homog = np.concatenate([dist_norm, np.ones_like(dist_norm[..., :1])], axis=-1)
        return (homog @ self.intrinsic.T)[..., :2]

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """The undistorted image (bilinear; pixels from outside the source are black)."""
        if self.kind == "pinhole":
            return image
        h, w = image.shape[:2]
        if (w, h) != self.size:
            raise InputError(f"image is {w}x{h} but its COLMAP camera {self.camera.camera_id} is "
                             f"{self.size[0]}x{self.size[1]}")
        map_x, map_y = self.maps()
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


# --- depth ranges and view selection ----------------------------------------------------------
def observed_points(model: ColmapModel, image: ColmapImage, index: dict[int, int] | None = None) -> np.ndarray:
    """Rows into ``model.points`` of the 3D points ``image`` observes (each once)."""
    index = model.point_index() if index is None else index
    rows = {index[pid] for pid in image.point3d_ids.tolist() if pid != INVALID_POINT3D and pid in index}
    return np.array(sorted(rows), dtype=np.int64)


def depth_range(depths: np.ndarray, margin: float = 0.25, low: float = 1.0, high: float = 99.0
                ) -> tuple[float, float] | None:
    """``(depth_min, depth_max)`` from the ``low``/``high`` percentiles of positive depths,
    widened to ``p_low * (1 - margin)`` and ``p_high * (1 + margin)``; ``None`` without depths."""
    depths = np.asarray(depths, dtype=np.float64)
    depths = depths[np.isfinite(depths) & (depths > 0)]
    if depths.size == 0:
        return None
    near, far = np.percentile(depths, [low, high])
    near, far = near * (1 - margin), far * (1 + margin)
    if far <= near:
        far = near * (1 + 2 * max(margin, 0.01))
    return float(near), float(far)


def view_selection_scores(model: ColmapModel, image_ids: list[int], theta0: float = THETA0_DEG,
                          sigma1: float = SIGMA1_DEG, sigma2: float = SIGMA2_DEG) -> np.ndarray:
    """``(N, N)`` symmetric scores: for each pair of images, the sum over their shared 3D points
    of ``exp(-(theta - theta0)^2 / (2 sigma^2))``, ``theta`` the triangulation angle in degrees,
    ``sigma = sigma1`` for ``theta <= theta0`` else ``sigma2`` (MVSNet's colmap2mvsnet)."""
    index = model.point_index()
    xyz = model.points.xyz
    rows = [observed_points(model, model.images[i], index) for i in image_ids]
    centers = [model.images[i].center for i in image_ids]
    count = len(image_ids)
    scores = np.zeros((count, count))
    for a in range(count):
        for b in range(a + 1, count):
            shared = np.intersect1d(rows[a], rows[b], assume_unique=True)
            if shared.size == 0:
                continue
            scores[a, b] = scores[b, a] = triangulation_score(centers[a] - xyz[shared], centers[b] - xyz[shared],
                                                              theta0, sigma1, sigma2)
    return scores


def triangulation_score(ray_a: np.ndarray, ray_b: np.ndarray, theta0: float = THETA0_DEG,
                        sigma1: float = SIGMA1_DEG, sigma2: float = SIGMA2_DEG) -> float:
    """MVSNet's view-selection score of shared points seen along rays ``(P, 3)`` from two cameras:
    the sum of ``exp(-(theta - theta0)^2 / (2 sigma^2))`` over the points' triangulation angles
    (degrees), ``sigma1`` below ``theta0`` and ``sigma2`` above; zero-length rays are left out."""
    norms = np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1)
    ok = norms > 0
    cos = np.clip(np.sum(ray_a * ray_b, axis=1)[ok] / norms[ok], -1.0, 1.0)
    theta = np.degrees(np.arccos(cos))
    sigma = np.where(theta <= theta0, sigma1, sigma2)
    return float(np.sum(np.exp(-((theta - theta0) ** 2) / (2 * sigma ** 2))))


# --- planning and writing the conversion ----------------------------------------------------------
@dataclass
class PlannedView:
    """One view of the converted scene."""

    view_id: int
    image: ColmapImage
    camera: ColmapCamera
    num_points: int
    depth_range: tuple[float, float] | None
    sources: list[tuple[int, float]]  # every view sharing points, best first (view id, score)
    problems: list[str] = field(default_factory=list)


def plan_views(model: ColmapModel, margin: float = 0.25) -> list[PlannedView]:
    """Views of the converted scene, in image-name order: depth range and ranked sources of each."""
    ordered = sorted(model.images.values(), key=lambda im: (im.name, im.image_id))
    ids = [im.image_id for im in ordered]
    index = model.point_index()
    scores = view_selection_scores(model, ids)
    views = []
    for view_id, image in enumerate(ordered):
        rows = observed_points(model, image, index)
        depths = (model.points.xyz[rows] @ image.rotation.T + image.tvec)[:, 2] if rows.size else np.zeros(0)
        rng = depth_range(depths, margin)
        problems = []
        if rows.size == 0:
            problems.append("observes no 3D points (no depth range)")
        elif rng is None:
            problems.append("all its 3D points are behind the camera")
        order = [j for j in np.argsort(-scores[view_id], kind="stable") if j != view_id and scores[view_id, j] > 0]
        sources = [(int(j), float(scores[view_id, j])) for j in order]
        camera = model.cameras[image.camera_id]
        if camera.model not in UNDISTORTABLE_MODELS:
            problems.append(f"camera model {camera.model} cannot be undistorted here")
        views.append(PlannedView(view_id, image, camera, int(rows.size), rng, sources, problems))
    return views


def find_images_dir(project: Path, model_dir: Path) -> Path:
    """The images folder of a COLMAP project: ``images/`` beside ``sparse/`` (or above the model)."""
    for folder in (project, *model_dir.parents):
        if (folder / "images").is_dir():
            return folder / "images"
    return project / "images"


def convert_colmap(project_dir: str | os.PathLike, out_dir: str | os.PathLike, images_dir: str | os.PathLike | None = None,
                   max_sources: int = 10, depth_num: int = 192, margin: float = 0.25, alpha: float = 0.0,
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
    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.formats.camfile import write_cam
    from m3vsnet.runtime.formats.images import read_image, stored_size, write_image
    from m3vsnet.runtime.formats.pairfile import write_pairs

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
    views = plan_views(model, margin)
    kept = [v for v in views if not v.problems]
    for view in views:
        if view.problems:
            log.warning("%s: skipped (%s)", view.image.name, "; ".join(view.problems))
    if not kept:
        raise InputError("no view of the COLMAP model can be converted", model.path)
    new_ids = {v.view_id: i for i, v in enumerate(kept)}
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not into_existing)):
        raise InputError("output folder is not empty (give a new or empty folder)" if out.is_dir()
                         else "is a file, not a folder", out)
    for view in kept:  # everything checked before anything is written
        image_path = images_root / view.image.name
        if not image_path.is_file():
            raise InputError("image file named by the COLMAP model is missing", image_path)
        height, width = stored_size(image_path)
        if (width, height) != (view.camera.width, view.camera.height):
            raise InputError(f"the image is {width}x{height} but its COLMAP camera {view.camera.camera_id} is "
                             f"{view.camera.width}x{view.camera.height}", image_path)
    # Built beside the target and renamed at the end: an interrupted conversion leaves no half scene.
    final = out
    if not into_existing:
        out = out.parent / f".{out.name}.partial"
        if out.exists():
            import shutil

            shutil.rmtree(out)
    undistortions: dict[int, Undistortion] = {}
    pairs = {}
    iterator = kept
    if progress:
        from tqdm import tqdm
        iterator = tqdm(kept, desc="convert", unit="view", leave=False)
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
                      "".join(f"{new_ids[v.view_id]:08d} {v.image.name}\n" for v in kept))
    if not into_existing:
        if final.is_dir():
            final.rmdir()  # empty (checked above)
        os.replace(out, final)
    return final
