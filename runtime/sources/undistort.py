"""Undistortion of COLMAP cameras to pinhole ones (OpenCV's standard and fisheye models, and FOV and
division models in NumPy): :class:`Undistortion` maps an image of a COLMAP camera to a pinhole ``K``."""

from __future__ import annotations

import math

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.layouts.colmap import ColmapCamera


_OPENCV_STANDARD = {"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}
_OPENCV_FISHEYE = {"OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE"}
_NUMPY_MODELS = {"FOV", "SIMPLE_DIVISION", "DIVISION"}
#: Models whose images :class:`Undistortion` can bring to a pinhole camera.
UNDISTORTABLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"} | _OPENCV_STANDARD | _OPENCV_FISHEYE | _NUMPY_MODELS


def opencv_distortion(camera: ColmapCamera) -> np.ndarray:
    """OpenCV distortion coefficients of a COLMAP camera (``k1 k2 p1 p2 [k3 k4 k5 k6]`` for the
    standard model, ``k1 k2 k3 k4`` for the fisheye model)."""
    p, m = camera.params, camera.model
    if m in ("SIMPLE_PINHOLE", "PINHOLE"):
        return np.zeros(4)
    if m == "SIMPLE_RADIAL":
        return np.array([p[3], 0, 0, 0])
    if m == "RADIAL":
        return np.array([p[3], p[4], 0, 0])
    if m == "OPENCV":
        return p[4:8].copy()
    if m == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = p[4:12]
        return np.array([k1, k2, p1, p2, k3, k4, k5, k6])
    if m == "OPENCV_FISHEYE":
        return p[4:8].copy()
    if m == "SIMPLE_RADIAL_FISHEYE":
        return np.array([p[3], 0, 0, 0])
    if m == "RADIAL_FISHEYE":
        return np.array([p[3], p[4], 0, 0])
    if m in ("SIMPLE_FISHEYE", "FISHEYE"):
        return np.zeros(4)
    raise InputError(f"camera model {m} has no OpenCV distortion coefficients")


def distort_normalized(camera: ColmapCamera, xy: np.ndarray) -> np.ndarray:
    """COLMAP's forward model for the models OpenCV lacks: normalised image-plane points
    ``(..., 2)`` (``x/z, y/z``) to distorted normalised points (before ``K``)."""
    p, m = camera.params, camera.model
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    if m == "FOV":
        omega = p[4]
        if omega * omega < 1e-4:
            factor = (omega * omega * r2) / 3 - omega * omega / 12 + 1
        else:
            tan_half = math.tan(omega / 2)
            r = np.sqrt(r2)
            with np.errstate(divide="ignore", invalid="ignore"):
                factor = np.where(r2 < 1e-4, (-2 * tan_half * (4 * r2 * tan_half ** 2 - 3)) / (3 * omega),
                                  np.arctan(r * 2 * tan_half) / (r * omega))
        return np.stack([x * factor, y * factor], axis=-1)
    if m in ("SIMPLE_DIVISION", "DIVISION"):
        # COLMAP's division model maps undistorted (u, v) to distorted ones by
        # u_d = u * 2 / (1 + sqrt(1 - 4 k r^2)), the inverse of u = u_d / (1 + k r_d^2).
        k = p[3] if m == "SIMPLE_DIVISION" else p[4]
        with np.errstate(invalid="ignore", divide="ignore"):
            disc = 1 - 4 * k * r2
            factor = np.where(np.abs(k * r2) < 1e-12, 1.0, 2 / (1 + np.sqrt(np.maximum(disc, 0))))
            factor = np.where(disc < 0, np.nan, factor)
        return np.stack([x * factor, y * factor], axis=-1)
    raise InputError(f"camera model {m}: no forward model here")


class Undistortion:
    """Undistort the images of one COLMAP camera to a pinhole camera of the same size.

    ``alpha`` (0..1) picks the new ``K`` as OpenCV does: 0 keeps only valid pixels (no black
    border), 1 keeps every source pixel.  Pinhole cameras pass through unchanged.  Intrinsics
    here are in the project's pixel convention (top-left pixel centre at ``(0, 0)``).
    """

    def __init__(self, camera: ColmapCamera, alpha: float = 0.0) -> None:
        if camera.model not in UNDISTORTABLE_MODELS:
            raise InputError(f"camera {camera.camera_id}: undistortion of the {camera.model} model is not supported; "
                             f"undistort with 'colmap image_undistorter' first")
        self.camera = camera
        self.size = (camera.width, camera.height)
        self.intrinsic = camera.pinhole()
        self.intrinsic[:2, 2] -= 0.5  # COLMAP's (0.5, 0.5) pixel centre -> ours (0, 0)
        self.kind = ("pinhole" if camera.is_pinhole else "opencv" if camera.model in _OPENCV_STANDARD
                     else "fisheye" if camera.model in _OPENCV_FISHEYE else "numpy")
        self.new_intrinsic = self._new_intrinsic(alpha)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    def _new_intrinsic(self, alpha: float) -> np.ndarray:
        k = self.intrinsic
        if self.kind == "opencv":
            new_k, _ = cv2.getOptimalNewCameraMatrix(k, opencv_distortion(self.camera), self.size, alpha, self.size)
        elif self.kind == "fisheye":
            new_k = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                k, opencv_distortion(self.camera), self.size, np.eye(3), balance=alpha)
        else:
            new_k = k.copy()
        new_k = np.asarray(new_k, dtype=np.float64)
        if not np.all(np.isfinite(new_k)) or new_k[0, 0] <= 0 or new_k[1, 1] <= 0:
            raise InputError(f"camera {self.camera.camera_id}: its {self.camera.model} distortion cannot be undone "
                             f"into a pinhole camera (parameters {self.camera.params.tolist()})")
        return new_k

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 ``(H, W)``: where in the distorted image each new pixel samples."""
        if self._maps is None:
            w, h = self.size
            k, new_k = self.intrinsic, self.new_intrinsic
            if self.kind in ("opencv", "pinhole"):
                dist = opencv_distortion(self.camera)
                map_x, map_y = cv2.initUndistortRectifyMap(k, dist, None, new_k, self.size, cv2.CV_32FC1)
            elif self.kind == "fisheye":
                map_x, map_y = cv2.fisheye.initUndistortRectifyMap(
                    k, opencv_distortion(self.camera), np.eye(3), new_k, self.size, cv2.CV_32FC1)
            else:
                u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
                pix = self.distort_pixels(np.stack([u, v], axis=-1))
                map_x, map_y = pix[..., 0].astype(np.float32), pix[..., 1].astype(np.float32)
            self._maps = (map_x, map_y)
        return self._maps

    def distort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` of the undistorted image to the distorted (original) image's pixels."""
        pixels = np.asarray(pixels, dtype=np.float64)
        homog = np.concatenate([pixels, np.ones_like(pixels[..., :1])], axis=-1)
        norm = (homog @ np.linalg.inv(self.new_intrinsic).T)[..., :2]
        if self.kind == "pinhole":
            dist_norm = norm
        elif self.kind == "opencv":
            pts = np.concatenate([norm, np.ones_like(norm[..., :1])], axis=-1).reshape(-1, 1, 3)
            out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.intrinsic, opencv_distortion(self.camera))
            return out.reshape(pixels.shape)
        elif self.kind == "fisheye":
            pts = np.concatenate([norm, np.ones_like(norm[..., :1])], axis=-1).reshape(-1, 1, 3)
            out, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), self.intrinsic,
                                               opencv_distortion(self.camera))
            return out.reshape(pixels.shape)
        else:
            dist_norm = distort_normalized(self.camera, norm)
        homog = np.concatenate([dist_norm, np.ones_like(dist_norm[..., :1])], axis=-1)
        return (homog @ self.intrinsic.T)[..., :2]

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """The undistorted image (bilinear; pixels from outside the source are black)."""
        if self.kind == "pinhole":
            return image
        h, w = image.shape[:2]
        if (w, h) != self.size:
            raise InputError(f"image is {w}x{h} but its COLMAP camera {self.camera.camera_id} is "
                             f"{self.size[0]}x{self.size[1]}")
        map_x, map_y = self.maps()
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
