"""training/geometry.py against analytic projections (runtime.geometry.cameras.Camera)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, relative_projections as np_relative_projections
from m3vsnet.training import geometry


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return rz @ rx @ ry


def look_camera(center: np.ndarray, rot: np.ndarray, k: np.ndarray) -> Camera:
    """Camera at world position ``center`` with world-to-camera rotation ``rot``."""
    ext = np.eye(4)
    ext[:3, :3] = rot
    ext[:3, 3] = -rot @ center
    return Camera(ext, k, 425.0, 2.5, 192)


K_FULL = np.array([[290.0, 0.0, 127.3], [0.0, 288.0, 95.6], [0.0, 0.0, 1.0]])   # a 256x192 image


@pytest.fixture
def rig() -> tuple[Camera, Camera]:
    ref = look_camera(np.array([10.0, -5.0, -30.0]), rotation(3, -2, 1), K_FULL)
    src = look_camera(np.array([90.0, 15.0, -10.0]), rotation(-8, 3, -2), K_FULL @ np.diag([1.02, 0.99, 1.0]))
    return ref, src


def coordinate_image(height: int, width: int) -> torch.Tensor:
    """(1, 2, H, W) image whose values are its own pixel coordinates (u, v): bilinear sampling is exact."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    return torch.stack([u, v]).unsqueeze(0)


def test_homography_warp_matches_analytic_projection(rig):
    ref, src = [depth_map_camera(c) for c in rig]          # 64x48 grid
    width, height = 64, 48
    depths = np.array([300.0, 520.0, 800.0, 1400.0])
    proj = torch.from_numpy(np_relative_projections(ref, [src]).astype(np.float64))
    warped = geometry.homography_warp(coordinate_image(height, width), proj, torch.from_numpy(depths)[None])
    uu, vv = np.meshgrid(np.arange(width), np.arange(height))
    pixels = np.stack([uu, vv], -1).astype(np.float64)
    compared = 0
    for index, depth in enumerate(depths):
        world = ref.unproject(pixels, np.full(pixels.shape[:2], depth))
        expected, z = src.project(world)
        inside = (z > 0) & (expected[..., 0] >= 0) & (expected[..., 0] <= width - 1) \
            & (expected[..., 1] >= 0) & (expected[..., 1] <= height - 1)
        got = warped[0, :, index].permute(1, 2, 0).numpy()
        assert inside.sum() > 100
        err = np.abs(got[inside] - expected[inside]).max()
        assert err < 0.01, f"depth {depth}: {err} px"
        # outside the source image the sample is zero (zeros padding), never a wrapped value
        far_outside = (expected[..., 0] < -1) | (expected[..., 0] > width) | (expected[..., 1] < -1) \
            | (expected[..., 1] > height)
        assert np.all(got[far_outside] == 0)
        compared += inside.sum()
    assert compared > 2000


def test_points_behind_the_source_camera_sample_nothing():
    k = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    ref = look_camera(np.zeros(3), np.eye(3), k)
    src = look_camera(np.array([0.0, 0.0, 600.0]), np.eye(3), k)    # 600 in front of ref, same direction
    proj = torch.from_numpy(np_relative_projections(ref, [src]).astype(np.float64))
    ones = torch.ones(1, 1, 24, 32, dtype=torch.float64)
    warped = geometry.homography_warp(ones, proj, torch.tensor([[400.0, 900.0]], dtype=torch.float64))
    # depth 400 is 200 behind the source: a naive division would land near the image centre
    assert torch.all(warped[0, 0, 0] == 0)
    assert warped[0, 0, 1, 12, 16] == 1.0
    sampled, mask = geometry.warp_by_depth(ones, torch.full((1, 24, 32), 400.0, dtype=torch.float64), proj)
    assert torch.all(mask == 0) and torch.all(sampled == 0)


def test_warp_by_depth_follows_a_tilted_plane_and_masks_out_of_view(rig):
    ref, src = [depth_map_camera(c) for c in rig]
    width, height = 64, 48
    uu, vv = np.meshgrid(np.arange(width), np.arange(height))
    depth = 500.0 + 3.0 * uu - 2.0 * vv                          # a slanted surface in the reference
    pixels = np.stack([uu, vv], -1).astype(np.float64)
    expected, z = src.project(ref.unproject(pixels, depth))
    proj = torch.from_numpy(np_relative_projections(ref, [src]).astype(np.float64))
    warped, mask = geometry.warp_by_depth(coordinate_image(height, width), torch.from_numpy(depth)[None], proj)
    inside = (z > 0) & (expected[..., 0] >= 0) & (expected[..., 0] <= width - 1) \
        & (expected[..., 1] >= 0) & (expected[..., 1] <= height - 1)
    got = warped[0].permute(1, 2, 0).numpy()
    assert 200 < inside.sum() < inside.size            # part of the view leaves the source image
    np.testing.assert_array_equal(mask[0, 0].numpy().astype(bool), inside)
    assert np.abs(got[inside] - expected[inside]).max() < 0.01


