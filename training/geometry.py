"""Differentiable multi-view geometry for the network and the loss (PyTorch).

Conventions are those of :mod:`m3vsnet.runtime.geometry.cameras`: extrinsics are world-to-camera 4x4,
integer pixel coordinates are pixel centres, ``grid_sample`` is called with
``align_corners=True``.  A *projection* ``P = [K R | K t; 0 0 0 1]`` maps a world point to
``(u z, v z, z, 1)``; a *relative projection* ``P_src @ inv(P_ref)`` maps a reference pixel
lifted to depth ``z`` (``(u z, v z, z, 1)``) to the source's ``(u' z', v' z', z', 1)``.

Camera of a smaller grid: a grid made by stride-``s`` convolutions (3x3, padding 1) keeps pixel
``i`` at input pixel ``s i``, so its K is the input K with its first two rows divided by ``s``
(:func:`scale_intrinsics`, the project's 1/4 depth-map camera).  A grid made by ``s x s`` pooling
(VGG16) has pixel ``i`` at input pixel ``s i + (s - 1) / 2``; pass ``pooled=True`` for it.

Everything here is free of data-dependent Python control flow, so the functions used by the
network trace and export to ONNX (opset 18) unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: ImageNet normalisation of the network's (and VGG16's) input, RGB images in [0, 1].
IMAGE_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGE_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
#: The depth map is at 1/DEPTH_SCALE of the network input.
DEPTH_SCALE = 4
#: Points with camera depth at or below this are behind the camera: they are sent off-image.
MIN_CAMERA_DEPTH = 1e-3
#: Normalised grid coordinate used for "off-image" (anything outside [-1, 1] samples zeros).
OFF_IMAGE = -2.0


def normalise_images(images01: torch.Tensor) -> torch.Tensor:
    """ImageNet-normalise RGB images in [0, 1] of shape ``(..., 3, H, W)``."""
    mean = images01.new_tensor(IMAGE_MEAN).view(3, 1, 1)
    std = images01.new_tensor(IMAGE_STD).view(3, 1, 1)
    return (images01 - mean) / std


def denormalise_images(images: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalise_images`: back to RGB in [0, 1] (``(..., 3, H, W)``)."""
    mean = images.new_tensor(IMAGE_MEAN).view(3, 1, 1)
    std = images.new_tensor(IMAGE_STD).view(3, 1, 1)
    return images * std + mean


# --- cameras --------------------------------------------------------------------------------
def scale_intrinsics(intrinsics: torch.Tensor, factor: float, pooled: bool = False) -> torch.Tensor:
    """K of a grid ``factor`` times smaller than the image of ``intrinsics`` (``(..., 3, 3)``).

    Returns a new tensor (the input is never modified).  ``pooled=False``: strided-convolution
    grid, pixel ``i`` at input ``factor * i`` (the project's depth-map camera).  ``pooled=True``:
    ``factor x factor`` pooling grid, pixel ``i`` at input ``factor * i + (factor - 1) / 2``.
    """
    scaled = intrinsics.clone()
    scaled[..., 0, :] = intrinsics[..., 0, :] / factor
    scaled[..., 1, :] = intrinsics[..., 1, :] / factor
    if pooled:
        shift = (factor - 1.0) / (2.0 * factor)
        scaled[..., 0, 2] = scaled[..., 0, 2] - shift
        scaled[..., 1, 2] = scaled[..., 1, 2] - shift
    return scaled


