"""Every scene layout the tools read as they are: which one a folder is, and loading it as a :class:`Scene`.

A scene layout gives, per view, an image and a calibrated camera with its depth range, and the scene's
view selection: the MVSNet layout (:mod:`.mvsnet`), IDR / NeuS (:mod:`.idr`) and NeRF / instant-ngp /
nerfstudio ``transforms.json`` (:mod:`.nerf`).  Inference, training, adaptation and ``m3vsnet info``
read each of them through :func:`read_scene`, with no converted copy.  (COLMAP projects and plain photos
are converted first: :mod:`m3vsnet.runtime.sources.inputs`.)
"""

from __future__ import annotations

import os
from pathlib import Path

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.layouts.idr import is_idr_scene, load_idr_scene
from m3vsnet.runtime.layouts.mvsnet import Scene, is_mvsnet_scene, load_scene
from m3vsnet.runtime.layouts.nerf import is_nerf_scene, load_nerf_scene

#: The layouts :func:`scene_layout` tells apart, in the order they are tried.
SCENE_LAYOUTS = ("mvsnet", "idr", "nerf")
#: How each layout is named to users.
LAYOUT_NAMES = {"mvsnet": "MVSNet layout", "idr": "IDR / NeuS layout", "nerf": "NeRF transforms.json"}


def scene_layout(path: str | os.PathLike) -> str | None:
    """The layout of the scene folder ``path`` (one of :data:`SCENE_LAYOUTS`), None when it is none of them."""
    path = Path(path)
    if not path.is_dir():
        return None
    for name, test in (("mvsnet", is_mvsnet_scene), ("idr", is_idr_scene), ("nerf", is_nerf_scene)):
        if test(path):
            return name
    return None


def is_scene(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a scene of any layout :func:`read_scene` reads."""
    return scene_layout(path) is not None


def read_scene(root: str | os.PathLike, depth_line: str = "auto", strict: bool = True,
               pair_path: str | os.PathLike | None = None) -> Scene:
    """Load and validate a scene of any of :data:`SCENE_LAYOUTS`; ``depth_line`` and ``pair_path`` are the
    MVSNet layout's (:func:`m3vsnet.runtime.layouts.mvsnet.load_scene`), ``strict`` every layout's."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("scene folder does not exist", root)
    layout = scene_layout(root)
    if layout == "idr":
        return load_idr_scene(root, strict=strict)
    if layout == "nerf":
        return load_nerf_scene(root, strict=strict)
    return load_scene(root, depth_line=depth_line, strict=strict, pair_path=pair_path)


def find_scene_folders(path: str | os.PathLike) -> list[Path]:
    """``path`` itself if it is a scene (any layout), else its sub-folders that are (sorted); :class:`InputError`
    when there is none."""
    path = Path(path)
    if not path.is_dir():
        raise InputError("data folder does not exist", path)
    if is_scene(path):
        return [path]
    scenes = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".") and is_scene(p))
    if not scenes:
        raise InputError("neither a scene (MVSNet layout, IDR / NeuS cameras.npz, NeRF transforms.json) nor a "
                         "folder of them", path)
    return scenes
