"""The COLMAP dense workspace (``m3vsnet export-colmap``, ``reconstruct --colmap``): its file formats, the
views fusion records per point, the depth maps' pixel convention, and the real COLMAP reading, fusing and
meshing it (skipped where the ``colmap`` program is absent)."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest_fusion import ray_cast, write_analytic_run

from m3vsnet.cli import main
from m3vsnet.fusion.colmap_workspace import WORKSPACE_MARKER, export_workspace, image_camera, upsample_depth
from m3vsnet.fusion.consistency import filter_depth_map
from m3vsnet.fusion.cloud import PointViews, voxel_thin
from m3vsnet.fusion.fuse import fuse_run
from m3vsnet.fusion.loading import load_run
from m3vsnet.fusion.options import preset_options
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.colmap_dense import (decode_array, decode_visibility, encode_array, encode_visibility,
                                                  read_array, read_visibility)
from m3vsnet.runtime.formats.pairfile import read_pairs, select_sources
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.layouts import colmap
from m3vsnet.runtime.synthetic import make_synthetic_scene

COLMAP = shutil.which("colmap")
needs_colmap = pytest.mark.skipif(COLMAP is None, reason="needs the colmap program (apt-get install colmap)")
#: The synthetic scene's fusion threshold (the D=48 demo model's own).
PHOTOMETRIC = 0.7
REPO = Path(__file__).resolve().parents[1]


# --- formats ------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(5, 7), (4, 3, 3), (1, 1), (6, 2, 2)])
def test_array_round_trip_and_colmaps_layout(shape):
    values = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    data = encode_array(values)
    height, width = shape[:2]
    channels = shape[2] if len(shape) == 3 else 1
    header = f"{width}&{height}&{channels}&".encode()
    assert data.startswith(header)
    # COLMAP's Mat: value (row, col, c) is number c * W * H + row * W + col, little-endian float32.
    stored = np.frombuffer(data[len(header):], "<f4")
    planes = values.reshape(height, width, channels)
    for row, col, c in [(0, 0, 0), (height - 1, 0, channels - 1), (0, width - 1, 0), (height - 1, width - 1, channels - 1)]:
        assert stored[c * width * height + row * width + col] == planes[row, col, c]
    np.testing.assert_array_equal(decode_array(data), values)


def test_array_reader_rejects_bad_files(tmp_path):
    good = encode_array(np.ones((3, 4), np.float32))
    for data, fault in [(b"not an array", "header"), (good[:-4], "bytes of values"), (b"0&3&1&", "empty")]:
        with pytest.raises(InputError, match=fault):
            decode_array(data, "x.bin")
    with pytest.raises(InputError, match="does not exist"):
        read_array(tmp_path / "absent.bin")


def test_visibility_round_trip():
    offsets = np.array([0, 3, 3, 5, 9])
    indices = np.array([2, 0, 7, 1, 1, 4, 5, 6, 3])
    data = encode_visibility(offsets, indices)
    assert np.frombuffer(data[:8], "<u8")[0] == 4 and len(data) == 8 + 4 * (4 + 9)
    assert list(np.frombuffer(data[8:], "<u4")[:4]) == [3, 2, 0, 7]  # count, then the indices
    got_offsets, got_indices = decode_visibility(data)
    np.testing.assert_array_equal(got_offsets, offsets)
    np.testing.assert_array_equal(got_indices, indices)
    with pytest.raises(InputError, match="truncated"):
        decode_visibility(data[:-4])


def test_sparse_model_writer_round_trips(tmp_path):
    from scipy.spatial.transform import Rotation

    rotations = Rotation.random(3, random_state=1).as_matrix()
    cameras = {i: colmap.ColmapCamera(i, "PINHOLE", 320, 256, np.array([300.0 + i, 301.0, 160.5, 128.25]))
               for i in (1, 2, 3)}
    images = {i: colmap.ColmapImage(i, colmap.rotation_to_quaternion(rotations[i - 1]), np.array([1.0, -2.0, i]), i,
                                    f"{i:08d}.png", np.array([[10.5, 20.25]] * i), np.full(i, 7)) for i in (1, 2, 3)}
    track = np.array([[1, 0], [2, 1], [3, 2]])
    points = colmap.ColmapPoints(np.array([7]), np.array([[0.5, 1.5, 2.5]]), np.array([[1, 2, 3]], np.uint8),
                                 np.zeros(1), [track])
    colmap.write_model(tmp_path, cameras, images, points)
    model = colmap.read_model(tmp_path)
    for i in (1, 2, 3):
        np.testing.assert_array_equal(model.cameras[i].params, cameras[i].params)
        np.testing.assert_allclose(model.images[i].rotation, rotations[i - 1], atol=1e-12)
        np.testing.assert_array_equal(model.images[i].xys, images[i].xys)
    np.testing.assert_array_equal(model.points.tracks[0], track)
    pycolmap = pytest.importorskip("pycolmap")
    theirs = pycolmap.Reconstruction(str(tmp_path))
    for i, image in theirs.images.items():
        np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), rotations[i - 1], atol=1e-12)
        assert theirs.cameras[i].model.name == "PINHOLE"
    assert sorted((e.image_id, e.point2D_idx) for e in theirs.points3D[7].track.elements) == [(1, 0), (2, 1), (3, 2)]


# --- the views of each fused point ---------------------------------------------------------------
@pytest.fixture(scope="module")
def analytic_run(tmp_path_factory):
    return write_analytic_run(tmp_path_factory.mktemp("analytic") / "run", num_views=6, depth_size=(64, 48),
                              noise_std=0.4, outlier_fraction=0.05, seed=3)


def test_the_filter_records_which_sources_agreed(analytic_run):
    """Source s is recorded for a kept pixel exactly when the pixel passes the check against s alone."""
    options = preset_options("dtu", photometric=0.0, geo_views=2)
    views, pairs = load_run(analytic_run.root, options)
    for ref in (0, 3):
        sources = select_sources(pairs, ref, options.num_sources, set(views))
        pairs_in = [(views[s].depth, views[s].camera) for s in sources]
        result = filter_depth_map(views[ref].depth, views[ref].camera, pairs_in, None, 0.0, geo_views=2,
                                  record_agreement=True)
        assert result.kept_agreement.shape == (len(sources), result.kept_index.size) and result.kept_index.size > 500
        np.testing.assert_array_equal(result.kept_agreement.sum(axis=0), result.consistent_views.reshape(-1)[result.kept_index])
        for number, source in enumerate(sources):
            alone = filter_depth_map(views[ref].depth, views[ref].camera, [pairs_in[number]], None, 0.0, geo_views=1)
            np.testing.assert_array_equal(result.kept_agreement[number], np.isin(result.kept_index, alone.kept_index))


def test_fusion_lists_each_points_views(analytic_run):
    options = preset_options("dtu", photometric=0.0, geo_views=2)
    cloud = fuse_run(analytic_run.root, options, progress=False, record_views=True)
    plain = fuse_run(analytic_run.root, options, progress=False)
    np.testing.assert_array_equal(cloud.points, plain.points)  # recording changes nothing else
    views = cloud.point_views
    assert len(views) == len(cloud) > 1000 and plain.point_views is None
    assert (views.counts >= 1 + 2).all()
    pairs = read_pairs(analytic_run.root / "pair.txt")
    for point in np.random.default_rng(0).choice(len(cloud), 200, replace=False):
        ref = cloud.view_ids[point]
        listed = views[point]
        assert listed[0] == ref  # its own view first, then the agreeing sources in pair.txt order
        sources = select_sources(pairs, int(ref), options.num_sources, set(range(6)))
        assert list(listed[1:]) == [s for s in sources if s in listed[1:]]


def test_thinning_and_outlier_removal_keep_the_views(analytic_run):
    cloud = fuse_run(analytic_run.root, preset_options("dtu", photometric=0.0, geo_views=2), progress=False,
                     record_views=True)
    thinned = voxel_thin(cloud, 4.0)
    assert len(thinned.point_views) == len(thinned) < len(cloud)
    cells = np.floor(cloud.points / 4.0).astype(np.int64)
    probe = thinned.points[0]
    members = np.flatnonzero((np.abs(cloud.points - probe) < 8).all(axis=1))
    cell = np.floor(thinned.points[0] / 4.0)  # the voxel's mean lies in the voxel
    members = members[(cells[members] == cell).all(axis=1)]
    expected = np.unique(np.concatenate([cloud.point_views[i] for i in members]))
    np.testing.assert_array_equal(thinned.point_views[0], expected)
    keep = np.arange(len(cloud)) % 3 == 0
    subset = cloud.point_views.subset(keep)
    for new, old in enumerate(np.flatnonzero(keep)[:50]):
        np.testing.assert_array_equal(subset[new], cloud.point_views[old])
    assert len(PointViews.concatenate([subset, subset])) == 2 * len(subset)


def test_upsampled_depth_follows_colmaps_pixel_convention(analytic_run):
    """COLMAP lifts workspace pixel (col, row) along K^-1 (col, row, 1) with the sparse model's K (centre of the
    top-left pixel at 0.5): the written depth must be the surface's along that ray, not half a pixel beside it."""
    views, _ = load_run(analytic_run.root, preset_options("dtu"))
    view = views[1]
    exact = analytic_run.gt_depth[1]
    size = (exact.shape[1] * 4, exact.shape[0] * 4)
    depth, _, _ = upsample_depth(exact, size)
    camera = image_camera(view, size)
    shifted = camera.intrinsic.copy()
    shifted[:2, 2] += 0.5  # the K written to sparse/, used by COLMAP with pixel index = coordinate
    truth, _ = ray_cast(Camera(camera.extrinsic, shifted, 425.0, 2.65), *size)
    unshifted, _ = ray_cast(camera, *size)
    both = (depth > 0) & (truth > 0) & (unshifted > 0)
    error = np.abs(depth[both] - truth[both]) / truth[both]
    # Exact (inverse depth is bilinear on planes) but at the edges of surfaces, where the nearest pixel is taken.
    assert np.median(error) < 1e-6 and np.mean(error < 1e-3) > 0.9
    assert np.median(np.abs(depth[both] - unshifted[both]) / unshifted[both]) > 100 * np.median(error)


