"""Fusion's optimised paths against straightforward ones on the small analytic scene.

The fusion speed work (reused filter buffers, projections inverted once per view, a uint8
agreement counter, JPEG decoded straight to RGB, normals gathered from a zero-bordered map, PLY
records interleaved with cv2.merge) must not change a bit of the output; each is checked here
against a plain way of computing the same thing.
"""

from __future__ import annotations

from dataclasses import fields

import cv2
import numpy as np
import pytest

from conftest_fusion import write_analytic_run
from m3vsnet.fusion import colors, consistency, geometry
from m3vsnet.fusion.consistency import FilterWorkspace, ProjectedCamera, filter_depth_map
from m3vsnet.fusion.colors import read_image_reduced
from m3vsnet.fusion.geometry import depth_normals
from m3vsnet.fusion.loading import load_run
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.formats.pairfile import select_sources
from m3vsnet.runtime.formats.ply import PointCloud, write_ply

SOURCES = 7


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory):
    return write_analytic_run(tmp_path_factory.mktemp("noisy_fast"), num_views=8, num_sources=SOURCES,
                              noise_std=0.3, outlier_fraction=0.05, low_confidence=True, seed=5,
                              image_suffix=".jpg", gt_points=False)


def filter_all(views, pairs, options, cameras, workspace=None, order=None):
    """Every view filtered against its sources, ``cameras`` mapping a view to what the filter is given."""
    results = {}
    for ref_id in order or sorted(views):
        ref = views[ref_id]
        sources = select_sources(pairs, ref_id, options.num_sources, set(views))
        results[ref_id] = filter_depth_map(ref.depth, cameras[ref_id], [(views[s].depth, cameras[s]) for s in sources],
                                           ref.confidence, options.photometric, options.geo_pixel, options.geo_depth,
                                           options.geo_views, workspace=workspace)
    return results


def assert_same_results(first, second):
    assert first.keys() == second.keys()
    for view_id in first:
        for field in fields(first[view_id]):
            a, b = getattr(first[view_id], field.name), getattr(second[view_id], field.name)
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and a.shape == b.shape, (view_id, field.name)
                assert np.array_equal(a.view(np.uint8), b.view(np.uint8)), (view_id, field.name)  # bit for bit
            else:
                assert a == b, (view_id, field.name)


