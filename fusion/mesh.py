"""Surfaces from fused clouds: screened Poisson reconstruction (open3d), trimming, decimation, and
mesh files (trimesh: PLY, OBJ, GLB with vertex colours).

The steps of :func:`mesh_cloud`:

1. A cloud above ``max_points`` is voxel-thinned first (Poisson's memory grows with the points
   and the octree), with a log line that says so.
2. Normals are oriented toward the cameras that saw each point (:func:`orient_normals`): fusion's
   normals already face the view each point came from; voting over every view whose depth map
   sees the point repairs normals turned by voxel averaging, and orients normals open3d estimated
   for a cloud fused without them.
3. Screened Poisson reconstruction at octree ``depth`` (open3d, Kazhdan and Hoppe 2013); colours
   are carried by open3d's interpolation of the points' colours.
4. Trimming of surface that no point supports: vertices farther than ``max_gap`` times the
   cloud's sampling radius (:func:`point_spacing`, of the cloud before any thinning) from every
   point, and optionally those whose Poisson density (how many points contributed) is in the
   lowest ``trim`` quantile, are removed with their triangles.  (A quantile always removes that
   share, so it would cut holes into a fully supported closed surface; it is off by default.)
5. Optional quadric decimation to at most ``decimate`` triangles.

open3d and trimesh live in the ``[mesh]`` extra; without it the functions here raise one
:class:`InputError` line that says what to install.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from m3vsnet.fusion.cloud import voxel_thin
from m3vsnet.fusion.loading import load_run
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.ply import PointCloud
from m3vsnet.runtime.geometry.cameras import Camera

log = logging.getLogger("m3vsnet")

MESH_HINT = "meshing needs open3d and trimesh: pip install 'm3vsnet[mesh]'"
#: Mesh file formats written (by extension).
MESH_FORMATS = {".ply": "ply", ".obj": "obj", ".glb": "glb"}
#: Extensions read as meshes (anything trimesh loads that has faces).
MESH_READ_FORMATS = {".ply", ".obj", ".glb", ".gltf", ".off", ".stl"}
#: Relative depth difference within which a view's depth map counts as seeing a point.
VISIBILITY_TOLERANCE = 0.02


def require_mesh_libs():
    """``(open3d, trimesh)``, or :class:`InputError` naming the extra to install."""
    try:
        import open3d
        import trimesh
    except (ImportError, OSError) as exc:  # OSError: open3d present but a shared library (libusb) is not
        raise InputError(f"{MESH_HINT} ({exc.__class__.__name__}: {exc})") from None
    return open3d, trimesh


@dataclass
class MeshOptions:
    """Settings of :func:`mesh_cloud`."""

    depth: int = 9                    #: Poisson octree depth (the surface's resolution: 2^depth cells across)
    trim: float = 0.0                 #: also drop vertices in this lowest quantile of Poisson density (0 = off)
    max_gap: float = 4.0              #: drop vertices farther than this many sampling radii (point_spacing) from any point (0 = off)
    decimate: int | None = None       #: at most this many triangles (quadric decimation)
    max_points: int = 3_000_000       #: voxel-thin the cloud to below this many points first
    #: Poisson threads (0 = all cores).  One by default: open3d's multi-threaded Poisson (its PoissonRecon)
    #: crashes the process now and then with a segmentation fault, a known race (seen here once in a test
    #: run of 700 tests); one thread has not.
    threads: int = 1

    def validate(self) -> "MeshOptions":
        """Raise :class:`InputError` for settings that make no sense; return self."""
        if not 4 <= self.depth <= 14:
            raise InputError(f"--mesh-depth must be 4..14 (the octree depth), not {self.depth}")
        if not 0 <= self.trim < 1:
            raise InputError(f"--trim must be a quantile in [0, 1), not {self.trim:g}")
        if self.max_gap < 0:
            raise InputError(f"--max-gap must not be negative, not {self.max_gap:g}")
        if self.decimate is not None and self.decimate < 4:
            raise InputError(f"--decimate must be at least 4 triangles, not {self.decimate}")
        if self.max_points < 1000:
            raise InputError(f"--max-points must be at least 1000, not {self.max_points}")
        return self


@dataclass
class Mesh:
    """A triangle mesh: vertices ``(V, 3)`` float32, faces ``(F, 3)`` int32, optional colours ``(V, 3)`` uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(np.asarray(self.vertices, dtype=np.float32).reshape(-1, 3))
        self.faces = np.ascontiguousarray(np.asarray(self.faces, dtype=np.int32).reshape(-1, 3))
        if self.colors is not None:
            self.colors = np.ascontiguousarray(np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3))

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (vertices kept as they are)."""
        _, trimesh = require_mesh_libs()
        colors = None
        if self.colors is not None:
            colors = np.concatenate([self.colors, np.full((len(self.colors), 1), 255, np.uint8)], axis=1)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=colors, process=False)


# --- normals ------------------------------------------------------------------------------------
def point_spacing(points: np.ndarray, neighbors: int = 8, sample: int = 20000, seed: int = 0) -> float:
    """The cloud's sampling radius: the median distance of (a sample of) the points to their
    ``neighbors``-th nearest neighbour.  (The nearest neighbour alone understates it where several
    views' points interleave.)"""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    queries = points[rng.choice(len(points), sample, replace=False)] if len(points) > sample else points
    k = min(neighbors, len(points) - 1)
    distances = cKDTree(points).query(queries, k=k + 1)[0][:, k]
    return float(np.median(distances))


def visibility_votes(points: np.ndarray, normals: np.ndarray, views: list[tuple[Camera, np.ndarray]],
                     tolerance: float = VISIBILITY_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """For each point, the sum over the views that see it of ``sign(n . (camera centre - point))``,
    and how many views see it.

    A view sees a point when the point projects inside its depth map in front of the camera and
    the depth map there is within ``tolerance`` (relative) of the point's depth.
    """
    votes = np.zeros(len(points), np.int32)
    seen = np.zeros(len(points), np.int32)
    for cam, depth in views:
        height, width = depth.shape
        pixels, z = cam.project(points)
        with np.errstate(invalid="ignore"):
            cols, rows = np.rint(pixels[:, 0]), np.rint(pixels[:, 1])
            inside = (z > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
        index = np.flatnonzero(inside)
        map_depth = depth[rows[index].astype(np.int64), cols[index].astype(np.int64)]
        visible = index[np.abs(map_depth - z[index]) <= tolerance * z[index]]
        facing = np.einsum("ij,ij->i", normals[visible], cam.center[None, :] - points[visible]) > 0
        votes[visible] += np.where(facing, 1, -1).astype(np.int32)
        seen[visible] += 1
    return votes, seen


def orient_normals(points: np.ndarray, normals: np.ndarray, views: list[tuple[Camera, np.ndarray]],
                   fallback_centers: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Normals turned toward the cameras that saw each point (majority of :func:`visibility_votes`).

    A point no view sees keeps its normal, or, with ``fallback_centers`` given (normals with no
    orientation of their own), is turned toward the nearest of those camera centres.
    Returns the normals and counts of what was done.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.array(normals, dtype=np.float32)
    votes, seen = visibility_votes(points, normals, views) if views else (np.zeros(len(points), np.int32),) * 2
    flip = votes < 0
    unseen = seen == 0
    if fallback_centers is not None and unseen.any():
        from scipy.spatial import cKDTree

        centers = np.asarray(fallback_centers, dtype=np.float64).reshape(-1, 3)
        nearest = centers[cKDTree(centers).query(points[unseen], k=1)[1]]
        flip[unseen] = np.einsum("ij,ij->i", normals[unseen], nearest - points[unseen]) < 0
    normals[flip] *= -1
    return normals, {"normals_flipped": int(flip.sum()), "points_seen_by_no_view": int(unseen.sum())}


# --- meshing ------------------------------------------------------------------------------------
def thin_to_limit(cloud: PointCloud, max_points: int) -> tuple[PointCloud, float | None]:
    """``cloud`` itself when it has at most ``max_points`` points, else voxel-thinned below the limit
    (the voxel grown from the spacing-based guess until it fits); returns the voxel size used."""
    if len(cloud) <= max_points:
        return cloud, None
    # Points on a surface scale with the inverse square of the voxel.
    voxel = max(point_spacing(cloud.points, neighbors=1), 1e-9) * float(np.sqrt(len(cloud) / max_points))
    while True:
        thinned = voxel_thin(PointCloud(cloud.points, cloud.normals, cloud.colors), voxel)
        if len(thinned) <= max_points:
            return thinned, voxel
        voxel *= 1.1


#: A cloud whose second principal spread is at most this share of its first is a line, not a surface.
FLAT_RATIO = 1e-3


def cloud_extent(points: np.ndarray) -> np.ndarray:
    """The standard deviations of ``points`` along their three principal axes, largest first."""
    centred = np.asarray(points, np.float64) - np.mean(points, axis=0)
    return np.linalg.svd(centred, compute_uv=False) / np.sqrt(max(len(points), 1))


def mesh_cloud(cloud: PointCloud, options: MeshOptions | None = None,
               views: list[tuple[Camera, np.ndarray]] | None = None) -> Mesh:
    """Screened Poisson surface of a cloud, trimmed and optionally decimated (module docstring).

    ``views`` (camera, depth map) orient the normals toward the cameras that saw each point;
    without them the cloud's normals are used as they are (and must exist).
    """
    o3d, _ = require_mesh_libs()
    options = (options or MeshOptions()).validate()
    started = time.perf_counter()
    stats: dict = {"input_points": len(cloud)}
    if len(cloud) < 100:
        raise InputError(f"the cloud has {len(cloud)} points; a surface needs at least 100")
    extent = cloud_extent(cloud.points)
    if extent[1] <= FLAT_RATIO * extent[0]:
        raise InputError(f"the cloud's {len(cloud)} points lie on a line (spread {extent[0]:.4g} along it, "
                         f"{extent[1]:.2g} across): there is no surface to mesh")
    support = cloud.points  # trimming measures support against every point, thinned or not
    support_spacing = point_spacing(support)
    cloud, voxel = thin_to_limit(cloud, options.max_points)
    if voxel is not None:
        log.warning("the cloud has %d points, above the meshing limit of %d: voxel-thinned to %.4g (scene units), "
                    "%d points", stats["input_points"], options.max_points, voxel, len(cloud))
        stats["thinned_voxel"] = voxel
    stats["points"] = len(cloud)
    spacing = point_spacing(cloud.points)
    stats["point_spacing"] = support_spacing
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    normals = cloud.normals
    estimated = normals is None
    if estimated:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * max(spacing, 1e-9), max_nn=30))
        normals = np.asarray(pcd.normals, dtype=np.float32)
        stats["normals"] = "estimated (open3d)"
        if not views:
            raise InputError("the cloud has no normals and no cameras to orient estimated ones toward")
    else:
        stats["normals"] = "from fusion"
    if views:
        centers = np.array([cam.center for cam, _ in views]) if estimated else None
        normals, orientation = orient_normals(cloud.points, normals, views, centers)
        stats.update(orientation)
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    if cloud.colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255.0)

    t0 = time.perf_counter()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        surface, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=options.depth, n_threads=options.threads or -1)
    stats["poisson_seconds"] = round(time.perf_counter() - t0, 3)
    densities = np.asarray(densities)
    stats["poisson_vertices"], stats["poisson_triangles"] = len(surface.vertices), len(surface.triangles)

    remove = np.zeros(len(densities), dtype=bool)
    if options.trim > 0 and len(densities):
        remove |= densities < np.quantile(densities, options.trim)
    if options.max_gap > 0 and support_spacing > 0:
        from scipy.spatial import cKDTree

        gap = cKDTree(support).query(np.asarray(surface.vertices), k=1)[0]
        remove |= gap > options.max_gap * support_spacing
    surface.remove_vertices_by_mask(remove)
    surface.remove_unreferenced_vertices()
    stats["trimmed_vertices"] = int(remove.sum())
    if options.decimate and len(surface.triangles) > options.decimate:
        surface = surface.simplify_quadric_decimation(target_number_of_triangles=int(options.decimate))
        surface.remove_unreferenced_vertices()
        stats["decimated_to"] = int(options.decimate)
    vertices = np.asarray(surface.vertices)
    faces = np.asarray(surface.triangles)
    if len(faces) == 0:
        raise InputError("the surface is empty after trimming; lower --trim or raise --max-gap")
    colors = None
    if surface.has_vertex_colors():
        colors = np.clip(np.rint(np.asarray(surface.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    stats.update(vertices=len(vertices), triangles=len(faces), seconds=round(time.perf_counter() - started, 3),
                 options=asdict(options))
    return Mesh(vertices, faces, colors, stats)


# --- files --------------------------------------------------------------------------------------
def write_mesh(path: str | os.PathLike, mesh: Mesh) -> None:
    """Write a mesh as PLY (binary), OBJ or GLB, by extension, with vertex colours; atomically."""
    from m3vsnet.runtime.formats.atomic import atomic_path

    path = Path(path)
    file_type = MESH_FORMATS.get(path.suffix.lower())
    if file_type is None:
        raise InputError(f"unknown mesh format {path.suffix!r}; use one of {', '.join(MESH_FORMATS)}", path)
    exported = mesh.to_trimesh()
    with atomic_path(path) as tmp:
        if file_type == "obj":  # OBJ carries vertex colours as extra 'v' columns
            exported.export(tmp, file_type="obj", include_color=True, include_texture=False, write_texture=False)
        else:
            exported.export(tmp, file_type=file_type)


def read_mesh(path: str | os.PathLike) -> Mesh:
    """A triangle mesh from any file trimesh reads (scenes are merged); :class:`InputError` if it has no faces."""
    _, trimesh = require_mesh_libs()
    path = Path(path)
    if not path.is_file():
        raise InputError("mesh file is missing", path)
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises assorted types on corrupt files
        raise InputError(f"mesh file is unreadable ({exc.__class__.__name__}: {exc})", path) from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))))
    if len(faces) == 0:
        raise InputError("the file holds no triangles (a point cloud, not a mesh)", path)
    colors = None
    visual = getattr(loaded, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3]
    return Mesh(np.asarray(loaded.vertices), faces, colors)