# --- the workspace, checked with COLMAP -----------------------------------------------------------
def colmap_run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    done = subprocess.run([COLMAP, *args], capture_output=True, text=True, env=env, timeout=timeout)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return done


@pytest.fixture(scope="module")
def reconstruction(tmp_path_factory):
    """A synthetic scene (exact ground truth) reconstructed with the demo model, with its COLMAP workspace."""
    root = tmp_path_factory.mktemp("colmap")
    scene = make_synthetic_scene(root / "scene", seed=2001, kind="object", width=320, height=256, num_views=8)
    assert main(["reconstruct", str(scene), "--out", str(root / "out"), "--model", str(DEMO_MODEL_PATH), "--quiet",
                 "--photometric", str(PHOTOMETRIC), "--colmap"]) == 0
    return scene, root / "out" / "scene"


def cloud_errors(points: np.ndarray, scene: Path) -> dict:
    from m3vsnet.fusion.metrics import dtu_metrics

    return dtu_metrics(points, read_ply(scene / "gt" / "points.ply").points, spacing=0.0, max_dist=20.0).as_dict()


def test_reconstruct_writes_the_workspace(reconstruction):
    _, run_dir = reconstruction
    workspace = run_dir / "colmap"
    names = sorted(p.name for p in (run_dir / "images").iterdir())
    assert sorted(p.name for p in (workspace / "images").iterdir()) == names
    assert (workspace / "stereo" / "fusion.cfg").read_text().split() == names
    config = (workspace / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert config[0::2] == names and all(config[1::2])
    for name in names:
        depth = read_array(workspace / "stereo" / "depth_maps" / f"{name}.geometric.bin")
        normals = read_array(workspace / "stereo" / "normal_maps" / f"{name}.geometric.bin")
        assert depth.shape == (256, 320) and normals.shape == (256, 320, 3) and (depth > 0).mean() > 0.2
        lengths = np.linalg.norm(normals[depth > 0], axis=1)
        np.testing.assert_allclose(lengths, 1.0, atol=1e-4)
        assert (normals[depth > 0][:, 2] < 0).mean() > 0.95  # toward the camera, as COLMAP's


def test_pycolmap_reads_every_camera_as_ours(reconstruction):
    pycolmap = pytest.importorskip("pycolmap")
    _, run_dir = reconstruction
    views, _ = load_run(run_dir, preset_options("dtu"))
    rec = pycolmap.Reconstruction(str(run_dir / "colmap" / "sparse"))
    assert sorted(rec.images) == list(range(1, len(views) + 1))
    for number, view_id in enumerate(sorted(views)):
        image = rec.images[number + 1]
        ours = image_camera(views[view_id], (320, 256))
        camera = rec.cameras[image.camera_id]
        assert image.name == f"{view_id:08d}.png" and (camera.width, camera.height) == (320, 256)
        k = camera.calibration_matrix()
        k[:2, 2] -= 0.5  # COLMAP's pixel centres at 0.5, ours at 0
        np.testing.assert_allclose(k, ours.intrinsic, atol=1e-9)
        pose = image.cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), ours.rotation, atol=1e-9)
        np.testing.assert_allclose(pose.translation, ours.translation, atol=1e-9)
    assert len(rec.points3D) > 1000
    point = next(iter(rec.points3D.values()))
    for element in point.track.elements:  # each observation is the point's projection
        image = rec.images[element.image_id]
        xy = rec.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point.xyz)
        np.testing.assert_allclose(image.points2D[element.point2D_idx].xy, xy, atol=1e-6)


