"""Evaluation metrics against brute-force calculations, renders, and the evaluate command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest_fusion import DEPTH_INTERVAL, write_analytic_run
from m3vsnet.cli import main
from m3vsnet.fusion.metrics import depth_map_metrics, dtu_metrics, tanks_metrics, thin_to_spacing
from m3vsnet.fusion.render import error_colors, render_points
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pfm import read_pfm, write_pfm
from m3vsnet.runtime.formats.ply import PointCloud, write_ply
from m3vsnet.runtime.geometry.cameras import Camera


def brute_nearest(queries: np.ndarray, targets: np.ndarray) -> np.ndarray:
    return np.sqrt(((queries[:, None, :] - targets[None, :, :]) ** 2).sum(-1)).min(axis=1)


def brute_thin(points: np.ndarray, spacing: float, seed: int) -> np.ndarray:
    """The DTU reduction written as plainly as possible (distance matrix, Python loop)."""
    order = np.random.default_rng(seed).permutation(len(points))
    distance = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
    alive = np.ones(len(points), dtype=bool)
    kept = []
    for i in order:
        if alive[i]:
            kept.append(i)
            alive[distance[i] <= spacing] = False
    return np.sort(kept)


@pytest.fixture
def clouds():
    rng = np.random.default_rng(5)
    recon = rng.uniform(0, 10, size=(300, 3))
    gt = rng.uniform(0, 10, size=(400, 3))
    return recon, gt


# --- depth maps ------------------------------------------------------------------------------------
def test_depth_metrics_match_a_pixel_loop():
    rng = np.random.default_rng(0)
    gt = rng.uniform(400, 900, size=(12, 15))
    gt[rng.random(gt.shape) < 0.2] = 0
    pred = gt + rng.normal(0, 5, size=gt.shape)
    pred[rng.random(gt.shape) < 0.1] = 0
    pred[0, 0] = np.nan
    metrics = depth_map_metrics(pred, gt, (2.0, 4.0, 8.0))
    gt_pixels, predicted, within, errors = 0, 0, {2.0: 0, 4.0: 0, 8.0: 0}, []
    for r in range(gt.shape[0]):
        for c in range(gt.shape[1]):
            if not gt[r, c] > 0:
                continue
            gt_pixels += 1
            if np.isfinite(pred[r, c]) and pred[r, c] > 0:
                predicted += 1
                error = abs(pred[r, c] - gt[r, c])
                errors.append(error)
                for t in within:
                    within[t] += error < t
    assert metrics["gt_pixels"] == gt_pixels
    assert metrics["coverage"] == pytest.approx(predicted / gt_pixels)
    for t, count in within.items():
        assert metrics["within"][f"{t:g}"] == pytest.approx(count / gt_pixels)
    assert metrics["mean_abs_error"] == pytest.approx(np.mean(errors))
    assert metrics["median_abs_error"] == pytest.approx(np.median(errors))


# --- point clouds ----------------------------------------------------------------------------------
def test_thinning_is_the_dtu_greedy_reduction(clouds):
    points = clouds[0]
    for spacing in (0.5, 1.5):
        kept = thin_to_spacing(points, spacing, seed=3)
        np.testing.assert_array_equal(kept, brute_thin(points, spacing, seed=3))
        kept_points = points[kept]
        gaps = np.sqrt(((kept_points[:, None] - kept_points[None]) ** 2).sum(-1)) + np.eye(len(kept)) * 1e9
        assert gaps.min() > spacing  # no two kept points within the spacing
        assert brute_nearest(points, kept_points).max() <= spacing  # every point is represented


def test_dtu_metrics_match_brute_force(clouds):
    recon, gt = clouds
    plane = np.array([0.0, 0.0, 1.0, -3.0])  # z > 3
    observed = recon[:, 0] < 7.0
    metrics = dtu_metrics(recon, gt, spacing=0, max_dist=0.9, observability=observed, plane=plane)
    accuracy = brute_nearest(recon[observed], gt)
    completeness = brute_nearest(gt[gt[:, 2] > 3.0], recon)
    assert metrics.accuracy == pytest.approx(accuracy[accuracy <= 0.9].mean())
    assert metrics.completeness == pytest.approx(completeness[completeness <= 0.9].mean())
    assert metrics.overall == pytest.approx((metrics.accuracy + metrics.completeness) / 2)
    assert metrics.accuracy_inliers == (accuracy <= 0.9).sum()
    # The same mask given as a function, and with thinning: brute force on the thinned clouds.
    thinned = dtu_metrics(recon, gt, spacing=0.8, max_dist=None, observability=lambda p: p[:, 0] < 7.0, seed=4)
    recon_t, gt_t = recon[brute_thin(recon, 0.8, 4)], gt[brute_thin(gt, 0.8, 5)]
    assert thinned.reconstruction_points == len(recon_t)
    assert thinned.accuracy == pytest.approx(brute_nearest(recon_t[recon_t[:, 0] < 7.0], gt_t).mean())
    assert thinned.completeness == pytest.approx(brute_nearest(gt_t, recon_t).mean())


def test_tanks_metrics_match_brute_force(clouds):
    recon, gt = clouds
    metrics = tanks_metrics(recon, gt, threshold=0.7)
    precision = (brute_nearest(recon, gt) < 0.7).mean()
    recall = (brute_nearest(gt, recon) < 0.7).mean()
    assert metrics.precision == pytest.approx(precision)
    assert metrics.recall == pytest.approx(recall)
    assert metrics.fscore == pytest.approx(2 * precision * recall / (precision + recall))


def test_metrics_of_two_parallel_planes_measure_their_offset():
    grid = np.stack(np.meshgrid(np.arange(0, 50, 0.25), np.arange(0, 50, 0.25)), -1).reshape(-1, 2)
    gt = np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)
    recon = gt.reshape(200, 200, 3)[::2, ::2].reshape(-1, 3) + [0.0, 0.0, 0.3]  # 0.5 spacing, 0.3 above
    metrics = dtu_metrics(recon, gt, spacing=0, max_dist=20)
    assert metrics.accuracy == pytest.approx(0.3, abs=1e-6)
    assert 0.3 <= metrics.completeness < np.hypot(0.3, np.hypot(0.25, 0.25))
    tanks = tanks_metrics(recon, gt, threshold=0.5)
    assert tanks.precision == 1.0 and tanks.recall == 1.0
    assert tanks_metrics(recon, gt, threshold=0.2).precision == 0.0


# --- rendering --------------------------------------------------------------------------------------
def test_render_splats_with_a_z_buffer():
    camera = Camera(np.eye(4), np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]), 1.0, 1.0)
    points = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 5.0], [2.0, 0.0, 10.0], [0.0, 0.0, -5.0]])
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    image = render_points(points, colors, camera, (40, 30), radius=0)
    assert tuple(image[15, 20]) == (0, 255, 0)  # the nearer point hides the farther one on its pixel
    assert tuple(image[15, 30]) == (0, 0, 255)  # u = 20 + 50 * 2 / 10
    assert (image == 9).all(-1).sum() == 0  # behind the camera: not drawn
    assert (image != 255).any(-1).sum() == 2
    colours = error_colors(np.array([0.0, 1.0, 5.0]), 1.0)
    assert colours[0, 2] > 100 and colours[0, 0] < 50  # small error: blue
    assert colours[1, 0] > 100 and colours[1, 2] < 50  # at and above the maximum: red
    np.testing.assert_array_equal(colours[1], colours[2])


def brute_force_render(points, colors, camera, size, radius):
    """Every point's square drawn in turn, a pixel taking a point only when it is nearer (the definition)."""
    width, height = size
    image = np.full((height, width, 3), 255, np.uint8)
    zbuffer = np.full((height, width), np.inf)
    pixels, depth = camera.project(points)
    for (u, v), z, colour in zip(pixels, depth, colors):
        if not z > 1e-6:
            continue
        for row in range(int(np.rint(v)) - radius, int(np.rint(v)) + radius + 1):
            for col in range(int(np.rint(u)) - radius, int(np.rint(u)) + radius + 1):
                if 0 <= row < height and 0 <= col < width and z < zbuffer[row, col]:
                    zbuffer[row, col] = z
                    image[row, col] = colour
    return image


