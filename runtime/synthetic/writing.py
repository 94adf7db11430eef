"""Writing a synthetic scene: MVSNet layout plus exact ground truth (depth at full and 1/4
resolution, masks, the cloud of visible surface points, every parameter), and its view selection."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.ply import PointCloud, write_ply
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera
from m3vsnet.runtime.sources.views import triangulation_score  # MVSNet's view-selection score
from m3vsnet.runtime.synthetic.rendering import MIN_SIZE, RAY_CHUNK, Rendering, SyntheticScene, check_size
from m3vsnet.runtime.synthetic.rig import DEPTH_MAX, DEPTH_MIN, DEPTH_NUM

#: Side of the voxel (mm) that thins the ground-truth point cloud to about one point per voxel.
POINT_SPACING = 1.0


# --- view selection and the ground-truth cloud ----------------------------------------------------
def view_selection(cams: list[Camera], depths: list[np.ndarray], max_sources: int = 10, samples: int = 40,
                   consistency: float = 0.005) -> dict[int, list[tuple[int, float]]]:
    """pair.txt entries from exact depth maps: for each reference, the sum over a ``samples``-wide grid
    of its surface points that a source also sees (same depth within ``consistency``, relative) of
    MVSNet's score ``exp(-(theta - 5)^2 / (2 sigma^2))`` (theta the triangulation angle in degrees,
    sigma 1 below 5 degrees, 10 above), best first, at most ``max_sources``."""
    pairs: dict[int, list[tuple[int, float]]] = {}
    for ref, (cam, depth) in enumerate(zip(cams, depths)):
        height, width = depth.shape
        step = max(1, width // samples)
        v, u = np.mgrid[step // 2:height:step, step // 2:width:step]
        d = depth[v, u]
        ok = d > 0
        points = cam.unproject(np.stack([u[ok], v[ok]], axis=1).astype(np.float64), d[ok])
        scores = []
        for src, (src_cam, src_depth) in enumerate(zip(cams, depths)):
            if src == ref:
                continue
            pix, z = src_cam.project(points)
            col, row = np.rint(pix[:, 0]), np.rint(pix[:, 1])
            h, w = src_depth.shape
            inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
            seen = np.zeros(len(points), dtype=bool)
            found = src_depth[row[inside].astype(int), col[inside].astype(int)]
            seen[inside] = np.abs(found - z[inside]) <= consistency * z[inside]
            if not seen.any():
                continue
            score = triangulation_score(cam.center - points[seen], src_cam.center - points[seen])
            if score > 0:
                scores.append((src, score))
        scores.sort(key=lambda item: -item[1])
        pairs[ref] = scores[:max_sources]
    return pairs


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
    write_pairs(out / "pair.txt", view_selection(cams, depths))
    points, normals, colours = surface_points(cams, renderings)
    write_points_ply(out / "gt" / "points.ply", points, normals, colours)
    seen = np.concatenate([d[d > 0] for d in depths])
    info = {"format": "m3vsnet-synthetic", "version": 1, "width": width, "height": height, "num_views": num_views,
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
