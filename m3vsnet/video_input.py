"""A video as a scene of ``reconstruct``: its keyframes and their structure from motion in the run folder.

The scene is ``RUN/scene/`` (:func:`m3vsnet.runtime.sources.video_scene.video_to_scene`), the keyframe strip of
the report ``RUN/preview/keyframes.jpg``, and the run's ``settings.json`` records what the scene was made of
under ``"source"``: the video's fingerprint, the selection rule and the chosen frame indices.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: The keys of the scene's record that the run's settings.json carries.
SOURCE_KEYS = ("video", "fingerprint", "info", "frames_decoded", "selection", "frames", "registered")


def video_scene(path: Path, run_dir: Path, args: argparse.Namespace, times: dict[str, float]) -> Path:
    """The scene of the video ``path`` for the run folder ``run_dir`` (claimed by the caller); each stage's
    seconds are added to ``times`` (``decode``, ``keyframes``, ``sfm``)."""
    from m3vsnet.runtime.cli.keyframe_options import keyframe_rule
    from m3vsnet.runtime.sources.video_scene import video_to_scene, write_strip

    result = video_to_scene(path, run_dir / "scene", keyframe_rule(args), resume=args.resume,
                            progress=not args.quiet)
    for stage, seconds in result.seconds.items():
        times[stage] = times.get(stage, 0.0) + seconds
    strip = run_dir / "preview" / "keyframes.jpg"
    if not result.reused or not strip.is_file():
        write_strip(result.scene_dir, strip)
    record_source(run_dir, {key: result.record.get(key) for key in SOURCE_KEYS})
    return result.scene_dir


def record_source(run_dir: Path, source: dict) -> None:
    """Put ``source`` into the run folder's ``settings.json`` (kept by the inference, which rewrites it)."""
    from m3vsnet.runtime.formats.atomic import atomic_write_text
    from m3vsnet.runtime.runs.records import SETTINGS_FILE, read_run_record

    record = read_run_record(run_dir) or {}
    if record.get("source") == source:
        return
    atomic_write_text(run_dir / SETTINGS_FILE, json.dumps({**record, "source": source}, indent=1) + "\n")