@pytest.mark.parametrize("radius, float64_index", [(0, False), (1, False), (2, False), (1, True)])
def test_render_equals_a_brute_force_z_buffer(radius, float64_index, monkeypatch):
    """A cloud of overlapping squares, some points off the image's edges or behind the camera (also
    with the z-buffer index in float64, as for images of 2^24 pixels or more)."""
    from m3vsnet.fusion import render

    if float64_index:
        monkeypatch.setattr(render, "_FLOAT32_INDEX_LIMIT", 16)
    rng = np.random.default_rng(radius)
    camera = Camera(np.eye(4), np.array([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]]), 1.0, 1.0)
    points = np.column_stack([rng.uniform(-8, 8, 600), rng.uniform(-5, 5, 600), rng.uniform(-2, 20, 600)])
    colors = rng.integers(0, 255, (600, 3), dtype=np.uint8)
    expected = brute_force_render(points, colors, camera, (48, 32), radius)
    actual = render_points(points, colors, camera, (48, 32), radius=radius)
    np.testing.assert_array_equal(actual, expected)
    assert 0.1 < (expected != 255).any(-1).mean() < 1.0          # a partly covered image, not blank or full


@pytest.mark.parametrize("radius, block", [(0, 1 << 18), (1, 1 << 18), (1, 128)])
def test_render_breaks_depth_ties_like_drawing_in_order(radius, block, monkeypatch):
    """Many points at exactly equal depths (a few planes): the first point drawn keeps each pixel, as in
    brute force, also when the points are projected in blocks (of 128 here: ties across blocks)."""
    from m3vsnet.fusion import render

    monkeypatch.setattr(render, "_RENDER_BLOCK", block)
    rng = np.random.default_rng(10 + radius)
    camera = Camera(np.eye(4), np.array([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]]), 1.0, 1.0)
    depth = rng.choice([4.0, 8.0, 16.0], 900)
    pixels = np.column_stack([rng.integers(-2, 50, 900), rng.integers(-2, 34, 900)]).astype(float)
    points = np.column_stack([(pixels[:, 0] - 23.5) * depth / 40.0, (pixels[:, 1] - 15.5) * depth / 40.0, depth])
    colors = rng.integers(0, 255, (900, 3), dtype=np.uint8)
    np.testing.assert_array_equal(render_points(points, colors, camera, (48, 32), radius=radius),
                                  brute_force_render(points, colors, camera, (48, 32), radius))


