"""A video to an MVSNet-layout scene: keyframes, then structure from motion fit for a sequence.

:func:`video_to_scene` chooses the keyframes (:mod:`m3vsnet.runtime.sources.keyframes`), writes them as a
photo folder ``SCENE/frames/{index:06d}.png`` and hands that folder to the photo path
(:func:`m3vsnet.runtime.sources.sfm.images_to_scene`) with COLMAP's **sequential** matcher: each keyframe
is matched with its next 10 keyframes and with those 16, 32, ..., 512 on (quadratic overlap), not with every
other keyframe. (COLMAP's loop detection needs a vocabulary tree, a separate download; it is not used.)
Keyframes and the scene's images are PNG: the frames were lossy-compressed once in the video, and a JPEG
generation at each of the three writes (keyframes, undistorted, converted) costs accuracy (on the synthetic
video of ``tests/test_video.py``, JPEG keyframes left the fused cloud half as far again from the surfaces).

``SCENE/video.json`` records the video's fingerprint (size, modification time, BLAKE2 hash), what the
container says, the selection rule, the chosen frame indices and the stages' seconds; it is written when
the keyframes are on disk (``"complete": false``) and again when the scene is (``"complete": true``). With
``resume`` a scene whose record holds the same video content and rule is reused as it is, and keyframes
whose SfM was interrupted are reused by the SfM's own resume.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.sources.keyframes import SelectionRule, analyse_video, choose_keyframes
from m3vsnet.runtime.sources.video import frame_name, video_fingerprint, write_frames

#: The scene's record of the video and its keyframes, and the keyframes' folder.
RECORD_NAME = "video.json"
FRAMES_DIR = "frames"
#: Height (pixels) of each frame in the keyframe strip.
STRIP_HEIGHT = 96


@dataclass
class VideoScene:
    """The scene made from a video, its record (``video.json``), the seconds of each stage run now
    (``decode``, ``keyframes``, ``sfm``; empty when reused) and whether it was reused as it was."""

    scene_dir: Path
    record: dict
    seconds: dict[str, float] = field(default_factory=dict)
    reused: bool = False


def read_record(scene_dir: Path) -> dict | None:
    """``SCENE/video.json`` (None when absent or unreadable)."""
    try:
        record = json.loads((scene_dir / RECORD_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _matches(record: dict | None, fingerprint: dict, rule: SelectionRule, scene_dir: Path) -> bool:
    """Whether a recorded selection is of the same video content and rule, its keyframes all on disk."""
    recorded = (record or {}).get("fingerprint") or {}
    if any(recorded.get(key) != fingerprint[key] for key in ("size", "blake2b")):
        return False
    if record.get("selection") != rule.as_dict():
        return False
    return all((scene_dir / FRAMES_DIR / frame_name(i)).is_file() for i in record.get("frames", []))


def video_to_scene(video: str | os.PathLike, scene_dir: str | os.PathLike, rule: SelectionRule = SelectionRule(),
                   *, resume: bool = False, progress: bool = True, num_threads: int = -1,
                   max_image_size: int = 1600, **scene_options) -> VideoScene:
    """The MVSNet-layout scene of a video at ``scene_dir`` (module docstring); ``scene_options`` go to
    :func:`~m3vsnet.runtime.sources.sfm.images_to_scene` (``depth_num``, ``max_sources``, ...).

    Bad input is an :class:`InputError` naming the video: unreadable or truncated, too few usable frames,
    keyframes structure from motion cannot register.
    """
    from m3vsnet.runtime.sources.sfm import images_to_scene

    video, scene_dir = Path(video), Path(scene_dir)
    fingerprint = video_fingerprint(video)
    record = read_record(scene_dir) if resume else None
    reusable = _matches(record, fingerprint, rule, scene_dir)
    if reusable and record.get("complete") and (scene_dir / "pair.txt").is_file():
        return VideoScene(scene_dir, record, reused=True)
    seconds: dict[str, float] = {}
    if not reusable:
        record = _choose_and_write(video, scene_dir, fingerprint, rule, seconds, progress)
    start = time.perf_counter()
    try:
        images_to_scene(scene_dir / FRAMES_DIR, scene_dir, matcher="sequential", num_threads=num_threads,
                        max_image_size=max_image_size, resume=reusable, progress=progress,
                        **{"image_format": "png", **scene_options})
    except InputError as err:  # named after the video, not the keyframe folder made of it
        raise InputError(_sfm_failure(err, len(record["frames"])), video) from None
    seconds["sfm"] = time.perf_counter() - start
    record = {**record, "complete": True, "seconds": {**record.get("seconds", {}), **_rounded(seconds)},
              "registered": _registered(scene_dir)}
    atomic_write_text(scene_dir / RECORD_NAME, json.dumps(record, indent=1) + "\n")
    return VideoScene(scene_dir, record, seconds)


def _sfm_failure(err: InputError, keyframes: int) -> str:
    """One line for structure from motion failing on a video's keyframes."""
    if "registered" in err.message:  # too few registered: the photo folder's hint does not fit a video
        return (f"structure from motion cannot register the {keyframes} keyframes ({err.message.split(';')[0]}): "
                "the camera must move around the subject, not only turn, over textured surfaces")
    return f"structure from motion on its {keyframes} keyframes failed: {err.message}"


