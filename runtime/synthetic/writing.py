"""Writing a synthetic scene: MVSNet layout plus exact ground truth (depth at full and 1/4
resolution, masks, the cloud of visible surface points, every parameter), and its view selection (from the
cameras and a sparse sample of the surface, never from the exact depth)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.ply import PointCloud, write_ply
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera
from m3vsnet.runtime.layouts.bounded import point_view_selection
from m3vsnet.runtime.synthetic.rendering import MIN_SIZE, RAY_CHUNK, Rendering, SyntheticScene, check_size
from m3vsnet.runtime.synthetic.rig import DEPTH_MAX, DEPTH_MIN, DEPTH_NUM

#: Side of the voxel (mm) that thins the ground-truth point cloud to about one point per voxel.
POINT_SPACING = 1.0


# --- view selection and the ground-truth cloud ----------------------------------------------------
#: The version of what :func:`make_synthetic_scene` writes (``gt/scene.json``'s ``version``): 2 chooses the
#: sources from the cameras and a sparse sample (1 chose them from the exact depth).
SCENE_VERSION = 2
#: Surface points drawn as the scene's "sparse cloud" for view selection (about what SfM gives a small scene).
SPARSE_POINTS = 2000


def view_selection(cams: list[Camera], size: tuple[int, int], points: np.ndarray, seed: int = 0,
                   max_sources: int = 10) -> dict[int, list[tuple[int, float]]]:
    """pair.txt entries from the cameras and a sparse cloud, as a real capture's are chosen: at most
    :data:`SPARSE_POINTS` of the surface ``points`` drawn at random (``seed``), scored by MVSNet's
    triangulation-angle rule over the points both views have in their image, in front
    (:func:`~m3vsnet.runtime.layouts.bounded.point_view_selection`, the IDR and NeRF layouts' rule).  No
    depth map is used: occlusions are unknown to it, as they are to a sparse cloud's tracks."""
    rng = np.random.default_rng(seed)
    if len(points) > SPARSE_POINTS:
        points = points[np.sort(rng.choice(len(points), SPARSE_POINTS, replace=False))]
    return point_view_selection(dict(enumerate(cams)), {i: size for i in range(len(cams))},
                                np.asarray(points, np.float64), max_sources)


def surface_points(cams: list[Camera], renderings: list[Rendering], spacing: float = POINT_SPACING
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, normals and colours of the surface points of the pixels of every view (every
    ``stride``-th pixel, the stride making about 320 samples across), thinned to the first point in
    each voxel of side ``spacing`` (mm): a cloud on exactly the surfaces the views see."""
    all_points, all_normals, all_colours = [], [], []
    for cam, rendering in zip(cams, renderings):
        stride = max(1, round(rendering.depth.shape[1] / 320))
        depth = rendering.depth[::stride, ::stride]
        v, u = np.nonzero(depth > 0)
        pixels = np.stack([u, v], axis=1) * float(stride)
        all_points.extend(cam.unproject(pixels[i:i + RAY_CHUNK], depth[v[i:i + RAY_CHUNK], u[i:i + RAY_CHUNK]])
                          for i in range(0, len(pixels), RAY_CHUNK))
        all_normals.append(rendering.normals[::stride, ::stride][v, u])
        all_colours.append(rendering.rgb[::stride, ::stride][v, u])
    points = np.concatenate(all_points)
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    cells = np.clip(np.floor(points / spacing).astype(np.int64) + (1 << 20), 0, (1 << 21) - 1)
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    _, first = np.unique(keys, return_index=True)
    first.sort()
    return points[first], np.concatenate(all_normals)[first], np.concatenate(all_colours)[first]


def write_points_ply(path: str | os.PathLike, points: np.ndarray, normals: np.ndarray, colours: np.ndarray) -> None:
    """Write a binary little-endian PLY ``x y z nx ny nz red green blue`` atomically (:func:`write_ply`)."""
    write_ply(path, PointCloud(points, normals, colours), comments=["m3vsnet synthetic ground truth (mm)"])


# --- writing a scene ------------------------------------------------------------------------------
_OWN_PATTERNS = (("images", "*.png"), ("cams", "*_cam.txt"), ("gt/depth", "*.pfm"), ("gt/depth_4", "*.pfm"),
                 ("gt/masks", "*.png"))


def _prepare_folder(out: Path) -> None:
    """Make ``out`` ready: new or empty, or a previous synthetic scene (whose view files are removed)."""
    if out.exists() and not out.is_dir():
        raise InputError("the output of a synthetic scene must be a folder, but a file is there", out)
    if out.is_dir() and any(out.iterdir()):
        if not (out / "gt" / "scene.json").is_file():
            raise InputError("the output folder is not empty and holds no synthetic scene to replace", out)
        for folder, pattern in _OWN_PATTERNS:
            for stale in (out / folder).glob(pattern):
                stale.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder ({exc.strerror})", out) from None


def make_synthetic_scene(out: str | os.PathLike, seed: int, kind: str | None = None, width: int = 640,
                         height: int = 512, num_views: int = 10, progress: bool = False) -> Path:
    """Render the synthetic scene of ``seed`` into ``out`` (MVSNet layout plus ``gt/``); returns ``out``.

    ``kind`` is one of :data:`KINDS` (``None``: chosen by the seed).  The same arguments always
    give the same files.  ``out`` must be new, empty, or a synthetic scene written before (which
    is replaced).  The ground truth at 1/4 is rendered at ``depth_map_camera(cam)`` with
    ``width // 4 x height // 4`` pixels, whose pixel ``(u, v)`` is the full image's ``(4u, 4v)``.
    """
    from tqdm import tqdm

    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.formats.camfile import write_cam
    from m3vsnet.runtime.formats.images import write_image
    from m3vsnet.runtime.formats.pairfile import write_pairs
    from m3vsnet.runtime.formats.pfm import write_pfm

    out = Path(out)
    check_size(width, height, MIN_SIZE)
    scene = SyntheticScene.from_seed(seed, kind, num_views, aspect=height / width)
    _prepare_folder(out)
    cams = scene.cameras(width, height)
    renderings = []
    for view, cam in enumerate(tqdm(cams, desc=f"synth {scene.kind} {seed}", unit="view", disable=not progress)):
        rendering = scene.render(cam, width, height)
        quarter = scene.render(depth_map_camera(cam), width // 4, height // 4, colour=False)
        name = f"{view:08d}"
        write_image(out / "images" / f"{name}.png", rendering.rgb)
        write_cam(out / "cams" / f"{name}_cam.txt", cam)
        write_pfm(out / "gt" / "depth" / f"{name}.pfm", rendering.depth.astype(np.float32))
        write_pfm(out / "gt" / "depth_4" / f"{name}.pfm", quarter.depth.astype(np.float32))
        write_image(out / "gt" / "masks" / f"{name}.png", np.where(rendering.depth > 0, 255, 0).astype(np.uint8))
        renderings.append(rendering)
    depths = [r.depth for r in renderings]
    points, normals, colours = surface_points(cams, renderings)
    write_pairs(out / "pair.txt", view_selection(cams, (width, height), points, seed))
    write_points_ply(out / "gt" / "points.ply", points, normals, colours)
    seen = np.concatenate([d[d > 0] for d in depths])
    info = {"format": "m3vsnet-synthetic", "version": SCENE_VERSION, "width": width, "height": height, "num_views": num_views,
            "depth_min": DEPTH_MIN, "depth_max": DEPTH_MAX, "depth_num": DEPTH_NUM,
            "depth_seen": [float(seen.min()), float(seen.max())] if seen.size else None,
            "valid_fraction": float(np.mean([np.mean(d > 0) for d in depths])), "points": int(len(points)),
            "point_spacing_mm": POINT_SPACING, "depth_4_camera": "depth_map_camera(cam): K rows 1-2 divided by 4",
            **scene.parameters()}
    atomic_write_text(out / "gt" / "scene.json", json.dumps(info, indent=1) + "\n")
    return out


def synthetic_views(width: int, height: int, num_views: int, seed: int = 7) -> tuple[list[np.ndarray], list[Camera]]:
    """A synthetic scene's first view and its ``num_views - 1`` best sources at ``width x height``:
    (uint8 RGB images, Cameras), rendered in a temporary folder and read back as the runtime reads a
    scene (the export's verification and calibration views: real surfaces, textures, a DTU-like rig)."""
    import tempfile

    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    with tempfile.TemporaryDirectory(prefix="m3vsnet-views-") as tmp:
        root = make_synthetic_scene(Path(tmp) / "scene", seed=seed, width=width, height=height,
                                    num_views=max(num_views, 3))
        scene = load_scene(root)
        ref = scene.view_ids[0]
        ids = [ref] + scene.sources(ref, num_views - 1)
        return [read_image(scene.views[i].image_path) for i in ids], [scene.views[i].cam for i in ids]
