"""COLMAP sparse models: reading them (text and binary), writing them (binary) and finding them in a project.

A COLMAP project is a folder with ``images/`` and a sparse model in ``sparse/0/`` or ``sparse/``
(``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``; binary is preferred when both
exist, as COLMAP does).  The readers here are small and self-contained (numpy + struct), so the
runtime needs no pycolmap; the tests check them against pycolmap's own reader.

COLMAP's poses are world-to-camera (``x_cam = R(q) x_world + t``) and its pixel convention puts
the centre of the top-left pixel at ``(0.5, 0.5)``.  Undistortion, view selection and the
conversion to MVSNet layout are :mod:`m3vsnet.runtime.sources.undistort`,
:mod:`m3vsnet.runtime.sources.views` and :mod:`m3vsnet.runtime.sources.convert`.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_bytes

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


# --- binary writers ----------------------------------------------------------------------------
def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion ``(w, x, y, z)`` of a rotation matrix, with ``w >= 0`` (COLMAP's convention)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    quaternion = np.array([w, x, y, z])
    return -quaternion if w < 0 else quaternion


def encode_cameras_binary(cameras: dict[int, ColmapCamera]) -> bytes:
    """``cameras.bin`` bytes (the layout :func:`parse_cameras_binary` reads)."""
    parts = [struct.pack("<Q", len(cameras))]
    for camera_id in sorted(cameras):
        camera = cameras[camera_id]
        params = np.asarray(camera.params, dtype="<f8")
        if params.size != MODEL_PARAM_COUNTS[camera.model]:
            raise ValueError(f"a {camera.model} camera has {MODEL_PARAM_COUNTS[camera.model]} parameters")
        parts.append(struct.pack("<iiQQ", camera_id, MODEL_IDS[camera.model], camera.width, camera.height))
        parts.append(params.tobytes())
    return b"".join(parts)


def encode_images_binary(images: dict[int, ColmapImage]) -> bytes:
    """``images.bin`` bytes, images in id order (the layout :func:`parse_images_binary` reads)."""
    observation = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    parts = [struct.pack("<Q", len(images))]
    for image_id in sorted(images):
        image = images[image_id]
        parts.append(struct.pack("<I7dI", image_id, *np.asarray(image.qvec, float), *np.asarray(image.tvec, float),
                                 image.camera_id))
        parts.append(image.name.encode("utf-8", errors="surrogateescape") + b"\x00")
        records = np.empty(len(image.xys), observation)
        records["x"], records["y"] = image.xys[:, 0], image.xys[:, 1]
        records["id"] = image.point3d_ids
        parts.append(struct.pack("<Q", len(records)) + records.tobytes())
    return b"".join(parts)


def encode_points3d_binary(points: ColmapPoints) -> bytes:
    """``points3D.bin`` bytes (the layout :func:`parse_points3d_binary` reads)."""
    parts = [struct.pack("<Q", len(points))]
    for row in range(len(points)):
        track = np.asarray(points.tracks[row], dtype="<u4").reshape(-1, 2)
        parts.append(struct.pack("<Q3d3BdQ", int(points.ids[row]), *points.xyz[row], *(int(c) for c in points.rgb[row]),
                                 float(points.error[row]), len(track)))
        parts.append(track.tobytes())
    return b"".join(parts)


def write_model(folder: str | os.PathLike, cameras: dict[int, ColmapCamera], images: dict[int, ColmapImage],
                points: ColmapPoints) -> Path:
    """Write a sparse model as ``cameras.bin``, ``images.bin`` and ``points3D.bin`` into ``folder``, atomically
    file by file; returns the folder.  :func:`read_model` (and COLMAP) read it back."""
    folder = Path(folder)
    for image in images.values():
        if image.camera_id not in cameras:
            raise ValueError(f"image {image.image_id} uses camera {image.camera_id}, which is not in the model")
    atomic_write_bytes(folder / "cameras.bin", encode_cameras_binary(cameras))
    atomic_write_bytes(folder / "images.bin", encode_images_binary(images))
    atomic_write_bytes(folder / "points3D.bin", encode_points3d_binary(points))
    return folder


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


def find_images_dir(project: Path, model_dir: Path) -> Path:
    """The images folder of a COLMAP project: ``images/`` beside ``sparse/`` (or above the model)."""
    for folder in (project, *model_dir.parents):
        if (folder / "images").is_dir():
            return folder / "images"
    return project / "images"
