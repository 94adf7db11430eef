"""Fusion on known surfaces: an analytic sphere on a plane, depth maps ray-cast exactly at the depth cameras."""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest_fusion import (DEPTH_INTERVAL, GROUND_HALF_SIZE, SPHERE_CENTER, SPHERE_RADIUS, surface_color,
                             write_analytic_run)
from m3vsnet.cli import main
from m3vsnet.fusion.consistency import filter_depth_map
from m3vsnet.fusion.cloud import statistical_outliers, voxel_thin
from m3vsnet.fusion.fuse import fuse_run
from m3vsnet.fusion.geometry import depth_normals
from m3vsnet.fusion.loading import load_run
from m3vsnet.fusion.options import FusionOptions, preset_options
from m3vsnet.fusion.metrics import dtu_metrics
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.pairfile import read_pairs, select_sources
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.formats.ply import PointCloud, read_ply, write_ply

REPO = Path(__file__).resolve().parents[1]
SOURCES = 7  # every other view of the 8-view scene


def surface_distance(points: np.ndarray) -> np.ndarray:
    """Distance of points to the nearest true surface (sphere or the square ground plane)."""
    points = np.asarray(points, dtype=np.float64)
    to_sphere = np.abs(np.linalg.norm(points - SPHERE_CENTER, axis=-1) - SPHERE_RADIUS)
    outside = np.maximum(np.abs(points[:, :2]) - GROUND_HALF_SIZE, 0)
    to_plane = np.sqrt(points[:, 2] ** 2 + (outside ** 2).sum(-1))
    return np.minimum(to_sphere, to_plane)


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    return write_analytic_run(tmp_path_factory.mktemp("clean"), num_views=8, num_sources=SOURCES)


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory):
    return write_analytic_run(tmp_path_factory.mktemp("noisy"), num_views=8, num_sources=SOURCES, noise_std=0.3,
                              outlier_fraction=0.05, low_confidence=True, seed=3)


def masks_of(run, options: FusionOptions) -> dict:
    views, pairs = load_run(run.root, options)
    out = {}
    for ref_id, ref in views.items():
        sources = select_sources(pairs, ref_id, options.num_sources, set(views))
        out[ref_id] = filter_depth_map(ref.depth, ref.camera, [(views[s].depth, views[s].camera) for s in sources],
                                       ref.confidence, options.photometric, options.geo_pixel, options.geo_depth,
                                       options.geo_views)
    return out


# --- accuracy on exact depth ---------------------------------------------------------------------
def test_fusing_ground_truth_depth_reproduces_the_surfaces(clean_run):
    cloud = fuse_run(clean_run.root, FusionOptions(num_sources=SOURCES, geo_views=2), progress=False)
    assert len(cloud) > 40000
    # Every fused point lies on a true surface (to a hundredth of the depth interval, at the median).
    distance = surface_distance(cloud.points)
    assert np.median(distance) < 0.01 * DEPTH_INTERVAL
    assert np.percentile(distance, 99.5) < 0.2 * DEPTH_INTERVAL
    gt = read_ply(clean_run.root / "gt" / "points.ply").points
    metrics = dtu_metrics(cloud.points, gt, spacing=0, max_dist=20.0)
    # Accuracy is limited by the 0.3 mm ground-truth sampling, completeness by the depth maps' own
    # sampling (about 2.1 mm between neighbouring pixels at 600 mm) and by surfaces that fewer than
    # three views see.
    assert metrics.accuracy < 0.1 * DEPTH_INTERVAL
    assert metrics.completeness < 0.4 * DEPTH_INTERVAL
    assert metrics.completeness_median < 0.25 * DEPTH_INTERVAL


def test_colours_come_from_the_image_at_the_scaled_pixel(clean_run):
    cloud = fuse_run(clean_run.root, FusionOptions(num_sources=SOURCES), progress=False)
    expected = surface_color(cloud.points.astype(np.float64))
    error = np.abs(expected - cloud.colors.astype(np.float64))
    assert np.median(error) < 1.5
    assert error.mean() < 3.0
    # Sampling at (u, v) instead of 4 (u, v) would give unrelated colours.
    wrong = np.abs(surface_color(cloud.points[::-1].astype(np.float64)) - cloud.colors).mean()
    assert wrong > 10 * error.mean()