# --- the evaluate command -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return write_analytic_run(tmp_path_factory.mktemp("eval"), num_views=4, depth_size=(64, 48), num_sources=3,
                              noise_std=1.5, seed=2)


def test_evaluate_depth_maps(run, tmp_path, capsys):
    out = tmp_path / "depth.json"
    assert main(["evaluate", "--depth-dir", str(run.root / "depth"), "--gt-dir", str(run.root / "gt" / "depth"),
                 "--thresholds", "1", "2", "--json", str(out)]) == 0
    result = json.loads(out.read_text())["depth"]
    errors = np.concatenate([np.abs(run.depth[v] - run.gt_depth[v])[run.gt_depth[v] > 0] for v in run.depth])
    assert result["pooled"]["within"]["1"] == pytest.approx((errors < 1).mean())
    assert result["pooled"]["within"]["2"] == pytest.approx((errors < 2).mean())
    assert result["pooled"]["mean_abs_error"] == pytest.approx(errors.mean(), rel=1e-5)
    assert len(result["per_view"]) == 4
    assert "coverage 100.0%" in capsys.readouterr().out


def test_evaluate_clouds_with_render(run, tmp_path, capsys):
    assert main(["fuse", str(run.root), "--quiet", "--no-preview", "--num-sources", "3", "--geo-views", "1"]) == 0
    out = tmp_path / "cloud.json"
    picture = tmp_path / "errors.png"
    code = main(["evaluate", "--cloud", str(run.root / "points.ply"), "--gt-cloud", str(run.root / "gt" / "points.ply"),
                 "--spacing", "0.5", "--threshold", "2", "--json", str(out), "--render", str(picture),
                 "--camera", str(run.root / "cams" / "00000000_cam.txt")])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["dtu"]["accuracy"] < 0.5 * DEPTH_INTERVAL  # 1.5 mm noise, averaged over views
    assert 0.5 < result["tanks"]["precision"] <= 1.0
    image = read_image(picture)
    assert image.shape == (96, 128, 3) and (image != 255).any()  # twice the 64x48 depth map
    assert "accuracy" in capsys.readouterr().out


def test_evaluate_bad_inputs_are_one_line_errors(run, tmp_path, capsys):
    assert main(["evaluate"]) == 2
    assert main(["evaluate", "--depth-dir", str(run.root / "depth")]) == 2
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    write_pfm(gt_dir / "00000000.pfm", np.ones((10, 10), np.float32))
    assert main(["evaluate", "--depth-dir", str(run.root / "depth"), "--gt-dir", str(gt_dir)]) == 2
    assert "00000000.pfm" in capsys.readouterr().err
    write_pfm(gt_dir / "00000099.pfm", read_pfm(run.root / "gt" / "depth" / "00000000.pfm"))
    (gt_dir / "00000000.pfm").unlink()
    assert main(["evaluate", "--depth-dir", str(run.root / "depth"), "--gt-dir", str(gt_dir)]) == 2
    err = capsys.readouterr().err
    assert "00000099.pfm" in err and "Traceback" not in err
    write_ply(tmp_path / "c.ply", PointCloud(np.zeros((3, 3))))
    np.save(tmp_path / "mask.npy", np.ones(5, bool))
    assert main(["evaluate", "--cloud", str(tmp_path / "c.ply"), "--gt-cloud", str(tmp_path / "c.ply"),
                 "--obs-mask", str(tmp_path / "mask.npy")]) == 2
    assert "mask.npy" in capsys.readouterr().err
    assert main(["evaluate", "--cloud", str(tmp_path / "none.ply"), "--gt-cloud", str(tmp_path / "c.ply")]) == 2
    assert "none.ply" in capsys.readouterr().err