def test_fused_vis_lists_the_views_that_fused_each_point(reconstruction):
    _, run_dir = reconstruction
    workspace = run_dir / "colmap"
    ply = read_ply(workspace / "fused.ply")
    offsets, indices = read_visibility(workspace / "fused.ply.vis")
    cloud = fuse_run(run_dir, preset_options("dtu", photometric=PHOTOMETRIC), progress=False, record_views=True)
    assert len(offsets) - 1 == len(ply) == len(cloud)
    np.testing.assert_array_equal(ply.points, cloud.points)
    np.testing.assert_array_equal(offsets, cloud.point_views.offsets)
    np.testing.assert_array_equal(indices, cloud.point_views.views)  # views 0..N-1: index = view id here
    assert (np.diff(offsets) >= 4).all()  # the reference and the 3 sources the check asks for


@needs_colmap
def test_colmap_fuses_the_workspace_onto_the_true_surface(reconstruction):
    scene, run_dir = reconstruction
    workspace = run_dir / "colmap"
    colmap_run("stereo_fusion", "--workspace_path", str(workspace), "--input_type", "geometric",
               "--output_path", str(workspace / "colmap_fused.ply"))
    theirs = read_ply(workspace / "colmap_fused.ply")
    ours = read_ply(workspace / "fused.ply")
    assert len(theirs) > 0.3 * len(ours)
    mine, colmaps = cloud_errors(ours.points, scene), cloud_errors(theirs.points, scene)
    assert colmaps["accuracy"] < 2.5 and colmaps["accuracy"] < 1.3 * mine["accuracy"]
    assert colmaps["completeness"] < 1.5 * mine["completeness"]
    offsets, indices = read_visibility(workspace / "colmap_fused.ply.vis")
    assert len(offsets) - 1 == len(theirs) and indices.max() < 8 and np.diff(offsets).min() >= 1
    assert np.diff(offsets).mean() > 3  # most points fused across several views


