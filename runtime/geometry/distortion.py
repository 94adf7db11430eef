"""Undistortion of a camera of OpenCV's standard model (``k1 k2 p1 p2 [k3]``) to a pinhole camera of the
same image size, with OpenCV: the new K is ``getOptimalNewCameraMatrix``'s for ``alpha`` (0: only valid
pixels, no black border; 1: every source pixel kept), the image is resampled bilinearly through
``initUndistortRectifyMap``.  Intrinsics are in the project's pixel convention
(:mod:`m3vsnet.runtime.geometry.cameras`).  COLMAP cameras go through
:class:`m3vsnet.runtime.sources.undistort.Undistortion`, which does the same for its standard models."""

from __future__ import annotations

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError


class PinholeUndistortion:
    """Bring images of a ``(width, height)`` camera with intrinsics ``intrinsic`` and OpenCV distortion
    ``coefficients`` to the pinhole camera :attr:`new_intrinsic`; all-zero coefficients pass images through."""

    def __init__(self, intrinsic: np.ndarray, coefficients, size: tuple[int, int], alpha: float = 0.0) -> None:
        self.intrinsic = np.asarray(intrinsic, dtype=np.float64).reshape(3, 3)
        self.coefficients = np.asarray(coefficients, dtype=np.float64).ravel()
        self.size = (int(size[0]), int(size[1]))
        self.identity = not np.any(self.coefficients)
        if self.identity:
            self.new_intrinsic = self.intrinsic.copy()
        else:
            new_k, _ = cv2.getOptimalNewCameraMatrix(self.intrinsic, self.coefficients, self.size, alpha, self.size)
            self.new_intrinsic = np.asarray(new_k, dtype=np.float64)
        new_k = self.new_intrinsic
        if not np.all(np.isfinite(new_k)) or new_k[0, 0] <= 0 or new_k[1, 1] <= 0:
            raise InputError(f"the distortion {self.coefficients.tolist()} cannot be undone into a pinhole camera")
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 ``(H, W)``: where in the distorted image each new pixel samples."""
        if self._maps is None:
            self._maps = cv2.initUndistortRectifyMap(self.intrinsic, self.coefficients, None, self.new_intrinsic,
                                                     self.size, cv2.CV_32FC1)
        return self._maps

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """The undistorted image (bilinear; pixels from outside the source are black)."""
        if self.identity:
            return image
        height, width = image.shape[:2]
        if (width, height) != self.size:
            raise InputError(f"the image is {width}x{height} but its camera is {self.size[0]}x{self.size[1]}")
        map_x, map_y = self.maps()
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
