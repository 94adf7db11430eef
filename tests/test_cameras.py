"""Camera operations: a world point's projection moves exactly as the image content does."""

from __future__ import annotations

import numpy as np
import pytest

from m3vsnet.runtime.geometry.cameras import (Camera, crop_camera, depth_map_camera, relative_projections, resize_camera,
                                              scale_camera)
from m3vsnet.runtime.geometry.preprocess import crop_view, fit_max_side, network_size, prepare_view, resize_view, to_multiple

WIDTH, HEIGHT = 128, 96
SIGMA = 2.5


def camera(yaw_deg: float = 10.0, shift=(0.3, -0.2, 4.0)) -> Camera:
    a = np.radians(yaw_deg)
    ext = np.eye(4)
    ext[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    ext[:3, 3] = shift
    k = np.array([[110.0, 0.0, 61.3], [0.0, 104.0, 49.7], [0.0, 0.0, 1.0]])
    return Camera(ext, k, 2.0, 0.05, 64, 5.15)


def world_point(cam: Camera, pixel=(52.37, 41.81), depth: float = 3.7) -> np.ndarray:
    return cam.unproject(np.array(pixel), np.array(depth))


def blob_image(cam: Camera, point: np.ndarray, size=(WIDTH, HEIGHT)) -> np.ndarray:
    """A Gaussian blob (RGB uint16-range float image) centred on the projection of ``point``."""
    (u, v), _ = cam.project(point)
    gx, gy = np.meshgrid(np.arange(size[0]), np.arange(size[1]))
    blob = 250.0 * np.exp(-((gx - u) ** 2 + (gy - v) ** 2) / (2 * SIGMA ** 2))
    return np.repeat(blob[..., None], 3, axis=2).astype(np.float32)


def centroid(image: np.ndarray) -> np.ndarray:
    weight = image[..., 0].astype(np.float64)
    weight = np.where(weight > 1e-3 * weight.max(), weight, 0)
    gy, gx = np.mgrid[:image.shape[0], :image.shape[1]]
    return np.array([(weight * gx).sum(), (weight * gy).sum()]) / weight.sum()


def projected(cam: Camera, point: np.ndarray) -> np.ndarray:
    return cam.project(point)[0]


def test_project_unproject_round_trip():
    cam = camera()
    pixels = np.array([[0.0, 0.0], [127.0, 95.0], [40.5, 70.25]])
    depths = np.array([2.0, 3.0, 4.5])
    points = cam.unproject(pixels, depths)
    back, depth = cam.project(points)
    np.testing.assert_allclose(back, pixels, atol=1e-9)
    np.testing.assert_allclose(depth, depths, atol=1e-9)
    np.testing.assert_allclose(cam.project(cam.center + cam.rotation[2])[1], 1.0)  # optical axis, unit depth


def test_blob_centroid_is_the_projection():
    cam = camera()
    point = world_point(cam)
    np.testing.assert_allclose(centroid(blob_image(cam, point)), projected(cam, point), atol=1e-3)


@pytest.mark.parametrize("sx,sy", [(2.0, 2.0), (0.5, 0.25), (1.7, 0.6)])
def test_scale_camera_scales_pixels(sx, sy):
    cam, point = camera(), world_point(camera())
    scaled = scale_camera(cam, sx, sy)
    np.testing.assert_allclose(projected(scaled, point), projected(cam, point) * [sx, sy], atol=1e-9)
    assert scaled.project(point)[1] == pytest.approx(cam.project(point)[1])  # depth unchanged


@pytest.mark.parametrize("size", [(64, 48), (45, 70), (200, 150), (96, 96)])
def test_resize_view_moves_the_point_with_the_image(size):
    cam = camera()
    point = world_point(cam)
    image, new_cam = resize_view(blob_image(cam, point), cam, *size)
    assert image.shape[:2] == (size[1], size[0])
    np.testing.assert_allclose(centroid(image), projected(new_cam, point), atol=0.03)
    # the OpenCV pixel-area alignment: u' = s (u + 0.5) - 0.5
    s = np.array(size) / [WIDTH, HEIGHT]
    np.testing.assert_allclose(projected(new_cam, point), s * (projected(cam, point) + 0.5) - 0.5, atol=1e-9)
    np.testing.assert_allclose(new_cam.intrinsic, resize_camera(cam, *s).intrinsic)


def test_crop_moves_the_point_by_the_offset_and_keeps_pixels():
    cam = camera()
    point = world_point(cam, pixel=(52.0, 41.0))  # on a pixel centre: the value can be compared
    image = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    cropped, new_cam = crop_view(image, cam, 17, 9, 60, 50)
    u, v = np.round(projected(new_cam, point)).astype(int)
    np.testing.assert_allclose(projected(new_cam, point), [52.0 - 17, 41.0 - 9], atol=1e-9)
    np.testing.assert_array_equal(cropped[v, u], image[41, 52])
    np.testing.assert_allclose(crop_camera(cam, 17, 9).intrinsic, new_cam.intrinsic)
    with pytest.raises(ValueError):
        crop_view(image, cam, 100, 0, 60, 50)


def test_fit_max_side():
    cam = camera()
    point = world_point(cam)
    image, new_cam = fit_max_side(blob_image(cam, point), cam, 80)
    assert image.shape[:2] == (60, 80)
    np.testing.assert_allclose(centroid(image), projected(new_cam, point), atol=0.03)
    same, same_cam = fit_max_side(image, new_cam, 500)  # never grows
    assert same is image and same_cam is new_cam


def test_to_multiple_by_crop_is_exact():
    cam = camera()
    point = world_point(cam, pixel=(52.0, 41.0))
    image = np.random.default_rng(1).integers(0, 256, (70, 100, 3), dtype=np.uint8)
    out, new_cam = to_multiple(image, cam, 32, mode="crop")
    assert out.shape[:2] == (64, 96)
    u, v = np.round(projected(new_cam, point)).astype(int)
    np.testing.assert_allclose(projected(new_cam, point), [52.0 - 2, 41.0 - 3], atol=1e-9)  # (100-96)/2, (70-64)/2
    np.testing.assert_array_equal(out[v, u], image[41, 52])


def test_to_multiple_by_resize_follows_the_content():
    cam = camera()
    point = world_point(cam)
    image = blob_image(cam, point, size=(110, 75))
    out, new_cam = to_multiple(image, cam, 32, mode="resize")
    assert out.shape[:2] == (64, 96)
    np.testing.assert_allclose(centroid(out), projected(new_cam, point), atol=0.03)
    with pytest.raises(ValueError):
        to_multiple(image[:20, :20], cam, 32, mode="crop")


@pytest.mark.parametrize("mode", ["crop", "resize"])
@pytest.mark.parametrize("size", [(64, 64), (96, 32), (160, 128)])
def test_prepare_view(mode, size):
    cam = camera()
    point = world_point(cam)
    out, new_cam = prepare_view(blob_image(cam, point), cam, *size, mode=mode)
    assert out.shape[:2] == (size[1], size[0])
    np.testing.assert_allclose(centroid(out), projected(new_cam, point), atol=0.03)


def test_depth_map_camera_is_the_stride_4_grid():
    cam = camera()
    point = world_point(cam, pixel=(52.0, 40.0))  # input pixel (52, 40) = depth-map pixel (13, 10)
    image = np.random.default_rng(2).integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)
    quarter = depth_map_camera(cam)
    np.testing.assert_allclose(projected(quarter, point), [13.0, 10.0], atol=1e-9)
    assert image[::4, ::4][10, 13] == image[40, 52]
    other = world_point(cam, pixel=(7.3, 91.6), depth=2.2)
    np.testing.assert_allclose(projected(quarter, other), projected(cam, other) / 4, atol=1e-9)


def test_relative_projections_map_reference_pixels_to_sources():
    ref, src = camera(0.0), camera(15.0, shift=(-0.4, 0.1, 4.2))
    point = world_point(ref)
    (u, v), z = ref.project(point)
    mats = relative_projections(depth_map_camera(ref), [depth_map_camera(src)])
    assert mats.shape == (1, 4, 4) and mats.dtype == np.float32
    uz = mats[0].astype(np.float64) @ [u / 4 * z, v / 4 * z, z, 1.0]
    (su, sv), sz = depth_map_camera(src).project(point)
    np.testing.assert_allclose(uz[:3] / uz[2], [su, sv, 1.0], atol=1e-4)
    assert uz[2] == pytest.approx(sz, rel=1e-5)


def test_network_size():
    assert network_size(640, 512) == (640, 512)
    assert network_size(1600, 1200, max_side=1000) == (992, 736)
    assert network_size(20, 20) == (32, 32)
