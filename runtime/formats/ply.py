"""Point clouds (and triangle meshes, read) in PLY files: binary little-endian, ``x y z nx ny nz red green blue``.

That layout (float32 positions and normals, uchar colours named ``red green blue``) is what
open3d, trimesh, MeshLab and CloudCompare all read.  Writes are atomic (temporary file, then
rename).  Reading accepts any PLY with a ``vertex`` element that has ``x y z`` (ASCII or
binary, either byte order); normals and colours are read when present.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from plyfile import PlyData, PlyElement

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_path


@dataclass
class PointCloud:
    """Points ``(N, 3)`` float32 with optional normals ``(N, 3)`` float32 and colours ``(N, 3)`` uint8 RGB."""

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(np.asarray(self.points, dtype=np.float32).reshape(-1, 3))
        count = len(self.points)
        if self.normals is not None:
            self.normals = np.ascontiguousarray(np.asarray(self.normals, dtype=np.float32).reshape(-1, 3))
            if len(self.normals) != count:
                raise ValueError(f"{len(self.normals)} normals for {count} points")
        if self.colors is not None:
            colors = np.asarray(self.colors)
            if colors.dtype != np.uint8:
                colors = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
            self.colors = np.ascontiguousarray(colors.reshape(-1, 3))
            if len(self.colors) != count:
                raise ValueError(f"{len(self.colors)} colours for {count} points")

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, keep: np.ndarray) -> "PointCloud":
        """The points selected by a boolean mask or an index array."""
        return PointCloud(self.points[keep],
                          None if self.normals is None else self.normals[keep],
                          None if self.colors is None else self.colors[keep])


_VERTEX_FIELDS = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
_NORMAL_FIELDS = [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
_COLOR_FIELDS = [("red", "u1"), ("green", "u1"), ("blue", "u1")]


#: Points per block of records when writing (about 1.7 MB with normals and colours: stays in cache).
_WRITE_BLOCK = 1 << 16


def _vertex_dtype(cloud: PointCloud) -> np.dtype:
    fields = list(_VERTEX_FIELDS)
    if cloud.normals is not None:
        fields += _NORMAL_FIELDS
    if cloud.colors is not None:
        fields += _COLOR_FIELDS
    return np.dtype(fields)


def _fill_records(vertex: np.ndarray, cloud: PointCloud, start: int) -> None:
    """Fill the packed records ``vertex`` with the cloud's points ``start:start + len(vertex)``: the
    fields' bytes interleaved by one ``cv2.merge`` of their byte views (positions, normals, colours as
    12-, 12- and 3-channel uint8 columns) into the records' bytes."""
    stop = start + len(vertex)
    if stop == start:
        return
    columns = [cloud.points[start:stop].astype("<f4", copy=False)]
    if cloud.normals is not None:
        columns.append(cloud.normals[start:stop].astype("<f4", copy=False))
    if cloud.colors is not None:
        columns.append(cloud.colors[start:stop])
    columns = [np.ascontiguousarray(column).view(np.uint8).reshape(stop - start, 1, -1) for column in columns]
    raw = vertex.view(np.uint8).reshape(stop - start, 1, vertex.dtype.itemsize)
    if len(columns) == 1:
        raw[...] = columns[0]
    else:
        merged = cv2.merge(columns, dst=raw)
        if merged is not raw and not np.shares_memory(merged, raw):  # OpenCV made a new array: copy it over
            raw[...] = merged


def cloud_to_vertex_array(cloud: PointCloud) -> np.ndarray:
    """The PLY ``vertex`` records of a cloud as one structured array (no per-point loop)."""
    vertex = np.empty(len(cloud), dtype=_vertex_dtype(cloud))
    _fill_records(vertex, cloud, 0)
    return vertex


def write_ply(path: str | os.PathLike, cloud: PointCloud, comments: list[str] | None = None) -> None:
    """Write a cloud as a binary little-endian PLY file, atomically.

    plyfile writes the header; the records follow in blocks of :data:`_WRITE_BLOCK` points from one
    reused buffer (the same bytes as plyfile's own writer, without a second copy of the whole cloud).
    """
    dtype = _vertex_dtype(cloud)
    described = PlyElement.describe(np.empty(0, dtype), "vertex")
    element = PlyElement("vertex", described.properties, len(cloud))
    header = PlyData([element], text=False, byte_order="<", comments=list(comments or [])).header
    block = np.empty(min(len(cloud), _WRITE_BLOCK), dtype)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(header.encode("ascii") + b"\n")
            for start in range(0, len(cloud), _WRITE_BLOCK):
                records = block[:min(_WRITE_BLOCK, len(cloud) - start)]
                _fill_records(records, cloud, start)
                handle.write(records.data)


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read the ``vertex`` element of a PLY file (points, and normals/colours when present)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("PLY file is missing", path)
    try:
        with open(path, "rb") as handle:
            data = PlyData.read(handle)
        vertex = data["vertex"].data
    except KeyError:
        raise InputError("PLY file has no 'vertex' element", path) from None
    except Exception as exc:  # plyfile raises assorted types on corrupt headers and short bodies
        raise InputError(f"PLY file is unreadable or truncated ({exc.__class__.__name__}: {exc})", path) from None
    names = set(vertex.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise InputError("PLY vertices have no x y z properties", path)
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=-1).astype(np.float32)
    normals = colors = None
    if {"nx", "ny", "nz"} <= names:
        normals = np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], axis=-1).astype(np.float32)
    for red, green, blue in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green",
                                                                        "diffuse_blue")):
        if {red, green, blue} <= names:
            colors = np.stack([vertex[red], vertex[green], vertex[blue]], axis=-1)
            if colors.dtype.kind == "f":  # some writers store colours as floats in 0..1
                colors = colors * 255.0 if colors.max(initial=0) <= 1.0 else colors
            break
    if not np.all(np.isfinite(points)):
        raise InputError("PLY file has non-finite point coordinates", path)
    return PointCloud(points, normals, colors)


def read_ply_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The vertices ``(V, 3)``, triangles ``(F, 3)`` and vertex colours (``(V, 3)`` or None) of a PLY
    mesh, read with plyfile (the base install); plyfile's own errors when the file is no such mesh."""
    data = PlyData.read(str(path))
    vertex = data["vertex"].data
    faces = np.stack(data["face"].data["vertex_indices"]) if len(data["face"].data) else np.zeros((0, 3))
    names = vertex.dtype.names or ()
    colors = (np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1)
              if {"red", "green", "blue"} <= set(names) else None)
    return np.stack([vertex["x"], vertex["y"], vertex["z"]], -1), faces, colors
