"""The DTU training layout (MVSNet's preprocessed ``mvs_training/dtu``).

::

    ROOT/Cameras/train/{vid:08d}_cam.txt            cameras of the 160x128 depth maps (K already / 4)
    ROOT/Cameras/pair.txt                           view selection (the same for every scan)
    ROOT/Rectified/scan{N}_train/rect_{vid+1:03d}_{light}_r5000.png   640x512 images, light 0..6
    ROOT/Depths/scan{N}_train/depth_map_{vid:04d}.pfm                 160x128 depth (metrics only)

The cameras of this layout refer to the 160x128 depth maps; :func:`load_dtu_training` scales
them by 4 so that :attr:`DTUTrainingLayout.cameras` refer to the 640x512 images, like every other
camera of the project (:mod:`m3vsnet.runtime.geometry.cameras`).  The ground-truth depth maps are
optional (the unsupervised training never needs them; validation metrics use them).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pairfile import Pairs, read_pairs, select_sources
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.geometry.cameras import Camera, scale_camera

#: Size ``(width, height)`` of the layout's rectified images.
DTU_IMAGE_SIZE = (640, 512)
#: The layout's cameras (and depth maps) are at 1/4 of the images.
DTU_CAMERA_FACTOR = 4
#: Size ``(width, height)`` of the layout's depth maps.
DTU_DEPTH_SIZE = (DTU_IMAGE_SIZE[0] // DTU_CAMERA_FACTOR, DTU_IMAGE_SIZE[1] // DTU_CAMERA_FACTOR)
#: The seven lighting conditions of every DTU view.
DTU_LIGHTINGS = tuple(range(7))
#: The 49 camera positions of the DTU rig.
DTU_NUM_VIEWS = 49
#: The paper's training depth range in mm (section 4.1.1: "sampled from 425mm to 935mm").
DTU_DEPTH_RANGE = (425.0, 935.0)

#: MVSNet's train / validation / evaluation split of the DTU scans (the paper uses the same).
DTU_TRAIN_SCANS = (2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53,
                   55, 57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91,
                   92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113,
                   115, 116, 119, 120, 121, 122, 123, 124, 125, 126, 127, 128)
DTU_VAL_SCANS = (3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117)
DTU_TEST_SCANS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)

_SCAN_DIR = re.compile(r"^scan(\d+)_train$")


def camera_path(root: Path, view: int) -> Path:
    return Path(root) / "Cameras" / "train" / f"{view:08d}_cam.txt"


def image_path(root: Path, scan: int, view: int, light: int) -> Path:
    """``Rectified/scan{N}_train/rect_{view+1:03d}_{light}_r5000.png`` (file names count views from 1)."""
    return Path(root) / "Rectified" / f"scan{scan}_train" / f"rect_{view + 1:03d}_{light}_r5000.png"


def depth_path(root: Path, scan: int, view: int) -> Path:
    return Path(root) / "Depths" / f"scan{scan}_train" / f"depth_map_{view:04d}.pfm"


def is_dtu_training_layout(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like the DTU training layout (``Cameras/train`` and ``Rectified``)."""
    path = Path(path)
    return (path / "Cameras" / "train").is_dir() and (path / "Rectified").is_dir()


def find_scans(root: str | os.PathLike) -> list[int]:
    """Numbers of the scans present under ``Rectified/`` (``scan{N}_train`` folders), sorted."""
    rectified = Path(root) / "Rectified"
    if not rectified.is_dir():
        raise InputError("not a DTU training layout: the folder Rectified/ is missing", root)
    return sorted(int(m.group(1)) for p in rectified.iterdir() if p.is_dir() and (m := _SCAN_DIR.match(p.name)))


