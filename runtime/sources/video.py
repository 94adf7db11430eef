"""Video files as inputs: recognising them, probing them and decoding their frames one at a time.

Frames come from OpenCV's FFmpeg backend (any container and codec it reads: mp4, mov, m4v, avi, mkv,
webm), one at a time, never all in memory.  Rotation metadata (phone videos shot upright) is honoured:
OpenCV turns the frames itself when its backend can (``CAP_PROP_ORIENTATION_AUTO``), else they are turned
here with ``cv2.rotate``; either way frames come out as a player shows them, and :class:`VideoInfo`
reports the angle.

FFmpeg's own log is silenced (``OPENCV_FFMPEG_LOGLEVEL``, unless set already; it takes effect when this module
is imported before OpenCV first opens a video): what is wrong with a video is said once, by an
:class:`InputError`.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET

#: File suffixes read as videos.
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
#: A video that decodes fewer frames than its container declares by more than this share (and more than
#: :data:`TRUNCATION_SLACK` frames; containers estimate their count from the duration) is truncated.
TRUNCATION_SHARE = 0.02
TRUNCATION_SLACK = 2
#: ``cv2.rotate`` codes for the clockwise display rotations of the metadata.
_ROTATIONS = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


def is_video_file(path: Path) -> bool:
    """Whether ``path`` is a file with a video suffix (dot-files skipped)."""
    path = Path(path)
    return path.suffix.lower() in VIDEO_SUFFIXES and not path.name.startswith(".") and path.is_file()


@dataclass(frozen=True)
class VideoInfo:
    """What the container says of a video: frame size as shown (after rotation), frames per second, the
    declared frame count (0 when unknown), the rotation metadata in degrees clockwise and the codec."""

    path: str
    width: int
    height: int
    fps: float
    declared_frames: int
    rotation: int
    rotated_by: str  # "opencv" (its auto-rotation), "m3vsnet" (cv2.rotate here) or "none"
    codec: str

    @property
    def duration(self) -> float:
        """Seconds, from the declared count (0 when unknown)."""
        return self.declared_frames / self.fps if self.fps > 0 else 0.0

    def as_dict(self) -> dict:
        return {**asdict(self), "duration_s": round(self.duration, 3)}


def _open(path: Path) -> tuple[cv2.VideoCapture, int, bool]:
    """An opened capture, the rotation of its metadata and whether OpenCV applies it itself."""
    if not path.is_file():
        raise InputError("video file does not exist" if not path.exists() else "is not a file", path)
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # no warning beside our own message
    try:
        capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if not capture.isOpened():
        capture.release()
        raise InputError("not a readable video: OpenCV's FFmpeg backend cannot open it (unknown format, "
                         "truncated or damaged file)", path)
    rotation = int(round(capture.get(cv2.CAP_PROP_ORIENTATION_META) or 0)) % 360
    auto = bool(capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)) and bool(capture.get(cv2.CAP_PROP_ORIENTATION_AUTO))
    return capture, rotation, auto


def _codec(capture: cv2.VideoCapture) -> str:
    code = int(capture.get(cv2.CAP_PROP_FOURCC) or 0)
    text = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return text.strip("\x00 ") if text.isprintable() and code else "unknown"


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """The video's :class:`VideoInfo` (its first frame decoded to learn the size as shown);
    :class:`InputError` when it cannot be opened or decodes no frame."""
    path = Path(path)
    capture, rotation, auto = _open(path)
    try:
        ok, frame = capture.read()
        if not ok or frame is None:
            raise InputError("not a readable video: no frame decodes", path)
        frame = _shown(frame, rotation, auto)
        rotated_by = "none" if rotation == 0 else ("opencv" if auto else "m3vsnet")
        return VideoInfo(str(path), frame.shape[1], frame.shape[0], float(capture.get(cv2.CAP_PROP_FPS) or 0.0),
                         max(0, int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)), rotation, rotated_by,
                         _codec(capture))
    finally:
        capture.release()


def _shown(frame: np.ndarray, rotation: int, auto: bool) -> np.ndarray:
    """The frame as a player shows it: turned by the metadata's rotation unless OpenCV did it already."""
    if auto or rotation not in _ROTATIONS:
        return frame
    return cv2.rotate(frame, _ROTATIONS[rotation])


def iter_frames(path: str | os.PathLike, info: VideoInfo | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, BGR frame)`` for every frame that decodes, in order, as shown (rotation applied), one at a
    time.  A frame of another size than the first is an :class:`InputError` (a damaged stream)."""
    path = Path(path)
    info = info or probe_video(path)
    capture, rotation, auto = _open(path)
    try:
        index = 0
        while True:
            ok, frame = capture.read()
            if not ok or frame is None:
                return
            frame = _shown(frame, rotation, auto)
            if frame.shape[:2] != (info.height, info.width):
                raise InputError(f"frame {index} is {frame.shape[1]}x{frame.shape[0]}, the video "
                                 f"{info.width}x{info.height}: a damaged stream", path)
            yield index, frame
            index += 1
    finally:
        capture.release()


def check_complete(info: VideoInfo, decoded: int) -> None:
    """:class:`InputError` when fewer frames decoded than the container declares (a truncated or damaged
    file), beyond the slack of containers that estimate their count."""
    missing = info.declared_frames - decoded
    if missing > max(TRUNCATION_SLACK, TRUNCATION_SHARE * info.declared_frames):
        raise InputError(f"truncated or damaged video: only {decoded} of its {info.declared_frames} frames decode "
                         f"(decoding stops at frame {decoded}, {decoded / info.fps if info.fps else 0:.2f} s)",
                         info.path)


def write_frames(path: str | os.PathLike, indices: list[int], out_dir: Path, info: VideoInfo,
                 progress: bool = True) -> list[Path]:
    """Decode the video again and write the frames ``indices`` (sorted) to ``out_dir/{index:06d}.png``
    (lossless: a video's frames are compressed once already), atomically, one at a time; returns the files.  :class:`InputError` when one of them no longer decodes."""
    from tqdm import tqdm

    from m3vsnet.runtime.formats.images import write_image

    wanted = sorted(set(indices))
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    bar = tqdm(total=len(wanted), desc="keyframes", unit="frame", disable=not progress, leave=False)
    try:
        for index, frame in iter_frames(path, info):
            if len(written) == len(wanted):
                break
            if index == wanted[len(written)]:
                target = out_dir / frame_name(index)
                write_image(target, frame[..., ::-1])
                written.append(target)
                bar.update()
    finally:
        bar.close()
    if len(written) < len(wanted):
        raise InputError(f"frame {wanted[len(written)]} decoded before but not now: the video changed or "
                         f"decodes unreliably", path)
    return written


def video_fingerprint(path: str | os.PathLike) -> dict:
    """``{"size", "mtime_ns", "blake2b"}`` of the video file, in the form of the run records' input
    fingerprints (:mod:`m3vsnet.runtime.runs.fingerprint`, a room this one does not import)."""
    import hashlib

    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        info = os.fstat(handle.fileno())
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return {"size": info.st_size, "mtime_ns": info.st_mtime_ns, "blake2b": digest.hexdigest()}


def frame_name(index: int) -> str:
    """The file name of frame ``index`` in a keyframe folder (names sort in time order)."""
    return f"{index:06d}.png"
