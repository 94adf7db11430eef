"""A smooth camera path through a synthetic scene's rig, and videos rendered along it.

The path is what a person walking around the subject with a phone records: one camera (a shared pinhole
K, principal point at the image centre) sweeping the rig's azimuths about the point the rig looks at, at
about the rig's mean distance, its elevation and distance rising and falling, its aim wandering about that
point and its roll swaying.  (A camera that only circles a point it always looks at is a critical motion
for self-calibration: structure from motion cannot tell its focal length; a hand does not move so.)
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.cameras import Camera, look_at
from m3vsnet.runtime.synthetic.rendering import SyntheticScene
from m3vsnet.runtime.synthetic.rig import DEPTH_INTERVAL, DEPTH_MAX, DEPTH_MIN, DEPTH_NUM


def rig_target(scene: SyntheticScene) -> np.ndarray:
    """The point nearest (least squares) to every rig camera's optical axis: what the rig looks at."""
    lhs, rhs = np.zeros((3, 3)), np.zeros(3)
    for rig_cam in scene.rig:
        rot, trans = rig_cam.extrinsic[:3, :3], rig_cam.extrinsic[:3, 3]
        centre, axis = -rot.T @ trans, rot[2]
        projector = np.eye(3) - np.outer(axis, axis)
        lhs += projector
        rhs += projector @ centre
    return np.linalg.solve(lhs, rhs)


def camera_path(scene: SyntheticScene, num_frames: int, width: int, height: int, sweep: float = 1.0,
                wobble_deg: float = 4.0, distance_swing: float = 0.08, aim_mm: float = 30.0,
                roll_deg: float = 3.0) -> list[Camera]:
    """``num_frames`` cameras for ``width x height`` frames along the smooth path (module docstring).

    ``sweep`` is the share of the rig's azimuth span covered, centred on it; ``wobble_deg`` the elevation's
    swing, ``distance_swing`` the distance's (a share of it), ``aim_mm`` how far the aim wanders from the
    target, ``roll_deg`` the roll's swing.  Every camera carries the synthetic depth range
    (``DEPTH_MIN..DEPTH_MAX``, 192 planes)."""
    if num_frames < 2:
        raise InputError(f"a camera path needs at least 2 frames, not {num_frames}")
    target = rig_target(scene)
    offsets = np.array([-rc.extrinsic[:3, :3].T @ rc.extrinsic[:3, 3] - target for rc in scene.rig])
    distance = float(np.linalg.norm(offsets, axis=1).mean())
    azimuths = np.unwrap(np.arctan2(offsets[:, 1], offsets[:, 0]))
    elevation = float(np.arcsin(offsets[:, 2] / np.linalg.norm(offsets, axis=1)).mean())
    middle, half = (azimuths.max() + azimuths.min()) / 2, sweep * (azimuths.max() - azimuths.min()) / 2
    focal = float(np.mean([rc.focal for rc in scene.rig])) * width
    intrinsic = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    cams = []
    for t in np.linspace(0.0, 1.0, num_frames):
        azimuth = middle - half * math.cos(math.pi * t)  # eased: slow at both ends, like a hand
        el = elevation + math.radians(wobble_deg) * math.sin(2 * math.pi * t)
        direction = np.array([math.cos(el) * math.cos(azimuth), math.cos(el) * math.sin(azimuth), math.sin(el)])
        reach = distance * (1.0 + distance_swing * math.sin(3 * math.pi * t + 1.0))
        aim = target + aim_mm * np.array([math.sin(5 * math.pi * t), math.cos(4 * math.pi * t), 0.0])
        roll = math.radians(roll_deg) * math.sin(3 * math.pi * t)
        cams.append(Camera(look_at(target + reach * direction, aim, roll=roll), intrinsic.copy(), DEPTH_MIN,
                           DEPTH_INTERVAL, DEPTH_NUM, DEPTH_MAX))
    return cams


def render_path(scene: SyntheticScene, cams: list[Camera], width: int, height: int) -> Iterator[np.ndarray]:
    """The RGB frames (uint8) of ``cams``, rendered one at a time."""
    for cam in cams:
        yield scene.render(cam, width, height).rgb


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float, fourcc: str = "mp4v") -> int:
    """Write RGB uint8 frames (all of one size) with OpenCV's ``VideoWriter``, one at a time; returns the
    number written.  ``fourcc``: ``mp4v`` (MPEG-4 part 2, .mp4), ``MJPG`` (.avi), ..."""
    path = Path(path)
    writer = None
    count = 0
    try:
        for frame in frames:
            if writer is None:
                height, width = frame.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
                if not writer.isOpened():
                    raise InputError(f"OpenCV cannot write {fourcc} video", path)
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
            count += 1
    finally:
        if writer is not None:
            writer.release()
    return count