def projection_matrices(intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` projections ``[K R | K t; 0 0 0 1]`` from K ``(..., 3, 3)`` and world-to-camera ``(..., 4, 4)``."""
    proj = torch.zeros_like(extrinsics)
    proj[..., :3, :4] = intrinsics @ extrinsics[..., :3, :4]
    proj[..., 3, 3] = 1.0
    return proj


def relative_projections(intrinsics_ref: torch.Tensor, extrinsics_ref: torch.Tensor,
                         intrinsics_src: torch.Tensor, extrinsics_src: torch.Tensor) -> torch.Tensor:
    """``P_src @ inv(P_ref)`` for batched cameras; computed in float64, returned in the input dtype.

    Shapes: ``(..., 3, 3)`` / ``(..., 4, 4)``, broadcasting over the leading dimensions.  Not for
    use inside the exported network (it inverts a matrix).
    """
    dtype = extrinsics_ref.dtype
    proj_ref = projection_matrices(intrinsics_ref.double(), extrinsics_ref.double())
    proj_src = projection_matrices(intrinsics_src.double(), extrinsics_src.double())
    return (proj_src @ torch.linalg.inv(proj_ref)).to(dtype)


def network_inputs(intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                   depth_scale: int = DEPTH_SCALE) -> tuple[torch.Tensor, torch.Tensor]:
    """The camera inputs of :class:`M3VSNet` at the depth-map scale.

    ``intrinsics`` ``(B, N, 3, 3)`` of the full-resolution input images, ``extrinsics``
    ``(B, N, 4, 4)``; view 0 is the reference.  Returns ``proj_matrices`` ``(B, N-1, 4, 4)`` =
    ``P_src @ inv(P_ref)`` with the 1/``depth_scale`` K, and ``inv_intrinsics`` ``(B, 3, 3)`` of the
    reference's 1/``depth_scale`` K.  The NumPy twin is
    ``runtime.cameras.relative_projections(depth_map_camera(ref), [depth_map_camera(src), ...])``.
    """
    if intrinsics.dim() != 4 or intrinsics.shape[-2:] != (3, 3) or extrinsics.dim() != 4 \
            or extrinsics.shape[-2:] != (4, 4) or intrinsics.shape[:2] != extrinsics.shape[:2]:
        raise ValueError(f"expected intrinsics (B,N,3,3) and extrinsics (B,N,4,4), got "
                         f"{tuple(intrinsics.shape)} and {tuple(extrinsics.shape)}")
    if intrinsics.shape[1] < 2:
        raise ValueError("network_inputs needs a reference and at least one source view")
    k_small = scale_intrinsics(intrinsics, float(depth_scale))
    proj = relative_projections(k_small[:, :1], extrinsics[:, :1], k_small[:, 1:], extrinsics[:, 1:])
    inv_k = torch.linalg.inv(k_small[:, 0].double()).to(intrinsics.dtype)
    return proj, inv_k


# --- sampling -------------------------------------------------------------------------------
def pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Homogeneous pixel coordinates ``(3, H*W)``: rows u (column), v (row), 1; dtype/device of ``like``."""
    v, u = torch.meshgrid(torch.arange(height, dtype=like.dtype, device=like.device),
                          torch.arange(width, dtype=like.dtype, device=like.device), indexing="ij")
    u = u.reshape(1, -1)
    v = v.reshape(1, -1)
    return torch.cat([u, v, torch.ones_like(u)], dim=0)


def _normalised_grid(points: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera points ``(B, 3, ...)`` to a ``grid_sample`` grid ``(B, ..., 2)`` and an in-front mask.

    Points at depth <= MIN_CAMERA_DEPTH get the OFF_IMAGE coordinate, so they sample zeros.
    """
    z = points[:, 2]
    in_front = z > MIN_CAMERA_DEPTH
    safe_z = torch.where(in_front, z, torch.ones_like(z))
    u = points[:, 0] / safe_z
    v = points[:, 1] / safe_z
    gx = u / ((width - 1) / 2.0) - 1.0
    gy = v / ((height - 1) / 2.0) - 1.0
    off = torch.full_like(gx, OFF_IMAGE)
    gx = torch.where(in_front, gx, off)
    gy = torch.where(in_front, gy, off)
    return torch.stack([gx, gy], dim=-1), in_front


def homography_warp(src_features: torch.Tensor, proj: torch.Tensor, depth_values: torch.Tensor) -> torch.Tensor:
    """Warp source features onto the reference grid for D fronto-parallel depth hypotheses.

    ``src_features`` ``(B, C, H, W)`` (same grid as the reference), ``proj`` ``(B, 4, 4)`` =
    relative projection at that grid's scale, ``depth_values`` ``(B, D)``.  Returns
    ``(B, C, D, H, W)``: bilinear samples, zeros off-image and behind the source camera.
    """
    batch, channels, height, width = src_features.shape
    depth_num = depth_values.shape[1]
    rot = proj[:, :3, :3]
    trans = proj[:, :3, 3:4]
    rays = rot @ pixel_grid(height, width, src_features).unsqueeze(0)          # (B, 3, HW)
    points = rays.unsqueeze(2) * depth_values.view(batch, 1, depth_num, 1) + trans.unsqueeze(2)  # (B,3,D,HW)
    grid, _ = _normalised_grid(points, height, width)                         # (B, D, HW, 2)
    warped = F.grid_sample(src_features, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.view(batch, channels, depth_num, height, width)


def warp_by_depth(src: torch.Tensor, depth: torch.Tensor, proj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source image or feature map into the reference grid with a per-pixel depth.

    ``src`` ``(B, C, Hs, Ws)``; ``depth`` ``(B, H, W)`` of the reference grid; ``proj`` ``(B, 4, 4)``
    maps reference ``(u z, v z, z, 1)`` (reference grid's K) to source ``(u' z', v' z', z', 1)``
    (source grid's K).  Returns the warped ``(B, C, H, W)`` (zeros where invalid) and the validity
    mask ``(B, 1, H, W)`` (float; 1 where the point is in front of the source camera and lands
    inside the source image, its centres spanning ``[0, Ws-1] x [0, Hs-1]``).
    """
    batch, height, width = depth.shape
    src_h, src_w = src.shape[-2:]
    rot = proj[:, :3, :3]
    trans = proj[:, :3, 3:4]
    rays = rot @ pixel_grid(height, width, depth).unsqueeze(0)                # (B, 3, HW)
    points = rays * depth.reshape(batch, 1, -1) + trans                       # (B, 3, HW)
    grid, in_front = _normalised_grid(points.view(batch, 3, height, width), src_h, src_w)  # (B,H,W,2)
    inside = (grid[..., 0] >= -1.0) & (grid[..., 0] <= 1.0) & (grid[..., 1] >= -1.0) & (grid[..., 1] <= 1.0)
    mask = (inside & in_front).unsqueeze(1).to(src.dtype)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped * mask, mask


def resample_to_grid(values: torch.Tensor, factor_from: float, offset_from: float,
                     factor_to: float, offset_to: float, height: int, width: int) -> torch.Tensor:
    """Resample a map between two grids of the same image (bilinear, border clamped).

    A grid is described by where its pixel ``i`` lies in the full-resolution image:
    ``factor * i + offset``.  ``values`` ``(B, C, h, w)`` lives on the ``from`` grid; the result
    ``(B, C, height, width)`` on the ``to`` grid.  Used to bring the depth map to the VGG grids.
    """
    batch = values.shape[0]
    src_h, src_w = values.shape[-2:]
    ys = (torch.arange(height, dtype=values.dtype, device=values.device) * factor_to + offset_to - offset_from) / factor_from
    xs = (torch.arange(width, dtype=values.dtype, device=values.device) * factor_to + offset_to - offset_from) / factor_from
    gy = ys / ((src_h - 1) / 2.0) - 1.0
    gx = xs / ((src_w - 1) / 2.0) - 1.0
    grid_y, grid_x = torch.meshgrid(gy, gx, indexing="ij")
    grid = torch.stack([grid_x, grid_y], dim=-1).unsqueeze(0).expand(batch, height, width, 2)
    return F.grid_sample(values, grid, mode="bilinear", padding_mode="border", align_corners=True)


def downsample_to_depth_grid(images: torch.Tensor, factor: int = DEPTH_SCALE) -> torch.Tensor:
    """Anti-aliased subsampling of ``(B, C, H, W)`` onto the 1/``factor`` grid (pixel ``i`` at input ``factor i``).

    A ``(factor + 1)``-wide box centred on each kept pixel (odd, so it is centred exactly),
    matching the depth map's camera (:func:`scale_intrinsics` with ``pooled=False``).
    """
    kernel = factor + 1 if factor % 2 == 0 else factor + 2
    return F.avg_pool2d(images, kernel_size=kernel, stride=factor, padding=kernel // 2, count_include_pad=False)
