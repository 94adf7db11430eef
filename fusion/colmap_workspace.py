"""A COLMAP dense workspace from a reconstruction's run folder, for COLMAP's and OpenMVS's next steps.

What ``m3vsnet export-colmap RUN OUT`` and ``m3vsnet reconstruct --colmap`` write (the layout of
``colmap image_undistorter`` followed by ``colmap patch_match_stereo``)::

    OUT/images/NAME                          the run's images, as the network saw them
    OUT/sparse/cameras.bin, images.bin, points3D.bin   one PINHOLE camera per image; points: the fused cloud thinned
    OUT/stereo/depth_maps/NAME.geometric.bin  the fused depth of each view at the image's size (COLMAP array)
    OUT/stereo/normal_maps/NAME.geometric.bin its normals, camera frame, toward the camera
    OUT/stereo/patch-match.cfg, fusion.cfg   each image's sources (pair.txt); the images to fuse
    OUT/fused.ply, fused.ply.vis             this project's fused cloud and, per point, the images that fused it
    OUT/m3vsnet-workspace.json               what the workspace was made from (the folder's marker)

**Cameras and pixels.** A camera is the run's depth-map camera scaled to its image (K times the size
ratio, as fusion samples colours) and written in COLMAP's convention: principal point plus half a pixel
(COLMAP puts the centre of the top-left pixel at ``(0.5, 0.5)``, this project at ``(0, 0)``).  COLMAP's
dense code lifts depth-map pixel ``(col, row)`` along ``K^-1 (col, row, 1)`` with that K, so the depth
written at ``(col, row)`` is the run's depth sampled at the project's image coordinate
``(col - 0.5, row - 0.5)``.

**Depth maps at the image's size.** The network's depth maps are at 1/4 of its input.  They are
upsampled here rather than the cameras scaled down, so that the images stay those the network saw at
the size the cameras say (what texturing wants).  Either way the depth must be resampled: a map smaller
than its image is read by COLMAP's fusion with K scaled about the image's corner, 1/8 of a map pixel
(half an image pixel) off the MVSNet convention of the run's maps.  The upsampling interpolates inverse depth
(exact for planes) where the four neighbours are one surface (relative step under
:data:`~m3vsnet.fusion.fuse.NORMAL_DEPTH_STEP`) and takes the nearest pixel elsewhere.  The depth is that
of the points this project's fusion kept (photometric and geometric filters, fused depth): the
counterpart of COLMAP's filtered ``geometric`` maps.  Fusing them with ``colmap stereo_fusion
--input_type geometric`` needs the sparse points' tracks, which say which images overlap.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from m3vsnet.fusion.cloud import FusedCloud
from m3vsnet.fusion.fuse import empty_cloud_reason, fit_geo_views, fuse_views, fusion_sources
from m3vsnet.fusion.geometry import NORMAL_DEPTH_STEP
from m3vsnet.fusion.loading import DepthView, load_run
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_path, atomic_write_text
from m3vsnet.runtime.formats.colmap_dense import write_array, write_visibility
from m3vsnet.runtime.formats.images import stored_size
from m3vsnet.runtime.formats.pairfile import select_sources
from m3vsnet.runtime.formats.ply import write_ply
from m3vsnet.runtime.geometry.cameras import Camera, scale_camera
from m3vsnet.runtime.layouts.colmap import (ColmapCamera, ColmapImage, ColmapPoints, rotation_to_quaternion,
                                            write_model)

log = logging.getLogger("m3vsnet")

#: The marker file of a workspace this project wrote, and its kind.
WORKSPACE_MARKER = "m3vsnet-workspace.json"
WORKSPACE_KIND = "m3vsnet colmap workspace"
#: Sparse points written by default (the fused cloud thinned to at most this many).
DEFAULT_SPARSE_POINTS = 20000
#: The name's start of the hidden folder a workspace is built in before it is moved into place.
PARTIAL_PREFIX = ".m3vsnet-partial-"


def check_workspace_folder(out: Path, run_dir: Path) -> None:
    """:class:`InputError` unless ``out`` may receive a workspace: absent, empty, or a workspace written before."""
    if out.resolve() == run_dir.resolve():
        raise InputError("the workspace cannot be the run folder itself; give e.g. RUN/colmap", out)
    if out.exists() and not out.is_dir():
        raise InputError("is a file; the workspace is a folder", out)
    if not out.is_dir() or not any(p for p in out.iterdir() if not p.name.startswith(PARTIAL_PREFIX)):
        return
    try:
        kind = json.loads((out / WORKSPACE_MARKER).read_text(encoding="utf-8")).get("kind")
    except (OSError, ValueError, AttributeError):
        kind = None
    if kind != WORKSPACE_KIND:
        raise InputError(f"is not empty and not a COLMAP workspace written by m3vsnet (no {WORKSPACE_MARKER}); "
                         "give a new or empty folder", out)


def image_camera(view: DepthView, image_size: tuple[int, int]) -> Camera:
    """The camera of a view's image ``(width, height)``: its depth-map camera times the size ratio."""
    height, width = view.depth.shape
    return scale_camera(view.camera, image_size[0] / width, image_size[1] / height)


