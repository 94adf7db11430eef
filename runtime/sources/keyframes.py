"""Keyframes of a video: which frames structure from motion and the depth maps use.

One decoding pass measures every frame (:func:`analyse_video`), holding one frame at a time:

* **sharpness**: the variance of the Laplacian of the frame in grey, at most :data:`ANALYSIS_SIDE` pixels
  on its longer side;
* **motion**: how far features moved since the previous frame, the median displacement of up to
  :data:`MAX_CORNERS` corners (``cv2.goodFeaturesToTrack``) tracked by pyramidal Lucas-Kanade
  (``cv2.calcOpticalFlowPyrLK``), as a share of the image diagonal.

The choice (:func:`choose_keyframes`) uses only those numbers:

1. a frame is **blurred** when its sharpness is below :data:`BLUR_RATIO` of the median of its neighbours
   (:data:`BLUR_WINDOW` frames on each side), or the frame is flat (no texture at all); blurred frames are
   never chosen;
2. the motion adds up along the video to a path length; keyframes are spread evenly along that path, at
   least :data:`MIN_MOTION` of the diagonal apart and at most ``max_frames`` of them; at each place the
   sharpest frame within a quarter spacing is taken (the earliest of equals). A still camera adds no path,
   so repeated or near-identical frames give one keyframe, not many.

``every=K`` is the plain alternative: frames 0, K, 2K, ... (thinned evenly to ``max_frames``).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.sources.video import VideoInfo, check_complete, iter_frames, probe_video

log = logging.getLogger("m3vsnet")

#: Longer side (pixels) frames are measured at.
ANALYSIS_SIDE = 640
#: Corners tracked from frame to frame, and the fewest a motion is measured from.
MAX_CORNERS = 400
MIN_TRACKED = 12
#: A frame is blurred below this share of its neighbours' median sharpness ...
BLUR_RATIO = 0.6
#: ... its neighbours being this many frames on each side.
BLUR_WINDOW = 8
#: Sharpness (Laplacian variance, 8-bit grey) below which a frame is flat whatever its neighbours.
FLAT_SHARPNESS = 2.0
#: Keyframes are at least this share of the image diagonal of feature motion apart.
MIN_MOTION = 0.02
#: The default cap on the number of keyframes (set by the costs bench/bench_video.py measures: docs/benchmarks.md).
DEFAULT_MAX_FRAMES = 60
#: Fewest keyframes a video must give (structure from motion needs three views).
MIN_KEYFRAMES = 3


@dataclass
class FrameStats:
    """Per decoded frame: ``sharpness`` and ``motion`` since the previous frame (share of the diagonal;
    the first frame 0, a frame whose features could not be tracked NaN)."""

    sharpness: np.ndarray
    motion: np.ndarray

    def __len__(self) -> int:
        return len(self.sharpness)


@dataclass(frozen=True)
class SelectionRule:
    """How keyframes are chosen: up to ``max_frames``, by sharpness and motion, or every ``every``-th."""

    max_frames: int = DEFAULT_MAX_FRAMES
    every: int | None = None
    min_motion: float = MIN_MOTION
    blur_ratio: float = BLUR_RATIO
    blur_window: int = BLUR_WINDOW

    def as_dict(self) -> dict:
        if self.every is not None:
            return {"rule": "every", "every": self.every, "max_frames": self.max_frames}
        return {"rule": "sharpness+motion", **{k: v for k, v in asdict(self).items() if k != "every"}}


@dataclass
class Selection:
    """The chosen frame indices (increasing), the frames found blurred, and the path length of the motion."""

    frames: list[int]
    blurred: list[int] = field(default_factory=list)
    path_length: float = 0.0


def _grey(frame: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    scale = ANALYSIS_SIDE / max(grey.shape)
    if scale < 1.0:
        grey = cv2.resize(grey, (round(grey.shape[1] * scale), round(grey.shape[0] * scale)),
                          interpolation=cv2.INTER_AREA)
    return grey


def _motion(previous: np.ndarray, corners: np.ndarray | None, grey: np.ndarray) -> float:
    """Median displacement of ``corners`` of ``previous`` tracked into ``grey``, over the diagonal (NaN when
    too few could be tracked)."""
    if corners is None or len(corners) < MIN_TRACKED:
        return math.nan
    moved, status, _ = cv2.calcOpticalFlowPyrLK(previous, grey, corners, None, winSize=(21, 21), maxLevel=3)
    ok = status.ravel() == 1
    if ok.sum() < MIN_TRACKED:
        return math.nan
    shift = np.linalg.norm((moved - corners).reshape(-1, 2)[ok], axis=1)
    return float(np.median(shift) / math.hypot(*grey.shape))


def analyse_video(path: str | os.PathLike, info: VideoInfo | None = None, progress: bool = True,
                  complete: bool = True) -> tuple[VideoInfo, FrameStats]:
    """Decode the whole video once and measure every frame (:class:`FrameStats`); :class:`InputError`
    when it is unreadable or (``complete``) truncated (:func:`check_complete`)."""
    from tqdm import tqdm

    path = Path(path)
    info = info or probe_video(path)
    sharpness: list[float] = []
    motion: list[float] = []
    previous = corners = None
    bar = tqdm(total=info.declared_frames or None, desc="decode", unit="frame", disable=not progress, leave=False)
    try:
        for _, frame in iter_frames(path, info):
            grey = _grey(frame)
            sharpness.append(float(cv2.Laplacian(grey, cv2.CV_64F).var()))
            motion.append(0.0 if previous is None else _motion(previous, corners, grey))
            corners = cv2.goodFeaturesToTrack(grey, MAX_CORNERS, 0.01, 8)
            previous = grey
            bar.update()
    finally:
        bar.close()
    if complete:
        check_complete(info, len(sharpness))
    return info, FrameStats(np.array(sharpness), np.array(motion))


def blurred_frames(sharpness: np.ndarray, ratio: float = BLUR_RATIO, window: int = BLUR_WINDOW) -> np.ndarray:
    """A mask of the blurred frames: below ``ratio`` times the median sharpness of the ``window`` frames on
    each side (itself included), or flat."""
    count = len(sharpness)
    blurred = np.zeros(count, dtype=bool)
    for i in range(count):
        neighbours = sharpness[max(0, i - window):i + window + 1]
        blurred[i] = sharpness[i] < ratio * float(np.median(neighbours)) or sharpness[i] < FLAT_SHARPNESS
    return blurred


def path_positions(motion: np.ndarray) -> np.ndarray:
    """Each frame's place along the camera's path: the motion summed from the first frame, a step whose
    features were lost counting as the median step."""
    steps = np.asarray(motion, dtype=np.float64).copy()
    known = np.isfinite(steps[1:]) if len(steps) > 1 else np.zeros(0, dtype=bool)
    fill = float(np.median(steps[1:][known])) if known.any() else 0.0
    steps[~np.isfinite(steps)] = fill
    if len(steps):
        steps[0] = 0.0
    return np.cumsum(steps)


def choose_keyframes(stats: FrameStats, rule: SelectionRule = SelectionRule(), where: str | None = None
                     ) -> Selection:
    """The keyframes of a measured video by ``rule`` (module docstring); :class:`InputError` (naming
    ``where``) when fewer than :data:`MIN_KEYFRAMES` come out."""
    count = len(stats)
    if rule.every is not None:
        frames = list(range(0, count, rule.every))
        if len(frames) > rule.max_frames:
            log.warning("%s: every %d-th frame gives %d frames; keeping %d evenly spread (--frames)", where,
                        rule.every, len(frames), rule.max_frames)
            frames = sorted({frames[round(i * (len(frames) - 1) / (rule.max_frames - 1))]
                             for i in range(rule.max_frames)}) if rule.max_frames > 1 else frames[:1]
        selection = Selection(frames)
    else:
        selection = _by_sharpness_and_motion(stats, rule)
    if len(selection.frames) < MIN_KEYFRAMES:
        raise InputError(_too_few(stats, rule, selection), where)
    return selection


def _by_sharpness_and_motion(stats: FrameStats, rule: SelectionRule) -> Selection:
    blurred = blurred_frames(stats.sharpness, rule.blur_ratio, rule.blur_window)
    position = path_positions(stats.motion)
    usable = np.flatnonzero(~blurred)
    total = float(position[-1]) if len(position) else 0.0
    if len(usable) == 0:
        return Selection([], np.flatnonzero(blurred).tolist(), total)
    wanted = max(1, min(rule.max_frames, int(math.floor(total / rule.min_motion)) + 1, len(usable)))
    spacing = total / (wanted - 1) if wanted > 1 else 0.0
    chosen: list[int] = []
    for k in range(wanted):
        target = k * spacing
        near = usable[np.abs(position[usable] - target) <= spacing / 4]
        if len(near) == 0:  # nothing sharp near this place: the closest sharp frame
            near = usable[[int(np.argmin(np.abs(position[usable] - target)))]]
        best = int(near[np.argmax(stats.sharpness[near])])  # argmax: the earliest of equals
        if best not in chosen:
            chosen.append(best)
    return Selection(sorted(chosen), np.flatnonzero(blurred).tolist(), total)


def _too_few(stats: FrameStats, rule: SelectionRule, selection: Selection) -> str:
    """Why a video gave too few keyframes, in one line."""
    if rule.every is not None:
        return (f"too few usable frames: every {rule.every}-th of {len(stats)} frames gives {len(selection.frames)}, "
                f"at least {MIN_KEYFRAMES} are needed (a smaller --every)")
    if len(stats) < MIN_KEYFRAMES:
        return f"too few usable frames: the video has {len(stats)}, at least {MIN_KEYFRAMES} are needed"
    if len(selection.blurred) > len(stats) - MIN_KEYFRAMES:
        return (f"too few usable frames: {len(selection.blurred)} of {len(stats)} frames are blurred or flat, "
                f"at least {MIN_KEYFRAMES} sharp ones are needed")
    return (f"too few usable frames: the camera barely moves (features travel {100 * selection.path_length:.1f}% "
            f"of the image diagonal over {len(stats)} frames; keyframes are {100 * rule.min_motion:g}% apart and "
            f"at least {MIN_KEYFRAMES} are needed): walk around the subject")


def select_keyframes(path: str | os.PathLike, rule: SelectionRule = SelectionRule(), progress: bool = True
                     ) -> tuple[VideoInfo, FrameStats, Selection]:
    """:func:`analyse_video` then :func:`choose_keyframes`."""
    info, stats = analyse_video(path, progress=progress)
    return info, stats, choose_keyframes(stats, rule, where=str(path))
