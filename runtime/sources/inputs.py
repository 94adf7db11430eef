"""What users point the tools at, and how each kind becomes an MVSNet-layout scene.

An input is an MVSNet-layout scene (``cams/`` and ``images/``), a COLMAP project (converted with
:func:`m3vsnet.runtime.sources.convert.convert_colmap`) or a plain folder of photos (structure from motion
first, :func:`m3vsnet.runtime.sources.sfm.images_to_scene`).  ``m3vsnet reconstruct`` and ``m3vsnet adapt``
both take any of them.
"""

from __future__ import annotations

from pathlib import Path

from m3vsnet.runtime.errors import InputError

#: The kinds :func:`classify` tells apart.
INPUT_KINDS = ("mvsnet", "colmap", "images")


def classify(path: Path) -> str | None:
    """What kind of scene ``path`` is: "mvsnet", "colmap", "images" or ``None``."""
    from m3vsnet.runtime.formats.images import is_image_file
    from m3vsnet.runtime.layouts.colmap import is_colmap_project
    from m3vsnet.runtime.layouts.mvsnet import is_mvsnet_scene

    if not path.is_dir():
        return None
    if is_mvsnet_scene(path):
        return "mvsnet"
    if is_colmap_project(path):
        return "colmap"
    if sum(1 for p in path.iterdir() if is_image_file(p)) >= 2:
        return "images"
    return None


def prepare_scene(path: Path, kind: str, scene_dir: Path, resume: bool = False, progress: bool = True) -> Path:
    """The MVSNet-layout scene of an input: ``path`` itself for "mvsnet" (and "demo"), else the
    conversion (COLMAP) or structure from motion (images) written to ``scene_dir``."""
    if kind in ("mvsnet", "demo"):
        return path
    if kind == "colmap":
        from m3vsnet.runtime.sources.convert import convert_colmap

        if not (resume and (scene_dir / "pair.txt").is_file()):
            if scene_dir.exists():  # our own conversion, left half-done or to be made again
                import shutil

                shutil.rmtree(scene_dir)
            convert_colmap(path, scene_dir, progress=progress)
        return scene_dir
    if kind == "images":
        from m3vsnet.runtime.sources.sfm import images_to_scene

        return images_to_scene(path, scene_dir, resume=resume, progress=progress)
    raise InputError(f"unknown input kind {kind!r} (one of {', '.join(INPUT_KINDS)})", path)


def input_scene(path: Path, scene_dir: Path, resume: bool = False, progress: bool = True) -> Path:
    """The MVSNet-layout scene of any one input ``path`` (an :class:`InputError` naming it when it is
    none of the kinds)."""
    if not path.exists():
        raise InputError("input does not exist", path)
    kind = classify(path)
    if kind is None:
        raise InputError("not a scene: neither an MVSNet-layout scene (cams/, images/), a COLMAP project "
                         "nor a folder of at least two images", path)
    return prepare_scene(path, kind, scene_dir, resume, progress)