def colmap_camera(camera_id: int, camera: Camera, image_size: tuple[int, int]) -> ColmapCamera:
    """A PINHOLE camera in COLMAP's pixel convention (principal point + 0.5)."""
    k = camera.intrinsic
    return ColmapCamera(camera_id, "PINHOLE", int(image_size[0]), int(image_size[1]),
                        np.array([k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]))


def view_pixels(cloud: FusedCloud, view: DepthView) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The depth-map pixels ``(rows, cols)`` and depths of the cloud's points that came from ``view``,
    and their indices in the cloud (a point projects back onto the pixel it was lifted from)."""
    index = np.flatnonzero(cloud.view_ids == view.id)
    pixels, depth = view.camera.project(cloud.points[index])
    cols, rows = np.rint(pixels[:, 0]).astype(np.int64), np.rint(pixels[:, 1]).astype(np.int64)
    height, width = view.depth.shape
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & (depth > 0)
    return rows[inside], cols[inside], depth[inside].astype(np.float32), index[inside]


def upsample_indices(size: int, full: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For COLMAP pixels ``0..full-1`` of one axis, sampling the depth map at ``(i - 0.5) * size / full``: the
    lower neighbour, the fraction past it, the nearest pixel and the upper neighbour (clamped to the map)."""
    coordinate = (np.arange(full) - 0.5) * (size / full)
    lower = np.floor(coordinate).astype(np.int64)
    fraction = (coordinate - lower).astype(np.float32)
    nearest = np.clip(np.rint(coordinate).astype(np.int64), 0, size - 1)
    return np.clip(lower, 0, size - 1), fraction, nearest, np.clip(lower + 1, 0, size - 1)