def _choose_and_write(video: Path, scene_dir: Path, fingerprint: dict, rule: SelectionRule,
                      seconds: dict[str, float], progress: bool) -> dict:
    """Measure the video, choose its keyframes, write them into a fresh ``scene_dir``; the record so far."""
    start = time.perf_counter()
    info, stats = analyse_video(video, progress=progress)
    selection = choose_keyframes(stats, rule, where=str(video))
    seconds["decode"] = time.perf_counter() - start
    _remove_own(scene_dir)  # our own scene of an earlier run (another video or rule) is made anew
    start = time.perf_counter()
    write_frames(video, selection.frames, scene_dir / FRAMES_DIR, info, progress=progress)
    seconds["keyframes"] = time.perf_counter() - start
    record = {"video": str(video.resolve()), "fingerprint": fingerprint, "info": info.as_dict(),
              "frames_decoded": len(stats), "selection": rule.as_dict(), "frames": selection.frames,
              "times_s": [round(i / info.fps, 3) if info.fps > 0 else None for i in selection.frames],
              "blurred": selection.blurred, "path_length": round(selection.path_length, 4),
              "complete": False, "seconds": _rounded(seconds)}
    atomic_write_text(scene_dir / RECORD_NAME, json.dumps(record, indent=1) + "\n")
    return record


#: What :func:`video_to_scene` writes into a scene folder (removed before it is made anew).
OWN_ENTRIES = (RECORD_NAME, FRAMES_DIR, "sfm", "images", "cams", "pair.txt", "image_names.txt")


def _remove_own(scene_dir: Path) -> None:
    for name in OWN_ENTRIES:
        entry = scene_dir / name
        if entry.is_dir():
            shutil.rmtree(entry)
        elif entry.exists():
            entry.unlink()


def _rounded(seconds: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 3) for k, v in seconds.items()}


def _registered(scene_dir: Path) -> list[int]:
    """The keyframes (frame indices) the scene has views of, from its ``image_names.txt``."""
    names = scene_dir / "image_names.txt"
    if not names.is_file():
        return []
    return sorted(int(Path(line.split()[1]).stem) for line in names.read_text().splitlines() if line.strip())


def keyframe_names(scene_dir: Path) -> dict[int, int]:
    """``{view id: frame index}`` of a video's scene."""
    names = (scene_dir / "image_names.txt").read_text().splitlines()
    return {int(view): int(Path(name).stem) for view, name in (line.split() for line in names if line.strip())}


def write_strip(scene_dir: Path, out: Path, height: int = STRIP_HEIGHT) -> Path:
    """The keyframes side by side in one JPEG at ``out``, each ``height`` pixels high and labelled with its
    frame index (and time); frames structure from motion did not register are crossed out."""
    from m3vsnet.runtime.formats.images import read_image, write_image

    record = read_record(scene_dir) or {}
    registered = set(record.get("registered", []))
    tiles = []
    for index, when in zip(record.get("frames", []), record.get("times_s", [])):
        image = read_image(scene_dir / FRAMES_DIR / frame_name(index))
        width = max(1, round(image.shape[1] * height / image.shape[0]))
        tile = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)[..., ::-1].copy()
        label = f"{index}" + (f" {when:.1f}s" if when is not None else "")
        cv2.rectangle(tile, (0, 0), (width - 1, 15), (0, 0, 0), -1)
        cv2.putText(tile, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        if registered and index not in registered:
            cv2.line(tile, (0, 0), (width - 1, height - 1), (0, 0, 255), 2)
        tiles.append(np.pad(tile, ((0, 0), (0, 2), (0, 0)), constant_values=255))
    if not tiles:
        raise InputError("no keyframes to show", scene_dir / RECORD_NAME)
    write_image(out, np.concatenate(tiles, axis=1)[..., ::-1])
    return out