def is_mesh_file(path: str | os.PathLike) -> bool:
    """Whether a file holds triangles: a PLY with a non-empty ``face`` element, or a mesh format."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix != ".ply":
        return suffix in MESH_READ_FORMATS
    try:
        with open(path, "rb") as handle:
            header = handle.read(4096).split(b"end_header")[0]
    except OSError:
        return False
    for line in header.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
            return parts[2] != b"0"
    return False


def sample_surface(mesh: Mesh, spacing: float, max_points: int = 5_000_000, seed: int = 0) -> np.ndarray:
    """Points ``(N, 3)`` uniformly distributed on the surface, about one per ``spacing^2`` of area."""
    _, trimesh = require_mesh_libs()
    surface = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    count = int(np.clip(np.ceil(surface.area / max(spacing, 1e-12) ** 2), 1, max_points))
    points, _ = trimesh.sample.sample_surface(surface, count, seed=seed)
    return np.asarray(points, dtype=np.float64)


# --- a run folder -------------------------------------------------------------------------------
def run_views(run_dir: str | Path) -> list[tuple[Camera, np.ndarray]]:
    """(camera, depth map) of every usable view of a reconstruction folder (none when it has no depth maps)."""
    run_dir = Path(run_dir)
    if not (run_dir / "depth").is_dir():
        return []
    views, _ = load_run(run_dir, FusionOptions(photometric=0.0, skip_bad_views=True))
    return [(view.camera, view.depth) for view in views.values()]


def mesh_run(run_dir: str | Path, options: MeshOptions | None = None, cloud_path: str | Path | None = None,
             out: str | Path | None = None, preview: bool = True) -> tuple[Mesh, Path]:
    """Mesh a reconstruction folder's fused cloud (default ``RUN/points.ply``) into ``out`` (default
    ``RUN/mesh.ply``), with a shaded rendering ``RUN/preview/mesh.png`` seen from the first view."""
    from m3vsnet.runtime.formats.ply import read_ply

    require_mesh_libs()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("run folder does not exist", run_dir)
    cloud_path = Path(cloud_path) if cloud_path is not None else run_dir / "points.ply"
    if not cloud_path.is_file():
        raise InputError("no fused cloud; run m3vsnet fuse first", cloud_path)
    out = Path(out) if out is not None else run_dir / "mesh.ply"
    if out.suffix.lower() not in MESH_FORMATS:
        raise InputError(f"unknown mesh format {out.suffix!r}; use one of {', '.join(MESH_FORMATS)}", out)
    cloud = read_ply(cloud_path)
    views = run_views(run_dir)
    mesh = mesh_cloud(cloud, options, views)
    write_mesh(out, mesh)
    mesh.stats["path"] = str(out)
    if preview and views:
        from m3vsnet.fusion.render import write_mesh_render
        from m3vsnet.runtime.geometry.cameras import scale_camera

        cam, depth = views[0]
        height, width = depth.shape
        preview_path = run_dir / "preview" / "mesh.png"
        write_mesh_render(preview_path, mesh, scale_camera(cam, 2.0), (2 * width, 2 * height))
        mesh.stats["preview"] = str(preview_path)
    return mesh, out