def test_normals_match_the_analytic_surfaces_and_face_the_camera(clean_run):
    cloud = fuse_run(clean_run.root, FusionOptions(num_sources=SOURCES), progress=False)
    points = cloud.points.astype(np.float64)
    on_sphere = np.abs(np.linalg.norm(points - SPHERE_CENTER, axis=-1) - SPHERE_RADIUS) < 0.5
    on_plane = np.abs(points[:, 2]) < 0.5
    sphere_normals = (points - SPHERE_CENTER) / SPHERE_RADIUS
    assert np.median((cloud.normals[on_sphere] * sphere_normals[on_sphere]).sum(-1)) > 0.999
    assert np.median(cloud.normals[on_plane][:, 2]) > 0.999
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=-1), 1.0, atol=1e-4)
    for view_id in np.unique(cloud.view_ids):
        mine = cloud.view_ids == view_id
        to_camera = clean_run.depth_cameras[int(view_id)].center - points[mine]
        assert ((cloud.normals[mine] * to_camera).sum(-1) > 0).all()


def test_normals_of_a_tilted_plane_depth_map(clean_run):
    camera = clean_run.depth_cameras[0]
    height, width = 40, 50
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    # The plane n . X_cam = 600 with n = (0.3, -0.2, 1)/|.|: depth = 600 / (n . K^-1 (u, v, 1)).
    normal = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.intrinsic).T
    depth = (600.0 * np.linalg.norm([0.3, -0.2, 1.0]) / (rays @ (normal * np.linalg.norm([0.3, -0.2, 1.0])))
             ).astype(np.float32)
    normals = depth_normals(depth, camera)
    expected_world = -normal @ camera.rotation  # toward the camera, in world coordinates
    np.testing.assert_allclose(normals, np.broadcast_to(expected_world, normals.shape), atol=2e-3)


# --- filtering ------------------------------------------------------------------------------------
def test_outliers_are_rejected_and_inliers_kept(noisy_run, clean_run):
    options = FusionOptions(num_sources=SOURCES)
    noisy = masks_of(noisy_run, options)
    clean = masks_of(clean_run, options)
    rejected = kept_inliers = inliers = outliers = kept_outliers = 0
    for view_id, result in noisy.items():
        gt = noisy_run.gt_depth[view_id]
        wrong = noisy_run.outliers[view_id] & (np.abs(noisy_run.depth[view_id] - gt) > 0.01 * gt)
        confident = result.photometric_mask
        outliers += (wrong & confident).sum()
        kept_outliers += (wrong & result.mask).sum()
        rejected += (wrong & confident & ~result.mask).sum()
        inlier = clean[view_id].mask & confident & ~noisy_run.outliers[view_id]
        inliers += inlier.sum()
        kept_inliers += (inlier & result.mask).sum()
        # The photometric filter drops every low-confidence pixel.
        assert not (result.mask & ~confident).any()
        assert (~confident & (gt > 0)).sum() > 100
    assert outliers > 1000
    assert rejected / outliers > 0.97
    # Inliers survive unless a source's bilinear sample touches an outlier (5 % of pixels, 4 neighbours).
    assert kept_inliers / inliers > 0.8
    cloud = fuse_run(noisy_run.root, options, progress=False)
    # What is kept lies on the true surfaces: outliers that survive are points of a real surface
    # (another surface on the same ray that the sources see), never points in empty space.
    assert np.percentile(surface_distance(cloud.points), 99.9) < 2.0
    assert kept_outliers < 0.03 * outliers


def test_fused_depth_averages_the_consistent_views(noisy_run):
    options = FusionOptions(num_sources=SOURCES)
    raw_error, fused_error = [], []
    for view_id, result in masks_of(noisy_run, options).items():
        keep = result.mask & ~noisy_run.outliers[view_id]
        gt = noisy_run.gt_depth[view_id][keep]
        raw_error.append(noisy_run.depth[view_id][keep] - gt)
        fused_error.append(result.fused_depth[keep] - gt)
        assert (result.consistent_views[result.mask] >= options.geo_views).all()
    raw_rms = np.sqrt(np.mean(np.concatenate(raw_error) ** 2))
    fused_rms = np.sqrt(np.mean(np.concatenate(fused_error) ** 2))
    assert 0.25 < raw_rms < 0.35  # the 0.3 mm noise that was added
    assert fused_rms < 0.75 * raw_rms  # averaging over >= 4 depth maps reduces it