def test_network_inputs_agree_with_runtime_relative_projections(rig):
    ref, src = rig
    third = look_camera(np.array([-60.0, 5.0, -20.0]), rotation(6, 1, 0), K_FULL)
    cams = [ref, src, third]
    intr = torch.from_numpy(np.stack([c.intrinsic for c in cams])).float()[None]
    extr = torch.from_numpy(np.stack([c.extrinsic for c in cams])).float()[None]
    intr_before = intr.clone()
    proj, inv_k = geometry.network_inputs(intr, extr)
    expected = np_relative_projections(depth_map_camera(ref), [depth_map_camera(c) for c in cams[1:]])
    assert proj.shape == (1, 2, 4, 4) and inv_k.shape == (1, 3, 3)
    np.testing.assert_allclose(proj[0].numpy(), expected, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(inv_k[0].numpy(), np.linalg.inv(depth_map_camera(ref).intrinsic), rtol=1e-6)
    assert torch.equal(intr, intr_before)                 # inputs never modified


def test_pooled_grid_intrinsics_match_real_pooling():
    """K of a 2^k-pooled grid predicts where its pixels really are (a pooled ramp of input u)."""
    k = torch.tensor([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
    ramp_u = coordinate_image(64, 80)[:, :1].float()
    for factor in (2, 4, 8):
        pooled = torch.nn.functional.avg_pool2d(ramp_u, factor)     # value = input u of the pixel's centre
        k_small = geometry.scale_intrinsics(k, float(factor), pooled=True)
        # a ray through input pixel u maps to grid pixel (u - cx)/fx * fx_s + cx_s
        u_grid = (pooled[0, 0, 0] - k[0, 2]) / k[0, 0] * k_small[0, 0] + k_small[0, 2]
        torch.testing.assert_close(u_grid, torch.arange(pooled.shape[-1], dtype=torch.float32), atol=1e-4, rtol=0)
    k_conv = geometry.scale_intrinsics(k, 4.0)
    assert torch.allclose(k_conv[:2], k[:2] / 4) and torch.equal(k[0], torch.tensor([100.0, 0.0, 40.0]))


def test_depth_grid_subsampling_and_resampling_keep_the_grid_convention():
    ramp = coordinate_image(64, 96).float()
    small = geometry.downsample_to_depth_grid(ramp, 4)
    assert small.shape == (1, 2, 16, 24)
    # interior pixels: the value is the input coordinate 4 i (box centred on it)
    torch.testing.assert_close(small[0, 0, 4, 1:-1], 4.0 * torch.arange(1, 23, dtype=torch.float32))
    torch.testing.assert_close(small[0, 1, 1:-1, 5], 4.0 * torch.arange(1, 15, dtype=torch.float32))
    # depth grid (pixel i at 4 i) -> pooled 1/8 grid (pixel j at 8 j + 3.5): values follow
    depth_grid = ramp[:, :, ::4, ::4]
    level = geometry.resample_to_grid(depth_grid, 4, 0.0, 8, 3.5, 8, 12)
    torch.testing.assert_close(level[0, 0, 2, :-1], 8.0 * torch.arange(11, dtype=torch.float32) + 3.5)


def test_normalisation_round_trip():
    images = torch.rand(2, 3, 3, 8, 8)
    out = geometry.normalise_images(images)
    torch.testing.assert_close(out[0, 0, 1], (images[0, 0, 1] - 0.456) / 0.224)
    torch.testing.assert_close(geometry.denormalise_images(out), images)


def test_network_inputs_rejects_bad_shapes():
    with pytest.raises(ValueError):
        geometry.network_inputs(torch.eye(3).expand(1, 1, 3, 3), torch.eye(4).expand(1, 1, 4, 4))
    with pytest.raises(ValueError):
        geometry.network_inputs(torch.eye(3).expand(1, 2, 3, 3), torch.eye(4).expand(1, 3, 4, 4))
