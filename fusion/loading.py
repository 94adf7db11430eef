"""A run folder read for fusion: each view's depth map, camera, confidence, image and colours
(:class:`DepthView`), checked, and the view selection (``pair.txt``)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from m3vsnet.fusion.colors import current_colors_path
from m3vsnet.fusion.consistency import clean_depth, valid_depth_mask
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.formats.images import stored_size
from m3vsnet.runtime.formats.pairfile import read_pairs
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.geometry.cameras import Camera, principal_point_outliers, scale_camera
from m3vsnet.runtime.layouts.mvsnet import find_image

log = logging.getLogger("m3vsnet")


@dataclass
class DepthView:
    """One view's inputs to fusion."""

    id: int
    depth: np.ndarray
    camera: Camera
    confidence: np.ndarray | None
    image_path: Path | None
    colors_path: Path | None = None  #: the run's colours at each depth-map pixel (``colors/``), when current



def read_depth_map(path: Path) -> np.ndarray:
    """A depth map from a PFM file; :class:`InputError` when it is corrupt, not 2-D, or has no valid pixel."""
    depth = read_pfm(path)
    if depth.ndim != 2:
        raise InputError(f"a depth map has one channel, this PFM has shape {depth.shape}", path)
    if depth.size == 0 or not valid_depth_mask(depth).any():
        raise InputError("depth map is empty (no finite positive depth)", path)
    return clean_depth(depth)


def depth_camera_for(cam: Camera, depth_shape: tuple[int, int], image_shape: tuple[int, int] | None,
                     cam_path: Path) -> Camera:
    """The camera of the depth map: ``cam`` itself, or ``cam`` rescaled when it evidently belongs to the image.

    A run folder's cams/ hold the depth maps' cameras.  Folders written by other tools sometimes hold
    the images' cameras instead; that shows as a principal point far outside the depth map but inside
    the image, and is corrected here with a warning.
    """
    height, width = depth_shape
    if not cam.problems((width, height)) or image_shape is None:
        return cam
    image_height, image_width = image_shape
    if (image_width, image_height) != (width, height) and not cam.problems((image_width, image_height)):
        log.warning("%s: the camera fits the %dx%d image, not the %dx%d depth map; scaling it to the depth map",
                    cam_path, image_width, image_height, width, height)
        return scale_camera(cam, width / image_width, height / image_height)
    raise InputError("; ".join(cam.problems((width, height))) + f" (for the {width}x{height} depth map)", cam_path)


def _image_shape(path: Path | None) -> tuple[int, int] | None:
    return None if path is None else stored_size(path)


def load_run(run_dir: str | Path, options: FusionOptions) -> tuple[dict[int, DepthView], dict]:
    """Load every view of a run folder that has a depth map; returns the views and the pairs."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("run folder does not exist", run_dir)
    depth_dir = run_dir / "depth"
    if not depth_dir.is_dir():
        raise InputError("not a reconstruction output folder: depth/ is missing", run_dir)
    pairs = read_pairs(run_dir / "pair.txt")
    ids = sorted(int(p.stem) for p in depth_dir.glob("*.pfm") if p.stem.isdigit() and not p.name.startswith("."))
    if not ids:
        raise InputError("depth/ holds no depth maps ({id:08d}.pfm)", depth_dir)
    confidence_dir = run_dir / "confidence"
    if not confidence_dir.is_dir() and options.photometric > 0:
        log.warning("%s: no confidence/ folder: the photometric filter (--photometric %g) is off, only the "
                    "geometric check filters", run_dir, options.photometric)
    views: dict[int, DepthView] = {}
    cams_dir = run_dir / "cams"
    with_cams = sorted(int(p.name[:8]) for p in cams_dir.glob("*_cam.txt")
                       if p.name[:8].isdigit() and not p.name.startswith(".")) if cams_dir.is_dir() else []
    missing = [view_id for view_id in with_cams if view_id not in ids]
    if missing:
        where = depth_dir / f"{missing[0]:08d}.pfm"
        if not options.skip_bad_views:
            raise InputError(f"depth map is missing (views without one: {missing}; their cam files exist); "
                             f"pass --skip-bad-views to fuse without them", where)
        log.warning("skipping views %s: no depth map (%s)", missing, where)
    for view_id in ids:
        depth_path = depth_dir / f"{view_id:08d}.pfm"
        cam_path = run_dir / "cams" / f"{view_id:08d}_cam.txt"
        try:
            depth = read_depth_map(depth_path)
            image_path = find_image(run_dir / "images", view_id) if (run_dir / "images").is_dir() else None
            cam = read_cam(cam_path)
            # The checks for the depth map's size include the size-free ones: one pass when all is well.
            if cam.problems((depth.shape[1], depth.shape[0])):
                cam_problems = cam.problems(None)
                if cam_problems:
                    raise InputError("; ".join(cam_problems), cam_path)
                cam = depth_camera_for(cam, depth.shape, _image_shape(image_path), cam_path)
            confidence = None
            confidence_path = confidence_dir / f"{view_id:08d}.pfm"
            if confidence_path.is_file():
                confidence = read_pfm(confidence_path)
                if confidence.shape != depth.shape:
                    raise InputError(f"confidence map is {confidence.shape[1]}x{confidence.shape[0]}, its depth map "
                                     f"{depth.shape[1]}x{depth.shape[0]}", confidence_path)
            elif confidence_dir.is_dir() and options.photometric > 0:
                log.warning("%s: no confidence map; the photometric filter is skipped for this view", confidence_path)
        except InputError as err:
            if not options.skip_bad_views:
                raise
            log.warning("skipping view %d: %s", view_id, err)
            continue
        views[view_id] = DepthView(view_id, depth, cam, confidence, image_path,
                                   current_colors_path(run_dir, view_id, image_path))
    sizes = {i: (v.camera, (v.depth.shape[1], v.depth.shape[0])) for i, v in views.items()}
    for view_id, message in principal_point_outliers(sizes, "depth map").items():
        err = InputError(message, depth_dir / f"{view_id:08d}.pfm")
        if not options.skip_bad_views:
            raise err
        log.warning("skipping view %d: %s", view_id, err)
        del views[view_id]
    if not views:
        raise InputError("no usable depth map", depth_dir)
    return views, pairs