def test_fast_fusion_agrees_with_the_per_view_loop(noisy_run, tmp_path):
    sys.path.insert(0, str(REPO / "bench"))
    try:
        from reference_fusion import reference_fusion
    finally:
        sys.path.remove(str(REPO / "bench"))
    options = FusionOptions(num_sources=SOURCES)
    loop_masks, loop_depths = reference_fusion(noisy_run.root, tmp_path / "loop.ply", options.photometric,
                                               options.geo_pixel, options.geo_depth, options.geo_views, SOURCES)
    fast = masks_of(noisy_run, options)
    total = sum(m.size for m in loop_masks.values())
    identical = sum(int((loop_masks[v] == fast[v].mask).sum()) for v in loop_masks) / total
    assert identical > 0.999
    relative = []
    for view_id, loop_mask in loop_masks.items():
        both = loop_mask & fast[view_id].mask
        relative.append(np.abs(fast[view_id].fused_depth[both] / loop_depths[view_id][both] - 1))
    relative = np.concatenate(relative)
    # Equal means, except where a source sits on a threshold in one implementation and not the other.
    assert (relative < 1e-5).mean() > 0.999 and relative.max() < 0.01
    cloud = fuse_run(noisy_run.root, options, progress=False)
    loop_cloud = read_ply(tmp_path / "loop.ply")
    assert abs(len(cloud) - len(loop_cloud)) <= 0.001 * len(loop_cloud)


def test_depth_maps_with_image_resolution_cameras_are_rescaled(clean_run, tmp_path, caplog):
    run = tmp_path / "run"
    shutil.copytree(clean_run.root, run, ignore=shutil.ignore_patterns("gt"))
    for view_id, cam in clean_run.image_cameras.items():
        write_cam(run / "cams" / f"{view_id:08d}_cam.txt", cam)
    options = FusionOptions(num_sources=SOURCES)
    with caplog.at_level(logging.WARNING, logger="m3vsnet"):
        rescaled = fuse_run(run, options, progress=False)
    assert "scaling it to the depth map" in caplog.text
    reference = fuse_run(clean_run.root, options, progress=False)
    assert abs(len(rescaled) - len(reference)) <= 0.001 * len(reference)
    assert np.median(surface_distance(rescaled.points)) < 0.05


def test_depth_maps_without_confidence_skip_the_photometric_filter(clean_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(clean_run.root, run, ignore=shutil.ignore_patterns("gt", "confidence"))
    cloud = fuse_run(run, FusionOptions(num_sources=SOURCES), progress=False)
    assert len(cloud) == len(fuse_run(clean_run.root, FusionOptions(num_sources=SOURCES), progress=False))


# --- cloud post-processing -----------------------------------------------------------------------
def test_voxel_thinning_keeps_one_mean_point_per_voxel():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2], [1.7, 0.4, 0.2]])
    colors = np.array([[0, 0, 0], [100, 100, 100], [10, 20, 30], [30, 40, 50]])
    normals = np.array([[0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)
    thinned = voxel_thin(PointCloud(points, normals, colors), 1.0)
    order = np.argsort(thinned.points[:, 0])
    np.testing.assert_allclose(thinned.points[order], [[0.2, 0.2, 0.2], [1.6, 0.3, 0.2]], atol=1e-6)
    np.testing.assert_array_equal(thinned.colors[order], [[50, 50, 50], [20, 30, 40]])
    np.testing.assert_allclose(thinned.normals[order][1], [np.sqrt(0.5), np.sqrt(0.5), 0], atol=1e-6)


def test_statistical_outlier_removal_matches_open3d():
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.normal(size=(2000, 3)), rng.uniform(-8, 8, size=(40, 3))])
    keep = statistical_outliers(points, 16, 2.0)
    assert keep[:2000].mean() > 0.95 and keep[2000:].mean() < 0.5
    o3d = pytest.importorskip("open3d", exc_type=ImportError)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, index = cloud.remove_statistical_outlier(nb_neighbors=16, std_ratio=2.0)
    np.testing.assert_array_equal(np.flatnonzero(keep), np.sort(np.asarray(index)))


def test_fusion_options_presets_and_validation():
    assert FusionOptions() == preset_options("dtu")
    assert preset_options("tanks").photometric == 0.6
    assert preset_options("eth3d").geo_views == 2
    assert preset_options("generic", geo_views=4, photometric=None).geo_views == 4
    with pytest.raises(InputError):
        preset_options("nonsense")
    with pytest.raises(InputError):
        FusionOptions(geo_views=5, num_sources=3).validate()
    with pytest.raises(InputError):
        FusionOptions(photometric=1.5).validate()