def test_filter_workspace_projections_and_counter_change_nothing(noisy_run, monkeypatch):
    options = FusionOptions(num_sources=SOURCES)
    views, pairs = load_run(noisy_run.root, options)
    plain = filter_all(views, pairs, options, {i: v.camera for i, v in views.items()})
    projected = {i: ProjectedCamera.of(v.camera) for i, v in views.items()}
    assert ProjectedCamera.of(projected[0]) is projected[0]
    assert np.allclose(projected[0].projection @ projected[0].inverse, np.eye(4), atol=1e-9)
    # One workspace for every view, visited so that the candidate count goes up and down (a buffer
    # left from a larger view must not leak into a smaller one, nor a smaller one's limit a larger one).
    counts = {i: r.candidate_index.size for i, r in plain.items()}
    order = sorted(views, key=lambda i: counts[i])
    order = order[len(order) // 2:] + order[:len(order) // 2][::-1]
    shared = FilterWorkspace()
    assert_same_results(plain, filter_all(views, pairs, options, projected, workspace=shared, order=order))
    assert_same_results(plain, filter_all(views, pairs, options, projected, workspace=shared))
    # The int16 counter (taken for 256 sources or more) counts like the uint8 one.
    monkeypatch.setattr(consistency, "_count_dtype", lambda sources: np.int16)
    assert_same_results(plain, filter_all(views, pairs, options, projected, workspace=FilterWorkspace()))
    assert sum(int(r.kept_index.size) for r in plain.values()) > 10000


def test_workspace_buffers_grow_and_are_reused():
    workspace = FilterWorkspace()
    small = workspace.take("a", (2, 8), np.float32)
    again = workspace.take("a", (3, 4), np.float32)
    assert np.shares_memory(small, again) and again.flags.c_contiguous
    large = workspace.take("a", (4, 100), np.float32)
    assert large.shape == (4, 100) and not np.shares_memory(small, large)
    assert workspace.take("a", (2, 2), bool).dtype == bool  # another dtype: its own buffer


def straightforward_normals(depth: np.ndarray, camera, pixels) -> np.ndarray:
    """The documented rule pixel by pixel in float64: central, one-sided or no depth difference to
    neighbours on the same surface, the tangents dP/du and dP/dv of P = d K^-1 (u, v, 1) crossed,
    turned toward the camera and into the world frame."""
    height, width = depth.shape
    inv_k = np.linalg.inv(camera.intrinsic)

    def same_surface(a, b):
        return np.isfinite(b) and b > 0 and abs(b - a) < geometry.NORMAL_DEPTH_STEP * min(a, b)

    def derivative(row, col, d_row, d_col):
        center, steps = float(depth[row, col]), []
        for sign in (1, -1):
            r, c = row + sign * d_row, col + sign * d_col
            if 0 <= r < height and 0 <= c < width and same_surface(center, float(depth[r, c])):
                steps.append(sign * (float(depth[r, c]) - center))
        return sum(steps) / len(steps) if steps else 0.0

    normals = []
    for row, col in pixels:
        d = float(depth[row, col])
        ray = inv_k @ np.array([col, row, 1.0])
        tangent_u = derivative(row, col, 0, 1) * ray + d * inv_k[:, 0]
        tangent_v = derivative(row, col, 1, 0) * ray + d * inv_k[:, 1]
        normal = -np.cross(tangent_u, tangent_v)
        normals.append(camera.rotation.T @ (normal / np.linalg.norm(normal)))
    return np.array(normals)


def test_normals_against_a_pixel_by_pixel_computation(noisy_run):
    camera = noisy_run.depth_cameras[2]
    depth = noisy_run.depth[2].astype(np.float32).copy()
    height, width = depth.shape
    depth[10:14, 20:30] = 0          # a hole
    depth[30, 40] = np.nan           # a non-finite pixel
    rng = np.random.default_rng(0)
    rows = np.concatenate([rng.integers(0, height, 400), [0, 0, height - 1, height - 1, 9, 14, 12]])
    cols = np.concatenate([rng.integers(0, width, 400), [0, width - 1, 0, width - 1, 25, 25, 19]])
    valid = np.isfinite(depth[rows, cols]) & (depth[rows, cols] > 0)
    rows, cols = rows[valid], cols[valid]
    fast = depth_normals(depth, camera, rows, cols)
    np.testing.assert_allclose(fast, straightforward_normals(depth, camera, zip(rows, cols)), atol=2e-5)
    # At chosen pixels the same bits as over the whole map, and written into a given array alike.
    whole = depth_normals(depth, camera).reshape(height, width, 3)
    assert np.array_equal(fast.view(np.uint32), whole[rows, cols].view(np.uint32))
    out = np.empty_like(fast)
    assert depth_normals(depth, camera, rows, cols, out=out) is out
    assert np.array_equal(out.view(np.uint32), fast.view(np.uint32))


@pytest.mark.parametrize("rgb_decoder", [True, False])
def test_reduced_jpeg_decode_is_the_image_in_rgb(noisy_run, monkeypatch, rgb_decoder):
    """Decoded straight to RGB (OpenCV 4.11+) or as BGR reversed: the same pixels, as the full decode's order."""
    if not rgb_decoder:
        monkeypatch.setattr(colors, "_IMREAD_RGB", None)
    path = noisy_run.root / "images" / "00000001.jpg"
    image, factor = read_image_reduced(path, 4.0)
    bgr = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_REDUCED_COLOR_4 | cv2.IMREAD_IGNORE_ORIENTATION)
    assert factor == 4 and image.flags.c_contiguous and image.dtype == np.uint8
    assert np.array_equal(image, bgr[..., ::-1])
    assert image.shape[:2] == noisy_run.depth[1].shape


@pytest.mark.parametrize("with_normals,with_colors", [(True, True), (True, False), (False, True), (False, False)])
def test_ply_records_equal_field_by_field_records(tmp_path, monkeypatch, with_normals, with_colors):
    """write_ply's interleaved blocks (7 of them, the last short) against records filled field by field."""
    from plyfile import PlyData, PlyElement

    from m3vsnet.runtime.formats import ply
    monkeypatch.setattr(ply, "_WRITE_BLOCK", 16)
    rng = np.random.default_rng(4)
    count = 100
    cloud = PointCloud(rng.normal(size=(count, 3)), rng.normal(size=(count, 3)) if with_normals else None,
                       rng.integers(0, 256, (count, 3)) if with_colors else None)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if with_normals else []) + (["red", "green", "blue"] if with_colors else [])
    vertex = np.empty(count, [(name, "u1" if name in ("red", "green", "blue") else "<f4") for name in names])
    for axis, name in enumerate("xyz"):
        vertex[name] = cloud.points[:, axis]
        if with_normals:
            vertex["n" + name] = cloud.normals[:, axis]
    if with_colors:
        for axis, name in enumerate(("red", "green", "blue")):
            vertex[name] = cloud.colors[:, axis]
    write_ply(tmp_path / "fast.ply", cloud, comments=["c"])
    with open(tmp_path / "plain.ply", "wb") as handle:
        PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<", comments=["c"]).write(handle)
    assert (tmp_path / "fast.ply").read_bytes() == (tmp_path / "plain.ply").read_bytes()


def test_photometric_mask_with_non_finite_confidence():
    """NaN confidence is never above the threshold, +inf always, -inf never (no nan_to_num copy needed)."""
    from m3vsnet.fusion.consistency import photometric_mask

    depth = np.array([[1.0, 1.0, 1.0, 1.0, 1.0, 0.0, np.nan]], np.float32)
    confidence = np.array([[np.nan, np.inf, -np.inf, 0.9, 0.5, 0.9, 0.9]], np.float32)
    np.testing.assert_array_equal(photometric_mask(depth, confidence, 0.8),
                                  [[False, True, False, True, False, False, False]])
    np.testing.assert_array_equal(photometric_mask(depth, None, 0.8), [[True] * 5 + [False, False]])
