"""What users point the tools at, and how each kind becomes an MVSNet-layout scene.

An input is a scene of a layout read as it is (:mod:`m3vsnet.runtime.layouts.scenes`: the MVSNet layout,
IDR / NeuS ``cameras.npz``, NeRF ``transforms.json``), a COLMAP project (converted with
:func:`m3vsnet.runtime.sources.convert.convert_colmap`) or a plain folder of photos (structure from motion
first, :func:`m3vsnet.runtime.sources.sfm.images_to_scene`) or a video file (keyframes, then structure from
motion: :func:`m3vsnet.runtime.sources.video_scene.video_to_scene`).  ``m3vsnet reconstruct`` and ``m3vsnet adapt``
both take any of them.
"""

from __future__ import annotations

from pathlib import Path

from m3vsnet.runtime.errors import InputError

#: The kinds :func:`classify` tells apart.
INPUT_KINDS = ("mvsnet", "idr", "nerf", "colmap", "images", "video")
#: The kinds read as they are, with no conversion.
DIRECT_KINDS = ("mvsnet", "idr", "nerf", "demo")
#: How each kind is named to users.
KIND_NAMES = {"mvsnet": "an MVSNet-layout scene", "idr": "an IDR / NeuS scene", "nerf": "a NeRF scene (transforms.json)",
              "colmap": "a COLMAP project",
              "images": "a folder of images", "video": "a video file", "demo": "the demo scene"}


def classify(path: Path) -> str | None:
    """What kind of scene ``path`` is: one of :data:`INPUT_KINDS` or ``None``."""
    from m3vsnet.runtime.formats.images import is_image_file
    from m3vsnet.runtime.layouts.colmap import is_colmap_project
    from m3vsnet.runtime.layouts.scenes import scene_layout
    from m3vsnet.runtime.sources.video import is_video_file

    if not path.is_dir():
        return "video" if is_video_file(path) else None
    layout = scene_layout(path)
    if layout is not None:
        return layout
    if is_colmap_project(path):
        return "colmap"
    if sum(1 for p in path.iterdir() if is_image_file(p)) >= 2:
        return "images"
    return None


def scene_name(path: Path, kind: str) -> str:
    """The name of an input's scene (its output folder): a video's file name without its suffix, else the
    folder's name."""
    return path.stem if kind == "video" else path.name


def prepare_scene(path: Path, kind: str, scene_dir: Path, resume: bool = False, progress: bool = True) -> Path:
    """The scene of an input: ``path`` itself for the layouts read as they are (:data:`DIRECT_KINDS`), else
    the conversion (COLMAP) or structure from motion (images, a video's keyframes), an MVSNet-layout scene
    written to ``scene_dir``."""
    if kind in DIRECT_KINDS:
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
    if kind == "video":
        from m3vsnet.runtime.sources.video_scene import video_to_scene

        return video_to_scene(path, scene_dir, resume=resume, progress=progress).scene_dir
    raise InputError(f"unknown input kind {kind!r} (one of {', '.join(INPUT_KINDS)})", path)


def input_scene(path: Path, scene_dir: Path, resume: bool = False, progress: bool = True) -> Path:
    """The scene of any one input ``path`` (an :class:`InputError` naming it when it is none of the kinds)."""
    if not path.exists():
        raise InputError("input does not exist", path)
    kind = classify(path)
    if kind is None:
        raise InputError(not_a_scene_reason(path, "not a scene: neither an MVSNet-layout scene (cams/, images/), an "
                                                  "IDR / NeuS scene (image/, cameras.npz), a NeRF scene "
                                                  "(transforms.json), a COLMAP project, a folder of at least two "
                                                  "images nor a video file (mp4, mov, m4v, avi, mkv, webm)"), path)
    return prepare_scene(path, kind, scene_dir, resume, progress)


def not_a_scene_reason(path: Path, otherwise: str) -> str:
    """Why a folder :func:`classify` finds no scene in is none: a folder of one photo is a folder of
    photos too few for structure from motion; else ``otherwise``."""
    from m3vsnet.runtime.formats.images import IMAGE_SUFFIXES, is_image_file
    from m3vsnet.runtime.sources.sfm import MIN_IMAGES

    images = sorted(p.name for p in path.iterdir() if is_image_file(p)) if path.is_dir() else []
    if len(images) == 1 and not any(p.is_dir() and not p.name.startswith(".") for p in path.iterdir()):
        return (f"a folder of photos: structure from motion needs at least {MIN_IMAGES} images, found 1 "
                f"({images[0]}; image files: {' '.join(IMAGE_SUFFIXES)})")
    return otherwise
