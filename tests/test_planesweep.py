"""The plane-sweep baseline: NCC on analytic planes, depth on synthetic scenes against exact ground truth,
the estimator interface, and ``m3vsnet infer --method planesweep``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from torchless import run_cli_without_torch

from m3vsnet.cli import main
from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
from m3vsnet.runtime.engine.estimator import DepthEstimator, Estimator
from m3vsnet.runtime.engine.planesweep import (PlaneSweepEstimator, aggregate_scores, box_mean, downsample_to_grid,
                                               plane_homography, plane_sweep, softmax_confidence, winner_take_all)
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera, relative_projections, scale_camera
from m3vsnet.runtime.synthetic import KINDS, make_synthetic_scene

GRID_W, GRID_H = 64, 48          # depth-map grid of the analytic tests
FOCAL = 80.0                     # focal length at that grid (pixels)
PLANE_DEPTH = 600.0


# --- analytic geometry -----------------------------------------------------------------------------
def camera_at(center_x: float, center_y: float, scale: float = 1.0) -> Camera:
    """A camera looking along +z from ``(center_x, center_y, 0)``, K for a ``scale`` times larger grid."""
    k = np.array([[FOCAL, 0, (GRID_W - 1) / 2], [0, FOCAL, (GRID_H - 1) / 2], [0, 0, 1]])
    extrinsic = np.eye(4)
    extrinsic[:3, 3] = [-center_x, -center_y, 0.0]
    cam = Camera(extrinsic, k, depth_min=400.0, depth_interval=20.0, depth_num=21, depth_max=800.0)
    return scale_camera(cam, scale)


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth, aperiodic pattern on the plane (mm coordinates), in [0, 1]: under ~0.8 rad per pixel of the
    grid (7.5 mm at 600 mm), so that bilinear warping reproduces it."""
    x, y = x / 3.0, y / 3.0
    value = (np.sin(0.21 * x + 0.5) + np.sin(0.17 * y - 1.0) + 0.7 * np.sin(0.11 * x + 0.13 * y)
             + 0.6 * np.sin(0.29 * x - 0.23 * y + 2.0) + 0.5 * np.sin(0.07 * x * np.cos(0.05 * y)))
    return (0.5 + value / 7.6).astype(np.float32)


def render_plane(cam: Camera, width: int, height: int, depth: float = PLANE_DEPTH) -> np.ndarray:
    """Grey image of the textured plane ``z = depth`` (world), each pixel the texture at its ray's hit."""
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    origin = cam.center
    pixels = np.stack([cols, rows], axis=-1)
    ahead = cam.unproject(pixels, np.ones_like(cols)) - origin   # rays with camera z = 1 (no rotation)
    hits = origin + ahead * (depth - origin[2]) / ahead[..., 2:3]
    return texture(hits[..., 0], hits[..., 1])


def test_homography_maps_plane_points_like_the_projection():
    ref, src = camera_at(0, 0), camera_at(30, -12)
    relative = relative_projections(ref, [src])[0]
    pix = np.array([[3.0, 5.0], [40.0, 30.0], [60.5, 2.25]])
    world = ref.unproject(pix, np.full(3, 640.0))
    expected, _ = src.project(world)
    mapped = np.c_[pix, np.ones(3)] @ plane_homography(relative, 640.0).T
    assert np.allclose(mapped[:, :2] / mapped[:, 2:], expected, atol=1e-3)


def test_ncc_is_highest_at_the_true_plane_of_a_textured_fronto_parallel_plane():
    ref, sources = camera_at(0, 0), [camera_at(100, 0), camera_at(-60, 50)]
    values = ref.depth_hypotheses(21)                     # 400, 420, ..., 800: 600 is plane 10
    true_index = int(np.argmin(np.abs(values - PLANE_DEPTH)))
    assert values[true_index] == PLANE_DEPTH
    images = [render_plane(cam, GRID_W, GRID_H) for cam in [ref] + sources]
    scores = plane_sweep(images[0], ref, images[1:], sources, values, window=5)
    seen = scores[true_index] > -1                        # some source sees the pixel's whole window
    assert seen.mean() > 0.8
    mean_score = scores[:, seen].mean(axis=1)
    assert int(np.argmax(mean_score)) == true_index
    assert mean_score[true_index] > 0.97  # photo-consistent: NCC ~ 1 at the truth (less NCC_EPSILON's damping)
    assert mean_score[true_index] - max(mean_score[true_index - 2], mean_score[true_index + 2]) > 0.02
    depth, best = winner_take_all(scores, values, refine=True)
    assert np.mean(best[seen] == true_index) > 0.97
    assert np.median(np.abs(depth[seen] - PLANE_DEPTH)) < 2.0  # below a tenth of the 20 mm plane spacing