@dataclass
class DTUTrainingLayout:
    """A loaded DTU training layout.

    ``cameras`` (view -> :class:`Camera`) refer to the 640x512 images; ``views`` are the view
    ids that have a camera; ``scans`` the scans in use; ``lightings`` the light indices in use.
    """

    root: Path
    cameras: dict[int, Camera]
    pairs: Pairs
    scans: list[int]
    lightings: tuple[int, ...] = DTU_LIGHTINGS
    has_depth: dict[int, bool] = field(default_factory=dict)

    @property
    def views(self) -> list[int]:
        return sorted(self.cameras)

    def sources(self, ref: int, count: int | None = None) -> list[int]:
        """The best ``count`` sources of ``ref`` from ``Cameras/pair.txt`` (never ``ref`` itself)."""
        return select_sources(self.pairs, ref, count, available=set(self.cameras))

    def image_path(self, scan: int, view: int, light: int) -> Path:
        return image_path(self.root, scan, view, light)

    def depth_path(self, scan: int, view: int) -> Path:
        return depth_path(self.root, scan, view)

    def read_image(self, scan: int, view: int, light: int) -> np.ndarray:
        """The RGB uint8 image ``(512, 640, 3)`` of a view under one lighting."""
        path = self.image_path(scan, view, light)
        image = read_image(path)
        if (image.shape[1], image.shape[0]) != DTU_IMAGE_SIZE:
            raise InputError(f"DTU training images are {DTU_IMAGE_SIZE[0]}x{DTU_IMAGE_SIZE[1]}, "
                             f"this one is {image.shape[1]}x{image.shape[0]}", path)
        return image

    def read_depth(self, scan: int, view: int) -> np.ndarray | None:
        """The ground-truth depth ``(128, 160)`` of a view (0 = invalid), or ``None`` when the scan has none."""
        path = self.depth_path(scan, view)
        if not path.is_file():
            return None
        depth = read_pfm(path)
        if depth.ndim != 2 or (depth.shape[1], depth.shape[0]) != DTU_DEPTH_SIZE:
            raise InputError(f"DTU depth maps are one-channel {DTU_DEPTH_SIZE[0]}x{DTU_DEPTH_SIZE[1]}, "
                             f"this one is {'x'.join(map(str, depth.shape[::-1]))}", path)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        return depth


def load_dtu_training(root: str | os.PathLike, scans: list[int] | tuple[int, ...] | None = None,
                      lightings: tuple[int, ...] | list[int] = DTU_LIGHTINGS, check_images: bool = True) -> DTUTrainingLayout:
    """Load and validate the DTU training layout at ``root``.

    ``scans=None`` takes every ``scan{N}_train`` folder present.  Cameras and ``pair.txt`` are
    read and checked; with ``check_images`` every image the samples will need is checked for
    existence (not decoded: that happens when a sample is read).  Raises :class:`InputError`
    naming the faulty file.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("DTU training folder does not exist", root)
    if not (root / "Cameras" / "train").is_dir():
        raise InputError("not a DTU training layout: the folder Cameras/train/ is missing", root)
    lightings = tuple(int(light) for light in lightings)
    if not lightings or any(light not in DTU_LIGHTINGS for light in lightings):
        raise InputError(f"DTU lightings are 0..6, not {list(lightings)}", root)
    present = find_scans(root)
    if scans is None:
        scans = present
        if not scans:
            raise InputError("no scan{N}_train folders under Rectified/", root / "Rectified")
    else:
        missing = sorted(set(scans) - set(present))
        if missing:
            raise InputError(f"scans {missing} have no Rectified/scan{{N}}_train folder", root / "Rectified")
        scans = sorted(scans)

    pair_file = root / "Cameras" / "pair.txt"
    pairs = read_pairs(pair_file)
    cameras: dict[int, Camera] = {}
    for view in sorted(set(pairs) | {src for entries in pairs.values() for src, _ in entries}):
        path = camera_path(root, view)
        if not path.is_file():
            raise InputError(f"camera of view {view} (named in {pair_file.name}) is missing", path)
        cam = read_cam(path, depth_line="interval")
        bad = cam.problems(DTU_DEPTH_SIZE)
        if bad:
            raise InputError("; ".join(bad), path)
        cameras[view] = scale_camera(cam, DTU_CAMERA_FACTOR)
    if not cameras:
        raise InputError("pair file lists no views", pair_file)

    if check_images:
        for scan in scans:
            for view in cameras:
                for light in lightings:
                    path = image_path(root, scan, view, light)
                    if not path.is_file():
                        raise InputError(f"image of scan {scan}, view {view}, light {light} is missing", path)
    has_depth = {scan: (root / "Depths" / f"scan{scan}_train").is_dir() for scan in scans}
    return DTUTrainingLayout(root, cameras, pairs, list(scans), lightings, has_depth)
