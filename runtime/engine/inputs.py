"""The network's four inputs from prepared views: normalised images, relative projections, depth
hypotheses and the depth map's inverse intrinsics (the exported model's contract, :mod:`m3vsnet.runtime.engine.model`)."""

from __future__ import annotations

import numpy as np

from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, relative_projections
from m3vsnet.runtime.geometry.constants import DEPTH_SCALE


def normalise_images(images: list[np.ndarray], mean, std) -> np.ndarray:
    """uint8 RGB ``(H, W, 3)`` images to the network input ``(1, N, 3, H, W)``: ``(x / 255 - mean) / std``."""
    stack = np.stack(images).astype(np.float32) / 255.0
    stack = (stack - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(stack.transpose(0, 3, 1, 2)[None])


def network_inputs(images: list[np.ndarray], cams: list[Camera], depth_values: np.ndarray, mean, std,
                   depth_scale: int = DEPTH_SCALE) -> dict[str, np.ndarray]:
    """The four network inputs for prepared views (reference first, all the same size)."""
    ref_map = depth_map_camera(cams[0], depth_scale)
    src_maps = [depth_map_camera(cam, depth_scale) for cam in cams[1:]]
    return {
        "images": normalise_images(images, mean, std),
        "proj_matrices": relative_projections(ref_map, src_maps)[None],
        "depth_values": np.asarray(depth_values, np.float32).reshape(1, -1),
        "inv_intrinsics": np.linalg.inv(ref_map.intrinsic).astype(np.float32)[None],
    }