def test_estimator_on_full_images_finds_the_plane_at_the_quarter_grid():
    """Images 4x the grid go through the estimator's downsampling; the depth map is at the 1/4 camera."""
    ref, src1, src2 = (camera_at(x, y, scale=4.0) for x, y in ((0, 0), (100, 0), (-60, 50)))
    rgb = [np.repeat((render_plane(cam, 4 * GRID_W, 4 * GRID_H) * 255).round().astype(np.uint8)[..., None], 3, axis=2)
           for cam in (ref, src1, src2)]
    est = PlaneSweepEstimator(depth_num=21, window=5)
    result = est.estimate(rgb, [ref, src1, src2])
    assert result.depth.shape == (GRID_H, GRID_W) and result.image.shape == (4 * GRID_H, 4 * GRID_W, 3)
    assert np.allclose(result.camera.intrinsic, depth_map_camera(ref).intrinsic)
    assert np.allclose(result.depth_values, np.linspace(400, 800, 21))
    inner = np.s_[6:-6, 8:-8]
    assert np.median(np.abs(result.depth[inner] - PLANE_DEPTH)) < 2.0
    assert np.mean(np.abs(result.depth[inner] - PLANE_DEPTH) < 10.0) > 0.95
    assert np.all((result.confidence >= 0) & (result.confidence <= 1))
    assert np.median(result.confidence[inner]) > 0.9


def test_aggregation_mean_best_k_and_unseen():
    scores = np.array([[[0.9, 0.2]], [[0.1, 0.4]], [[0.5, -0.6]]], np.float32)   # 3 sources, 1x2 pixels
    seen = np.array([[[True, False]], [[True, False]], [[True, False]]])
    assert np.allclose(aggregate_scores(scores, seen, None), [[0.5, -1.0]])
    assert np.allclose(aggregate_scores(scores, seen, 2), [[0.7, -1.0]])
    seen[1, 0, 1] = True
    assert np.allclose(aggregate_scores(scores, seen, 2), [[0.7, 0.4]])


def test_softmax_confidence_sharp_peak_versus_flat_cost():
    depth_num = 32
    scores = np.zeros((depth_num, 1, 2), np.float32)
    scores[10, 0, 0] = 1.0                      # one clear winner
    best = np.argmax(scores, axis=0)
    conf = softmax_confidence(scores, best, temperature=0.01)
    assert conf[0, 0] > 0.999
    assert conf[0, 1] == pytest.approx(4 / depth_num, rel=1e-5)   # flat: 4 planes of 32
    best_edge = np.array([[0, depth_num - 1]])  # windows shifted inside at both ends
    assert np.allclose(softmax_confidence(np.zeros((depth_num, 1, 2), np.float32), best_edge, 0.01), 4 / depth_num)


def test_downsampling_keeps_the_pixel_grid_of_the_quarter_camera():
    """A bright dot at input pixel (4u, 4v) stays centred on the grid pixel (u, v)."""
    image = np.zeros((64, 64, 3), np.uint8)
    image[36, 20] = 255                        # grid pixel (u=5, v=9)
    grey = downsample_to_grid(image, 4)
    assert grey.shape == (16, 16)
    assert np.unravel_index(np.argmax(grey), grey.shape) == (9, 5)
    assert grey[9, 4] == pytest.approx(grey[9, 6], rel=1e-5) and grey[8, 5] == pytest.approx(grey[10, 5], rel=1e-5)


