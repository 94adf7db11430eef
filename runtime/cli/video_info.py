"""``m3vsnet info VIDEO``: what the container says, what decodes, and the keyframes the rule chooses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.sources.keyframes import SelectionRule


def describe_video(path: Path, rule: SelectionRule) -> tuple[list[tuple[str, str]], list[InputError]]:
    """The description of a video as ``(field, value)`` rows (every frame decoded once) and its problems:
    truncated, too few usable frames.  An unreadable video is an :class:`InputError` at once."""
    from m3vsnet.runtime.sources.keyframes import analyse_video, blurred_frames, choose_keyframes, path_positions
    from m3vsnet.runtime.sources.video import check_complete

    info, stats = analyse_video(path, progress=False, complete=False)
    problems: list[InputError] = []
    try:
        check_complete(info, len(stats))
    except InputError as err:
        problems.append(err)
    try:
        frames = choose_keyframes(stats, rule, where=str(path)).frames
    except InputError as err:
        problems.append(err)
        frames = None
    rotation = "none" if info.rotation == 0 else (
        f"{info.rotation} degrees clockwise, frames turned upright "
        + ("by OpenCV's auto-rotation" if info.rotated_by == "opencv" else "here (cv2.rotate)"))
    sharp = stats.sharpness
    fields = [("video", f"{path}  ({info.codec})"),
              ("frame size", f"{info.width}x{info.height} (as shown)"),
              ("rotation", rotation),
              ("frames", f"{len(stats)} decode, {info.declared_frames} declared, {info.fps:g} fps, "
                         f"{info.duration:.2f} s"),
              ("sharpness", f"Laplacian variance {np.min(sharp):.1f} .. {np.median(sharp):.1f} (median) .. "
                            f"{np.max(sharp):.1f}"),
              ("blurred", f"{int(blurred_frames(sharp, rule.blur_ratio, rule.blur_window).sum())} frames below "
                          f"{rule.blur_ratio:g} of their neighbours' sharpness or flat"),
              ("motion", f"features travel {100 * path_positions(stats.motion)[-1]:.1f}% of the image diagonal")]
    if frames is not None:
        rule_text = (f"every {rule.every}-th frame, at most {rule.max_frames}" if rule.every is not None else
                     f"by sharpness and motion, at most {rule.max_frames}, at least {100 * rule.min_motion:g}% "
                     "of the diagonal apart")
        fields.append(("keyframes", f"{len(frames)} ({rule_text}): " + " ".join(str(i) for i in frames)))
    return fields, problems