# --- PLY ------------------------------------------------------------------------------------------
def test_ply_round_trip_and_layout(tmp_path):
    rng = np.random.default_rng(1)
    cloud = PointCloud(rng.normal(size=(100, 3)), rng.normal(size=(100, 3)), rng.integers(0, 256, (100, 3)))
    path = tmp_path / "cloud.ply"
    write_ply(path, cloud)
    back = read_ply(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.normals, cloud.normals)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    # The layout other readers (trimesh, MeshLab, CloudCompare) rely on, checked byte by byte.
    data = path.read_bytes()
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:header_end].decode("ascii").splitlines()
    assert header[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 100"]
    properties = [line.split()[1:] for line in header if line.startswith("property")]
    assert properties == [["float", n] for n in ("x", "y", "z", "nx", "ny", "nz")] + \
        [["uchar", n] for n in ("red", "green", "blue")]
    body = np.frombuffer(data[header_end:], dtype=[("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    np.testing.assert_array_equal(body["p"], cloud.points)
    np.testing.assert_array_equal(body["c"], cloud.colors)
    assert not list(tmp_path.glob(".*"))  # the atomic write left no temporary file


@pytest.mark.parametrize("with_normals", [True, False])
def test_ply_blocks_write_the_bytes_plyfile_writes(tmp_path, monkeypatch, with_normals):
    """write_ply's block-wise records (here 7 blocks, the last one short) equal plyfile writing the whole array."""
    from plyfile import PlyData, PlyElement

    from m3vsnet.runtime.formats import ply
    monkeypatch.setattr(ply, "_WRITE_BLOCK", 16)
    rng = np.random.default_rng(3)
    cloud = PointCloud(rng.normal(size=(100, 3)), rng.normal(size=(100, 3)) if with_normals else None,
                       rng.integers(0, 256, (100, 3)))
    write_ply(tmp_path / "blocks.ply", cloud, comments=["a comment"])
    whole = PlyData([PlyElement.describe(ply.cloud_to_vertex_array(cloud), "vertex")], text=False, byte_order="<",
                    comments=["a comment"])
    with open(tmp_path / "whole.ply", "wb") as handle:
        whole.write(handle)
    assert (tmp_path / "blocks.ply").read_bytes() == (tmp_path / "whole.ply").read_bytes()
    write_ply(tmp_path / "empty.ply", PointCloud(np.zeros((0, 3))))
    assert len(read_ply(tmp_path / "empty.ply")) == 0


def test_open3d_reads_the_ply(tmp_path):
    o3d = pytest.importorskip("open3d", exc_type=ImportError)
    rng = np.random.default_rng(2)
    cloud = PointCloud(rng.normal(size=(50, 3)), rng.normal(size=(50, 3)), rng.integers(0, 256, (50, 3)))
    write_ply(tmp_path / "c.ply", cloud)
    loaded = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    np.testing.assert_allclose(np.asarray(loaded.points), cloud.points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(loaded.normals), cloud.normals, atol=1e-6)
    np.testing.assert_allclose(np.asarray(loaded.colors) * 255, cloud.colors, atol=1e-3)


def test_bad_ply_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="missing"):
        read_ply(tmp_path / "none.ply")
    write_ply(tmp_path / "c.ply", PointCloud(np.zeros((10, 3))))
    truncated = tmp_path / "t.ply"
    truncated.write_bytes((tmp_path / "c.ply").read_bytes()[:-7])
    with pytest.raises(InputError, match="t.ply"):
        read_ply(truncated)
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    with pytest.raises(InputError, match="junk.ply"):
        read_ply(tmp_path / "junk.ply")


# --- CLI and bad inputs -----------------------------------------------------------------------------
def test_fuse_cli_on_a_run_folder(clean_run, tmp_path, capsys):
    out = tmp_path / "cloud.ply"
    preview = tmp_path / "preview.png"
    code = main(["fuse", str(clean_run.root), "--quiet", "--out", str(out), "--preview", str(preview),
                 "--geo-views", "2", "--num-sources", str(SOURCES), "--voxel", "1.0"])
    assert code == 0
    cloud = read_ply(out)
    assert len(cloud) > 10000 and cloud.normals is not None and cloud.colors is not None
    assert np.median(surface_distance(cloud.points)) < 0.2
    assert f"-> {out}" in capsys.readouterr().out
    from m3vsnet.runtime.formats.images import read_image

    picture = read_image(preview)
    assert picture.shape == (192, 256, 3) and (picture != 255).any()


def _broken_copy(run, tmp_path: Path, view: int, content: np.ndarray | bytes) -> Path:
    broken = tmp_path / "broken"
    shutil.copytree(run.root, broken, ignore=shutil.ignore_patterns("gt"))
    target = broken / "depth" / f"{view:08d}.pfm"
    if isinstance(content, bytes):
        target.write_bytes(content)
    else:
        write_pfm(target, content)
    return broken


def test_empty_depth_map_is_named_or_skipped(clean_run, tmp_path, capsys):
    broken = _broken_copy(clean_run, tmp_path, 3, np.zeros((96, 128), np.float32))
    assert main(["fuse", str(broken), "--quiet", "--no-preview"]) == 2
    err = capsys.readouterr().err
    assert "00000003.pfm" in err and "empty" in err and "Traceback" not in err
    assert main(["fuse", str(broken), "--quiet", "--no-preview", "--skip-bad-views"]) == 0
    cloud = read_ply(broken / "points.ply")
    assert len(cloud) > 1000


def test_corrupt_depth_map_and_missing_files_are_input_errors(clean_run, tmp_path):
    broken = _broken_copy(clean_run, tmp_path, 2, b"Pf\n128 96\n-1.0\n" + b"\0" * 100)
    with pytest.raises(InputError, match="00000002.pfm.*truncated"):
        fuse_run(broken, progress=False)
    (broken / "depth" / "00000002.pfm").unlink()
    (broken / "pair.txt").unlink()
    with pytest.raises(InputError, match="pair.txt"):
        fuse_run(broken, progress=False)
    with pytest.raises(InputError, match="depth/ is missing"):
        fuse_run(tmp_path, progress=False)
    assert main(["fuse", str(tmp_path / "nowhere"), "--quiet"]) == 2


def test_wrong_confidence_size_is_an_input_error(clean_run, tmp_path):
    broken = _broken_copy(clean_run, tmp_path, 0, clean_run.depth[0])
    write_pfm(broken / "confidence" / "00000001.pfm", np.ones((10, 10), np.float32))
    with pytest.raises(InputError, match="00000001.pfm"):
        fuse_run(broken, progress=False)


def test_pairs_of_the_scene_drive_the_sources(clean_run):
    pairs = read_pairs(clean_run.root / "pair.txt")
    cloud = fuse_run(clean_run.root, FusionOptions(num_sources=3, geo_views=3), progress=False)
    for view_id, info in cloud.stats["per_view"].items():
        assert info["sources"] == [src for src, _ in pairs[view_id]][:3]


def test_fusion_never_imports_torch(clean_run, tmp_path):
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from m3vsnet.fusion import consistency, fuse, metrics, render, cli_fuse, cli_evaluate\n"
        "from m3vsnet.runtime.formats import ply\n"
        f"cloud = fuse.fuse_run({str(clean_run.root)!r}, fuse.FusionOptions(num_sources=3, geo_views=2), progress=False)\n"
        "assert len(cloud) > 0 and 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# --- the project's synthetic scenes (runtime/synthetic/) --------------------------------------------
@pytest.mark.parametrize("kind", ["object", "heightfield"])
def test_fusing_a_synthetic_scenes_ground_truth_depth(kind, tmp_path):
    from m3vsnet.runtime import synthetic
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.geometry.cameras import depth_map_camera

    scene_dir = synthetic.make_synthetic_scene(tmp_path / "scene", seed=1, kind=kind, width=384, height=288,
                                               num_views=8)
    # A run folder as the runtime writes it: the images, 1/4 cameras, pair.txt, and (here) exact depth.
    run = tmp_path / "run"
    shutil.copytree(scene_dir / "images", run / "images")
    shutil.copytree(scene_dir / "gt" / "depth_4", run / "depth")
    shutil.copy(scene_dir / "pair.txt", run / "pair.txt")
    cams = {}
    for cam_path in sorted((scene_dir / "cams").glob("*_cam.txt")):
        cams[cam_path.name] = read_cam(cam_path)
        write_cam(run / "cams" / cam_path.name, depth_map_camera(cams[cam_path.name]))
    interval = next(iter(cams.values())).depth_interval
    cloud = fuse_run(run, FusionOptions(num_sources=7, geo_views=2), progress=False)
    scene = synthetic.SyntheticScene.from_seed(1, kind, 8, aspect=288 / 384)
    distance = scene.distance(cloud.points.astype(np.float64))
    assert np.median(distance) < 0.01 * interval
    # The tail is at silhouettes, where bilinear samples of the sources mix two surfaces (within 1 %).
    assert np.percentile(distance, 95) < 0.15 * interval
    metrics = dtu_metrics(cloud.points, read_ply(scene_dir / "gt" / "points.ply").points, spacing=0, max_dist=20)
    # Against the ground-truth cloud accuracy is bounded by that cloud's own spacing (0.45-0.65 mm).
    assert metrics.accuracy < 0.15 * interval
    # Completeness is bounded by the depth maps' sampling (about 3 mm between pixels of 96x72 maps)
    # and by surfaces that fewer than three views see.
    assert metrics.completeness < 0.75 * interval
    assert metrics.completeness_median < 0.5 * interval