@needs_colmap
def test_colmap_meshes_its_fused_cloud(reconstruction):
    scene, run_dir = reconstruction
    workspace = run_dir / "colmap"
    if not (workspace / "colmap_fused.ply").is_file():
        colmap_run("stereo_fusion", "--workspace_path", str(workspace), "--input_type", "geometric",
                   "--output_path", str(workspace / "colmap_fused.ply"))
    command = next(line for line in (REPO / "docs" / "colmap.md").read_text().splitlines()
                   if line.startswith("colmap poisson_mesher "))  # the docs' command, as written there
    arguments = [part.replace("W/", f"{workspace}/") for part in shlex.split(command.split("#")[0])[1:]]
    colmap_run(*arguments)
    from plyfile import PlyData

    mesh = PlyData.read(str(workspace / "meshed-poisson.ply"))
    vertices = np.stack([mesh["vertex"][axis] for axis in "xyz"], axis=1)
    assert mesh["face"].count > 1000
    assert cloud_errors(vertices, scene)["accuracy"] < 4.0
    # what the docs say of COLMAP's default trim (10): nothing is left
    default = arguments[:arguments.index("--PoissonMeshing.trim")]
    default[default.index(str(workspace / "meshed-poisson.ply"))] = str(workspace / "meshed-default-trim.ply")
    colmap_run(*default)
    assert PlyData.read(str(workspace / "meshed-default-trim.ply"))["vertex"].count == 0


@needs_colmap
def test_colmap_reads_the_sparse_model(reconstruction, tmp_path):
    _, run_dir = reconstruction
    colmap_run("model_converter", "--input_path", str(run_dir / "colmap" / "sparse"), "--output_path", str(tmp_path),
               "--output_type", "TXT")
    text, binary = colmap.read_model(tmp_path), colmap.read_model(run_dir / "colmap" / "sparse")
    assert text.format == "text" and set(text.images) == set(binary.images)
    for image_id, image in binary.images.items():
        np.testing.assert_allclose(text.images[image_id].extrinsic, image.extrinsic, atol=1e-9)
        np.testing.assert_allclose(text.cameras[image.camera_id].params, binary.cameras[image.camera_id].params,
                                   atol=1e-9)
    assert len(text.points) == len(binary.points)


def test_export_colmap_refuses_a_folder_that_is_not_a_workspace(reconstruction, tmp_path, capsys):
    _, run_dir = reconstruction
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["export-colmap", str(run_dir), str(tmp_path), "--quiet"]) == 2
    assert "not a COLMAP workspace written by m3vsnet" in capsys.readouterr().err
    assert main(["export-colmap", str(run_dir), str(run_dir), "--quiet"]) == 2
    out = tmp_path / "ws"
    assert main(["export-colmap", str(run_dir), str(out), "--quiet", "--sparse-points", "500"]) == 0
    assert main(["export-colmap", str(run_dir), str(out), "--quiet", "--sparse-points", "500"]) == 0  # again: replaced
    assert (out / WORKSPACE_MARKER).is_file() and len(colmap.read_model(out / "sparse").points) <= 500
    with pytest.raises(InputError, match="kept no point"):
        export_workspace(run_dir, tmp_path / "empty", replace(preset_options("dtu"), photometric=0.999), progress=False)
