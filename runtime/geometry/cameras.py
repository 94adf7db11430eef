"""Pinhole cameras and how they change with the image.

Conventions (every module of the project refers to these):

* ``extrinsic`` is the 4x4 **world-to-camera** matrix ``[R | t; 0 0 0 1]``; a world point ``X``
  is at ``R @ X + t`` in the camera frame, whose z axis looks forward (depth = camera z).
* ``intrinsic`` is the 3x3 ``K`` of the image the camera belongs to, in pixels.
* Pixel ``(u, v)`` = (column, row); integer coordinates are pixel **centres**, ``(0, 0)`` is the
  centre of the top-left pixel.  ``grid_sample`` is always called with ``align_corners=True``,
  which matches this convention.
* Scaling a camera by ``(sx, sy)`` (:func:`scale_camera`) scales K's first row by ``sx`` and its
  second by ``sy`` (pixel ``u`` moves to ``sx * u``): the MVSNet convention, exact for strided
  convolutions and the camera of the 1/4 depth map (the depth map's pixel ``u`` is the input's
  pixel ``4 u``, as in ``image[::4, ::4]``).
* *Resampling* an image with OpenCV (``cv2.resize``, area or linear) aligns pixel areas instead:
  pixel ``u`` moves to ``sx * (u + 0.5) - 0.5``; :func:`resize_camera` is that camera, and the
  preprocessing uses it, so a world point stays on the same image content after a resize.
* Cropping at ``(x0, y0)`` subtracts ``x0`` from ``cx`` and ``y0`` from ``cy``.
* Depth hypotheses come from ``depth_min``, ``depth_interval``, ``depth_num`` and ``depth_max``
  (the cam file's last line), spaced linearly or uniformly in inverse depth by one rule for training
  and inference (:func:`depth_sampling_of`); see :meth:`Camera.depth_hypotheses`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.constants import DEFAULT_DEPTH_NUM, DEPTH_SCALE

#: How far (in image sizes) the principal point may lie outside its image before it is an error.
PRINCIPAL_POINT_TOLERANCE = 0.5
#: How far (a share of the image's width or height) a view's principal point may sit from where the
#: other views of the scene have theirs (relative to their images) before its image is taken not to
#: match its camera (an image resized after calibration: a half-size image puts it at the corner).
PRINCIPAL_POINT_SPREAD = 0.2
#: Where the principal point of a scene's camera must lie, as a share of its image's width and height.
CENTRAL_PART = (0.2, 0.8)
#: The range of focal lengths, in units of the image's longer side, a scene's camera may have
#: (a fisheye undistorted wide is about 0.3, a long telephoto about 10).
FOCAL_RANGE = (0.1, 100.0)
#: Largest |R R^T - I| entry accepted for a rotation.
ORTHONORMAL_TOLERANCE = 1e-3
#: Plane count a ``DEPTH_MIN DEPTH_INTERVAL`` cam line refers to when it gives no DEPTH_NUM (MVSNet's D):
#: the range it describes is ``min .. min + interval * (192 - 1)``.
REFERENCE_DEPTH_NUM = DEFAULT_DEPTH_NUM
#: How depth hypotheses are spaced over a view's range: ``auto`` = by :func:`depth_sampling_of`'s rule.
DEPTH_SAMPLINGS = ("auto", "linear", "inverse")
#: ``auto`` samples a view uniformly in inverse depth when its DEPTH_MAX / DEPTH_MIN is above this, linearly
#: otherwise (measured on real scenes with the bundled model and the plane sweep: docs/benchmarks.md,
#: "Depth sampling"; DTU's 425..935 mm, a ratio of 2.2, stays linear).
INVERSE_DEPTH_RATIO = 3.0
#: What a layout's depth range may enclose instead of the scene's surfaces (:attr:`Camera.range_bound`).
RANGE_BOUNDS = ("box", "sphere")


def depth_sampling_of(sampling: str | bool, near: float, far: float, bound: str | None = None) -> str:
    """``"linear"`` or ``"inverse"``: how a view with the depth range ``near .. far`` is sampled under
    ``sampling`` (one of :data:`DEPTH_SAMPLINGS`; ``True`` / ``False`` are ``inverse`` / ``linear``).

    ``auto`` is the rule every part of the project follows (training, inference, pseudo-labels, adaptation):
    inverse depth when ``far / near`` exceeds :data:`INVERSE_DEPTH_RATIO`.  A wide range sampled linearly
    spends most planes far away, where a plane's step moves a pixel least, and leaves the near part coarse.
    The ratio must be that of the scene's surfaces (a cam file's range, sparse points' depths): the range
    of a ``bound`` (:data:`RANGE_BOUNDS`: a NeRF box, an IDR sphere) around an object seen from outside is
    wide because the camera stands near the bound, not because the scene is deep, and is sampled linearly
    (measured: docs/benchmarks.md, "Depth sampling").
    """
    if isinstance(sampling, bool):
        return "inverse" if sampling else "linear"
    if sampling not in DEPTH_SAMPLINGS:
        raise InputError(f"depth sampling must be one of {', '.join(DEPTH_SAMPLINGS)}, not {sampling!r}")
    if sampling != "auto":
        return sampling
    if bound is not None:
        return "linear"
    return "inverse" if near > 0 and far / near > INVERSE_DEPTH_RATIO else "linear"


def describe_sampling(sampling: str | bool, cams: list["Camera"]) -> str:
    """One line on how ``sampling`` spaces the hypotheses of views with these cameras (for the log), e.g.
    ``depth sampling auto (inverse above a range ratio of 3): inverse for 30 views (DEPTH_MAX/DEPTH_MIN
    4.10-9.20)``; views whose range is a bound of the scene are named as such."""
    groups: dict[tuple[str, str | None], list[float]] = {}
    for cam in cams:
        bound = cam.range_bound if sampling == "auto" else None
        groups.setdefault((cam.depth_sampling(sampling), bound), []).append(cam.resolved_depth_max()
                                                                           / float(cam.depth_min))
    mode = depth_sampling_of(sampling, 1.0, 1.0) if isinstance(sampling, bool) else sampling
    rule = f" (inverse above a range ratio of {INVERSE_DEPTH_RATIO:g})" if mode == "auto" else ""
    parts = []
    for (kind, bound), found in sorted(groups.items(), key=lambda item: (item[0][0], item[0][1] or "")):
        span = f"{min(found):.2f}" if min(found) == max(found) else f"{min(found):.2f}-{max(found):.2f}"
        why = f"; ranges from the scene's {bound}, not its surfaces" if bound else ""
        parts.append(f"{kind} for {len(found)} view{'s' if len(found) != 1 else ''} (DEPTH_MAX/DEPTH_MIN {span}{why})")
    return f"depth sampling {mode}{rule}: " + ", ".join(parts)


@dataclass(frozen=True)
class Camera:
    """A calibrated view: extrinsic (4x4 world-to-camera), intrinsic (3x3) and its depth range.

    ``depth_num`` and ``depth_max`` are ``None`` when the cam file did not give them.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max: float | None = None
    extras: dict = field(default_factory=dict, compare=False)
    #: ``box`` or ``sphere`` (:data:`RANGE_BOUNDS`) when the layout took the depth range from a bound around
    #: the object that the camera looks at from outside, not from the surfaces (``auto`` samples it linearly,
    #: :func:`depth_sampling_of`); None: a cam file's range, sparse points' depths, or a bound the camera
    #: stands inside (the scene around it).  Cam files do not carry it.
    range_bound: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "extrinsic", np.asarray(self.extrinsic, dtype=np.float64).reshape(4, 4))
        object.__setattr__(self, "intrinsic", np.asarray(self.intrinsic, dtype=np.float64).reshape(3, 3))

    # --- geometry -------------------------------------------------------------------------
    @property
    def rotation(self) -> np.ndarray:
        return self.extrinsic[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.extrinsic[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R^T t``."""
        return -self.rotation.T @ self.translation

    @property
    def projection(self) -> np.ndarray:
        """4x4 ``[K R | K t; 0 0 0 1]``: world point to ``(u z, v z, z, 1)``."""
        proj = np.eye(4)
        proj[:3, :4] = self.intrinsic @ self.extrinsic[:3, :4]
        return proj

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points ``(..., 3)`` to pixels ``(..., 2)``; also returns their depths ``(...)``."""
        points = np.asarray(points, dtype=np.float64)
        cam = points @ self.rotation.T + self.translation
        depth = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pix = (cam @ self.intrinsic.T)[..., :2] / depth[..., None]
        return pix, depth

    def unproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` of pixels ``(..., 2)`` at the given depths ``(...)``."""
        pixels = np.asarray(pixels, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        homog = np.concatenate([pixels, np.ones_like(pixels[..., :1])], axis=-1)
        cam = (homog @ np.linalg.inv(self.intrinsic).T) * depth[..., None]
        return (cam - self.translation) @ self.rotation

    # --- depth range ----------------------------------------------------------------------
    def resolved_depth_max(self) -> float:
        """The far end of the range, one rule for training and inference: ``DEPTH_MAX`` if the cam
        file gives it, else ``DEPTH_MIN + DEPTH_INTERVAL * (planes - 1)`` with the file's
        ``DEPTH_NUM`` or, when it gives none, MVSNet's :data:`REFERENCE_DEPTH_NUM` planes."""
        if self.depth_max is not None:
            return float(self.depth_max)
        planes = self.depth_num or REFERENCE_DEPTH_NUM
        return float(self.depth_min + self.depth_interval * (planes - 1))

    def depth_sampling(self, sampling: str | bool = "auto") -> str:
        """``"linear"`` or ``"inverse"``: how :meth:`depth_hypotheses` spaces this camera's range under
        ``sampling`` (:func:`depth_sampling_of`)."""
        return depth_sampling_of(sampling, float(self.depth_min), self.resolved_depth_max(), self.range_bound)

    def depth_hypotheses(self, depth_num: int, sampling: str | bool = "auto") -> np.ndarray:
        """``depth_num`` depth hypotheses over this camera's range (float32, increasing).

        The range is ``DEPTH_MIN .. resolved_depth_max()``, whatever the model's D: a D=48 model on
        DTU's ``425 2.5`` cams spans 425..902.5 mm with 10 mm steps, as a D=192 one does with 2.5 mm.
        ``sampling`` (:data:`DEPTH_SAMPLINGS`; a bool: inverse or not) spaces them linearly or uniformly in
        inverse depth; ``auto`` picks by the range (:func:`depth_sampling_of`: inverse for wide, open scenes,
        linear where the range is a bound of the scene, :attr:`range_bound`).
        """
        if depth_num < 2:
            raise InputError(f"the number of depth hypotheses must be at least 2, not {depth_num}")
        near, far = float(self.depth_min), self.resolved_depth_max()
        if self.depth_sampling(sampling) == "inverse":
            return (1.0 / np.linspace(1.0 / near, 1.0 / far, depth_num)).astype(np.float32)
        return np.linspace(near, far, depth_num).astype(np.float32)

    # --- checks ---------------------------------------------------------------------------
    def problems(self, image_size: tuple[int, int] | None = None) -> list[str]:
        """Everything wrong with this camera, as short sentences (empty when it is valid).

        ``image_size`` is ``(width, height)`` of the image the intrinsics refer to.
        """
        found = []
        if not np.all(np.isfinite(self.extrinsic)) or not np.all(np.isfinite(self.intrinsic)):
            found.append("the extrinsic or intrinsic matrix has a non-finite number")
            return found
        rot = self.rotation
        err = np.abs(rot @ rot.T - np.eye(3)).max()
        if err > ORTHONORMAL_TOLERANCE:
            found.append(f"the extrinsic rotation is not orthonormal (|R R^T - I| = {err:.3g})")
        elif np.linalg.det(rot) < 0:
            found.append("the extrinsic rotation is a reflection (det R < 0)")
        if not np.allclose(self.extrinsic[3], [0, 0, 0, 1]):
            found.append("the extrinsic's last row is not 0 0 0 1")
        k = self.intrinsic
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            found.append(f"the focal length is not positive (fx={k[0, 0]:g}, fy={k[1, 1]:g})")
        if not np.allclose(k[2], [0, 0, 1]):
            found.append("the intrinsic's last row is not 0 0 1")
        if image_size is not None:
            width, height = image_size
            tol = PRINCIPAL_POINT_TOLERANCE
            if not (-tol * width <= k[0, 2] <= (1 + tol) * width and -tol * height <= k[1, 2] <= (1 + tol) * height):
                found.append(
                    f"the principal point ({k[0, 2]:.1f}, {k[1, 2]:.1f}) is far outside the {width}x{height} image"
                )
        values = [self.depth_min, self.depth_interval] + [v for v in (self.depth_max,) if v is not None]
        if not np.all(np.isfinite(values)):
            found.append("the depth range has a non-finite number")
        elif self.depth_min <= 0:
            found.append(f"DEPTH_MIN must be positive, not {self.depth_min:g}")
        elif self.depth_max is not None and self.depth_min >= self.depth_max:
            found.append(f"DEPTH_MIN {self.depth_min:g} >= DEPTH_MAX {self.depth_max:g}")
        elif self.depth_max is None and self.depth_interval <= 0:
            found.append(f"DEPTH_INTERVAL must be positive, not {self.depth_interval:g}")
        if self.depth_num is not None and self.depth_num < 2:
            found.append(f"DEPTH_NUM must be at least 2, not {self.depth_num}")
        if not found and not self.finite_in_float32(image_size):
            found.append("the camera's numbers overflow float32, the precision the network computes in (its "
                         "projection of the depth range is not finite): are the units right?")
        return found

    def finite_in_float32(self, image_size: tuple[int, int] | None = None) -> bool:
        """Whether the network's float32 arithmetic stays finite with this camera: its matrices, and the
        world points of the image's corners at both ends of the depth range, projected back."""
        width, height = image_size if image_size is not None else (2 * self.intrinsic[0, 2], 2 * self.intrinsic[1, 2])
        corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], np.float64)
        with np.errstate(all="ignore"):
            points = np.concatenate([self.unproject(corners, np.full(4, d)) for d in
                                     (self.depth_min, self.resolved_depth_max())])
            pixels, depth = self.project(points)
            values = [self.extrinsic, self.intrinsic, self.projection, points, pixels, depth]
            return all(np.all(np.isfinite(np.asarray(v, np.float32))) for v in values)

    def scale_problems(self, image_size: tuple[int, int]) -> list[str]:
        """Why the intrinsics cannot be those of a ``(width, height)`` image (empty when they can): a
        principal point outside the central part of the image or a focal length far from its size, as
        when the cams of another resolution (a run folder's quarter-size cams) sit beside the images."""
        width, height = image_size
        k = self.intrinsic
        found = []
        low, high = CENTRAL_PART
        if not (low <= k[0, 2] / width <= high and low <= k[1, 2] / height <= high):
            found.append(f"the principal point ({k[0, 2]:.1f}, {k[1, 2]:.1f}) lies at ({k[0, 2] / width:.2f}, "
                         f"{k[1, 2] / height:.2f}) of the {width}x{height} image, outside its central part "
                         f"({low:g}..{high:g}): the camera is not of this image's size (the image does not "
                         f"match the camera)")
        focal = max(k[0, 0], k[1, 1]) / max(width, height)
        if not FOCAL_RANGE[0] <= focal <= FOCAL_RANGE[1]:
            found.append(f"the focal length {max(k[0, 0], k[1, 1]):.1f} px is {focal:.3g} times the {width}x{height} "
                         f"image's longer side (expected {FOCAL_RANGE[0]:g}..{FOCAL_RANGE[1]:g}): the camera is not "
                         f"of this image's size (the image does not match the camera)")
        return found


def look_at(center, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """World-to-camera 4x4 of a camera at ``center`` looking at ``target``.

    Camera x is ``forward x up`` (right), y is ``forward x right`` (down in the image), z is
    forward; ``roll`` turns the camera about its axis (radians).
    """
    center = np.asarray(center, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    rot = np.stack([right, down, forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rot
    extrinsic[:3, 3] = -rot @ center
    return extrinsic


# --- camera operations (each returns a new Camera) ------------------------------------------
def scale_camera(cam: Camera, sx: float, sy: float | None = None) -> Camera:
    """The camera of the image resized by ``(sx, sy)``: K's first row times ``sx``, second times ``sy``."""
    sy = sx if sy is None else sy
    k = cam.intrinsic.copy()
    k[0] *= sx
    k[1] *= sy
    return replace(cam, intrinsic=k)


def resize_camera(cam: Camera, sx: float, sy: float | None = None) -> Camera:
    """The camera of the image resampled by ``(sx, sy)`` with ``cv2.resize`` (pixel areas aligned):
    like :func:`scale_camera`, with the principal point at ``s * (c + 0.5) - 0.5``."""
    sy = sx if sy is None else sy
    k = scale_camera(cam, sx, sy).intrinsic.copy()
    k[0, 2] += 0.5 * (sx - 1.0)
    k[1, 2] += 0.5 * (sy - 1.0)
    return replace(cam, intrinsic=k)


def crop_intrinsic(intrinsic: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """``K`` of the image cropped so that pixel ``(x0, y0)`` becomes ``(0, 0)`` (a new array)."""
    k = np.array(intrinsic, dtype=np.float64)
    k[0, 2] -= x0
    k[1, 2] -= y0
    return k


def crop_camera(cam: Camera, x0: float, y0: float) -> Camera:
    """The camera of the image cropped so that pixel ``(x0, y0)`` becomes ``(0, 0)``."""
    return replace(cam, intrinsic=crop_intrinsic(cam.intrinsic, x0, y0))


def depth_map_camera(cam: Camera, factor: int = DEPTH_SCALE) -> Camera:
    """The camera of the depth map the network writes, at ``1/factor`` of its input."""
    return scale_camera(cam, 1.0 / factor)


def relative_projections(ref: Camera, sources: list[Camera]) -> np.ndarray:
    """``(N-1, 4, 4)`` matrices mapping reference ``(u z, v z, z, 1)`` to each source's.

    ``src.projection @ inv(ref.projection)``: computed here in NumPy so that no matrix inverse
    is needed inside the network (ONNX has none).
    """
    ref_inv = np.linalg.inv(ref.projection)
    return np.stack([src.projection @ ref_inv for src in sources]).astype(np.float32)


def principal_point_outliers(views: dict[int, tuple[Camera, tuple[int, int]]],
                             what: str = "image") -> dict[int, str]:
    """Views whose principal point, relative to their ``what`` (image or depth map) of size
    ``(width, height)``, is far from the other views' (:data:`PRINCIPAL_POINT_SPREAD`): id -> the fault
    in words.  Needs three views or more (with fewer there is no majority to agree)."""
    if len(views) < 3:
        return {}
    relative = {i: (cam.intrinsic[0, 2] / size[0], cam.intrinsic[1, 2] / size[1]) for i, (cam, size) in views.items()}
    centre = np.median(np.array(list(relative.values())), axis=0)
    found = {}
    for i, (rx, ry) in relative.items():
        if max(abs(rx - centre[0]), abs(ry - centre[1])) > PRINCIPAL_POINT_SPREAD:
            cam, (width, height) = views[i]
            found[i] = (f"the camera's principal point ({cam.intrinsic[0, 2]:.1f}, {cam.intrinsic[1, 2]:.1f}) lies at "
                        f"({rx:.2f}, {ry:.2f}) of the {width}x{height} {what}, the other views' at ({centre[0]:.2f}, "
                        f"{centre[1]:.2f}) of theirs: the size does not match the camera (resized after calibration?)")
    return found


def decompose_projection(projection: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K, extrinsic, scale)`` of a 3x4 projection ``P = scale K [R | t]`` (OpenCV's
    ``decomposeProjectionMatrix``): K with ``K[2, 2] = 1`` and a positive diagonal, R a proper rotation,
    ``t = -R C`` with C the camera centre, ``scale`` P's own factor (negative when P was written with the
    opposite sign).  :class:`InputError` for a singular or non-finite ``P``."""
    p = np.asarray(projection, dtype=np.float64)[:3, :4]
    if not np.all(np.isfinite(p)) or abs(np.linalg.det(p[:, :3])) < 1e-300:
        raise InputError("the projection matrix is singular or has a non-finite number")
    sign = 1.0
    if np.linalg.det(p[:, :3]) < 0:  # P is defined up to scale: the sign that gives det(K R) > 0
        p, sign = -p, -1.0
    k, rot, centre = cv2.decomposeProjectionMatrix(p)[:3]
    signs = np.diag(np.sign(np.diag(k)))  # RQ leaves the diagonal's signs free: K positive, R follows
    k, rot = k @ signs, signs @ rot
    scale = k[2, 2]
    if np.linalg.det(rot) < 0:  # then k[2, 2] < 0: P = (-k22) K (-R) [...]
        rot, scale = -rot, -scale
    centre = centre[:3, 0] / centre[3, 0]
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rot
    extrinsic[:3, 3] = -rot @ centre
    return k / k[2, 2], extrinsic, float(sign * scale)