def test_both_estimators_implement_the_estimator_base():
    """The network and the plane sweep share one base: infer_scene asks each the same things, probing nothing."""
    sweep = PlaneSweepEstimator(depth_num=16)
    assert isinstance(sweep, Estimator) and not isinstance(sweep, DepthEstimator)
    assert issubclass(DepthEstimator, Estimator)
    assert sweep.describe_run() == "" and sweep.planned_budget is None
    assert sweep.settings()["method"] == "planesweep"
    with pytest.raises(TypeError):  # the abstract methods must be given
        Estimator()


def test_bad_settings_raise_input_error():
    for kwargs in ({"window": 4}, {"depth_num": 1}, {"best_k": 0}, {"temperature": 0}, {"confidence": "x"}):
        with pytest.raises(InputError):
            PlaneSweepEstimator(**kwargs)
    est = PlaneSweepEstimator(depth_num=8)
    image = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(InputError, match="at least 2 views"):
        est.estimate([image], [camera_at(0, 0)])


# --- synthetic scenes ------------------------------------------------------------------------------
WIDTH, HEIGHT, VIEWS, DEPTH_NUM = 160, 128, 5, 48


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("planesweep")
    return {kind: make_synthetic_scene(root / kind, 1000 + i, kind, WIDTH, HEIGHT, VIEWS)
            for i, kind in enumerate(KINDS)}


@pytest.mark.parametrize("kind", KINDS)
def test_depth_is_far_closer_to_ground_truth_than_the_range_midpoint(scenes, kind, tmp_path):
    scene = scenes[kind]
    est = PlaneSweepEstimator(depth_num=DEPTH_NUM)
    summary = infer_scene(scene, tmp_path / "run", InferOptions(progress=False, num_views=VIEWS), estimator=est)
    assert summary.views_done == list(range(VIEWS)) and summary.depth_num == DEPTH_NUM
    errors, midpoint_errors = [], []
    for view in summary.views_done:
        depth = read_pfm(tmp_path / "run" / "depth" / f"{view:08d}.pfm")
        truth = read_pfm(scene / "gt" / "depth_4" / f"{view:08d}.pfm")
        grey = downsample_to_grid(read_image(tmp_path / "run" / "images" / f"{view:08d}.png"), 4)
        std = np.sqrt(np.maximum(box_mean(grey * grey, 5) - box_mean(grey, 5) ** 2, 0))
        textured = (truth > 0) & (std > 0.02)
        assert depth.shape == truth.shape and textured.mean() > 0.3
        errors.append(np.abs(depth - truth)[textured])
        midpoint_errors.append(np.abs((425.0 + 935.0) / 2 - truth)[textured])
    errors, midpoint_errors = np.concatenate(errors), np.concatenate(midpoint_errors)
    spacing = (935.0 - 425.0) / (DEPTH_NUM - 1)
    assert np.median(errors) < 0.2 * np.median(midpoint_errors)
    assert np.median(errors) < spacing
    assert np.mean(errors < 2 * spacing) > 0.7


def test_cli_planesweep_needs_no_model(scenes, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["infer", str(scenes["relief"]), "--method", "planesweep", "--depth-num", "32", "--out", str(out),
                 "--no-progress"]) == 0
    assert '"depth_num": 32' in capsys.readouterr().out
    for view in range(VIEWS):
        for folder, suffix in (("depth", ".pfm"), ("confidence", ".pfm"), ("cams", "_cam.txt"), ("images", ".png")):
            assert (out / folder / f"{view:08d}{suffix}").is_file()
        assert read_pfm(out / "depth" / f"{view:08d}.pfm").shape == (HEIGHT // 4, WIDTH // 4)
    assert main(["infer", str(scenes["relief"]), "--method", "planesweep", "--window", "4", "--out",
                 str(tmp_path / "bad")]) == 2
    assert "odd" in capsys.readouterr().err
    assert main(["infer", str(scenes["relief"]), "--best-k", "2", "--out", str(tmp_path / "bad2")]) == 2


def test_cli_planesweep_runs_without_torch(scenes, tmp_path):
    result = run_cli_without_torch("infer", scenes["object"], "--method", "planesweep", "--depth-num", "16",
                                   "--only", "0", "--out", tmp_path / "o", "--no-progress")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "o" / "depth" / "00000000.pfm").is_file()