def upsample_depth(depth: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A depth map ``(h, w)`` (0: none) at the image's size ``(W, H)`` in COLMAP's dense convention (see the
    module's docstring); also the nearest depth-map pixel ``(rows (H, 1), cols (1, W))`` of each output pixel."""
    height, width = depth.shape
    x0, fx, xn, x1 = upsample_indices(width, image_size[0])
    y0, fy, yn, y1 = upsample_indices(height, image_size[1])
    y0, fy, yn, y1 = y0[:, None], fy[:, None], yn[:, None], y1[:, None]
    corners = [depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]]
    low, high = np.minimum.reduce(corners), np.maximum.reduce(corners)
    one_surface = (low > 0) & (high - low < np.float32(NORMAL_DEPTH_STEP) * low)
    with np.errstate(divide="ignore"):
        inverse = [np.where(c > 0, np.float32(1) / c, np.float32(0)) for c in corners]
    top = inverse[0] * (1 - fx) + inverse[1] * fx
    bottom = inverse[2] * (1 - fx) + inverse[3] * fx
    blended = top * (1 - fy) + bottom * fy
    with np.errstate(divide="ignore", invalid="ignore"):
        full = np.where(one_surface, np.float32(1) / blended, depth[yn, xn])
    return np.ascontiguousarray(full, dtype=np.float32), yn, xn


def view_maps(cloud: FusedCloud, view: DepthView, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The depth map ``(H, W)`` and normal map ``(H, W, 3)`` (camera frame) of a view's fused points, at the
    image's size."""
    rows, cols, depths, index = view_pixels(cloud, view)
    fused = np.zeros(view.depth.shape, np.float32)
    fused[rows, cols] = depths
    normals = np.zeros(view.depth.shape + (3,), np.float32)
    if cloud.normals is not None:
        normals[rows, cols] = cloud.normals[index] @ view.camera.rotation.T.astype(np.float32)  # n_cam = R n_world
    depth, nearest_rows, nearest_cols = upsample_depth(fused, image_size)
    normal_map = normals[nearest_rows, nearest_cols]
    normal_map[depth <= 0] = 0
    return depth, normal_map


def sparse_points(cloud: FusedCloud, order: dict[int, int], cameras: dict[int, Camera],
                  limit: int) -> tuple[ColmapPoints, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """At most ``limit`` points of the cloud (every k-th) with their tracks: the images that fused them.
    Returns the points and, per image id, its observations ``(xys (n, 2) in COLMAP pixels, point ids)``."""
    step = max(1, -(-len(cloud) // max(1, limit)))
    chosen = np.arange(0, len(cloud), step)
    views = cloud.point_views.subset(chosen)
    point_of_entry = np.repeat(np.arange(chosen.size), views.counts)
    image_of_entry = np.array([order[int(v)] for v in views.views], np.int64) + 1
    xys = np.zeros((point_of_entry.size, 2))
    slot = np.zeros(point_of_entry.size, np.int64)
    observations = {}
    for image_id in range(1, len(order) + 1):
        entries = np.flatnonzero(image_of_entry == image_id)
        pixels, _ = cameras[image_id].project(cloud.points[chosen[point_of_entry[entries]]].astype(np.float64))
        xys[entries] = pixels + 0.5
        slot[entries] = np.arange(entries.size)
        observations[image_id] = (xys[entries], point_of_entry[entries] + 1)
    tracks = np.split(np.stack([image_of_entry, slot], axis=1), views.offsets[1:-1])
    colors = cloud.colors[chosen] if cloud.colors is not None else np.full((chosen.size, 3), 255, np.uint8)
    points = ColmapPoints(np.arange(1, chosen.size + 1, dtype=np.int64), cloud.points[chosen].astype(np.float64),
                          colors, np.zeros(chosen.size), tracks)
    return points, observations


def copy_file(source: Path, target: Path) -> None:
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def write_sparse(out: Path, cloud: FusedCloud, views: dict[int, DepthView], names: dict[int, str],
                 sizes: dict[int, tuple[int, int]], limit: int) -> int:
    """``OUT/sparse/``: one camera and one image per view (ids in view order, from 1), points with tracks."""
    order = {view_id: i for i, view_id in enumerate(sorted(views))}
    cameras = {order[v] + 1: image_camera(views[v], sizes[v]) for v in views}
    points, observations = sparse_points(cloud, order, cameras, limit)
    colmap_cameras, images = {}, {}
    for view_id, index in order.items():
        image_id, camera = index + 1, cameras[index + 1]
        colmap_cameras[image_id] = colmap_camera(image_id, camera, sizes[view_id])
        xys, point_ids = observations[image_id]
        images[image_id] = ColmapImage(image_id, rotation_to_quaternion(camera.rotation), camera.translation.copy(),
                                       image_id, names[view_id], xys, point_ids)
    write_model(out / "sparse", colmap_cameras, images, points)
    return len(points)


def write_configs(out: Path, views: dict[int, DepthView], names: dict[int, str], pairs: dict, num_sources: int) -> None:
    """``stereo/patch-match.cfg`` (each image and its sources) and ``stereo/fusion.cfg`` (the images to fuse)."""
    lines = []
    for view_id in sorted(views):
        sources = select_sources(pairs, view_id, num_sources, set(views))
        lines += [names[view_id], ", ".join(names[s] for s in sources) if sources else "__auto__, 20"]
    atomic_write_text(out / "stereo" / "patch-match.cfg", "\n".join(lines) + "\n")
    atomic_write_text(out / "stereo" / "fusion.cfg", "\n".join(names[v] for v in sorted(views)) + "\n")


def write_fused(out: Path, cloud: FusedCloud, views: dict[int, DepthView]) -> None:
    """``fused.ply`` and ``fused.ply.vis`` (image indices: positions in the sparse model, 0-based)."""
    order = np.zeros(max(views) + 1, np.int64)
    order[sorted(views)] = np.arange(len(views))
    write_ply(out / "fused.ply", cloud, comments=["m3vsnet export-colmap: the fused cloud of the run"])
    write_visibility(out / "fused.ply.vis", cloud.point_views.offsets, order[cloud.point_views.views])


def fuse_for_workspace(run_dir: Path, options: FusionOptions, explicit_geo_views: bool,
                       progress: bool) -> tuple[FusedCloud, dict[int, DepthView], dict, FusionOptions]:
    """The run fused with every kept pixel (no voxel thinning or outlier removal: each depth map is per pixel),
    with normals and the views of each point."""
    options = replace(options, voxel_size=None, outlier_neighbors=0, normals=True).validate()
    views, pairs = load_run(run_dir, options)
    options = fit_geo_views(fusion_sources(pairs, set(views), options.num_sources), options, explicit_geo_views,
                            run_dir)
    cloud = fuse_views(views, pairs, options, progress, record_views=True)
    if len(cloud) == 0:
        raise InputError(f"fusion kept no point: {empty_cloud_reason(cloud.stats, options)}", run_dir)
    missing = [v for v, view in views.items() if view.image_path is None]
    if missing:
        raise InputError(f"views {missing} have no image in images/; a COLMAP workspace needs them", run_dir)
    return cloud, views, pairs, options


def export_workspace(run_dir: str | Path, out: str | Path, options: FusionOptions | None = None,
                     sparse_limit: int = DEFAULT_SPARSE_POINTS, progress: bool = True,
                     explicit_geo_views: bool = True) -> dict:
    """Write the COLMAP dense workspace of a run folder into ``out`` (see the module's docstring); returns
    what was written (counts, paths, the fusion options used).

    The workspace is built in a hidden folder inside ``out`` and moved into place when complete, the marker
    last: a failure (a full disk) leaves ``out`` as it was (absent, empty, or the workspace written before)."""
    run_dir, out = Path(run_dir), Path(out)
    started = time.perf_counter()
    check_workspace_folder(out, run_dir)
    cloud, views, pairs, options = fuse_for_workspace(run_dir, options or FusionOptions(), explicit_geo_views,
                                                      progress)
    created = not out.exists()
    remove_partial_workspaces(out)
    staging = Path(tempfile.mkdtemp(prefix=PARTIAL_PREFIX, dir=_made(out)))
    try:
        sparse_count = write_workspace(staging, cloud, views, pairs, options, sparse_limit, progress)
        summary = {"kind": WORKSPACE_KIND, "run": str(run_dir.resolve()), "views": len(views), "points": len(cloud),
                   "sparse_points": sparse_count, "fusion": options.settings(),
                   "seconds": round(time.perf_counter() - started, 3)}
        atomic_write_text(staging / WORKSPACE_MARKER, json.dumps(summary, indent=1) + "\n")
        move_into_place(staging, out)
    except BaseException as err:
        shutil.rmtree(staging, ignore_errors=True)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        if isinstance(err, OSError) and err.strerror and str(err.filename or "").startswith(str(staging)):
            final = out / Path(err.filename).relative_to(staging)
            raise type(err)(err.errno, err.strerror, str(final)) from None  # the file's name in the workspace
        raise
    log.info("COLMAP workspace: %d images, %d fused points, %d sparse points -> %s", len(views), len(cloud),
             sparse_count, out)
    return summary


def _made(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def write_workspace(out: Path, cloud: FusedCloud, views: dict[int, DepthView], pairs: dict, options: FusionOptions,
                    sparse_limit: int, progress: bool) -> int:
    """Every file of the workspace but its marker into ``out``; returns the number of sparse points."""
    from tqdm import tqdm

    names = {v: view.image_path.name for v, view in views.items()}
    sizes = {v: tuple(reversed(stored_size(view.image_path))) for v, view in views.items()}
    for view_id in tqdm(sorted(views), desc="workspace", unit="view", disable=not progress, file=sys.stderr):
        view = views[view_id]
        copy_file(view.image_path, out / "images" / names[view_id])
        depth, normals = view_maps(cloud, view, sizes[view_id])
        write_array(out / "stereo" / "depth_maps" / f"{names[view_id]}.geometric.bin", depth)
        write_array(out / "stereo" / "normal_maps" / f"{names[view_id]}.geometric.bin", normals)
    sparse_count = write_sparse(out, cloud, views, names, sizes, sparse_limit)
    write_configs(out, views, names, pairs, options.num_sources)
    write_fused(out, cloud, views)
    return sparse_count


def move_into_place(staging: Path, out: Path) -> None:
    """The complete workspace in ``staging`` (inside ``out``) moved up into ``out``: an earlier workspace's
    folders replaced whole (none of its files left over), the marker last; ``staging`` removed."""
    entries = sorted(staging.iterdir(), key=lambda p: p.name == WORKSPACE_MARKER)
    for entry in entries:
        target = out / entry.name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        os.replace(entry, target)
    staging.rmdir()


def remove_partial_workspaces(out: Path) -> None:
    """Remove the hidden folders an interrupted export (``kill -9``) left in ``out``."""
    if out.is_dir():
        for path in out.glob(PARTIAL_PREFIX + "*"):
            shutil.rmtree(path, ignore_errors=True)
