"""Scene layouts read as they are: IDR / NeuS ``cameras.npz`` (and NeRF ``transforms.json``).

A synthetic scene written in each layout gives the cameras of its MVSNet layout (to 1e-9), depth ranges
that hold every depth its views see, and the depth maps its MVSNet layout gives with the same ranges and
sources; ``info``, ``reconstruct`` and training read the layouts with no conversion.  The real BK building
(``$M3VSNET_DATA/bk_building``, IDR) decomposes into the cameras its README states.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.pairfile import write_pairs
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.layouts.idr import load_idr_scene
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.layouts.scenes import read_scene, scene_layout
from m3vsnet.runtime.sources.inputs import classify
from m3vsnet.runtime.synthetic import make_synthetic_scene

SIZE = (128, 96)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return make_synthetic_scene(tmp_path_factory.mktemp("layouts") / "mvsnet", seed=31, kind="object",
                                width=SIZE[0], height=SIZE[1], num_views=5)


def bounding_sphere(scene_dir: Path) -> tuple[np.ndarray, float]:
    """A sphere around the scene's ground-truth surface points (what IDR's preprocessing makes)."""
    points = read_ply(scene_dir / "gt" / "points.ply").points.astype(np.float64)
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    return centre, float(np.linalg.norm(points - centre, axis=1).max()) * 1.05


def write_idr(scene_dir: Path, out: Path) -> Path:
    """The synthetic scene in the IDR layout: image/NNN.png, cameras.npz (world_mat_i = K [R | t], 4x4,
    scaled by an arbitrary factor as IDR's files may be; scale_mat_i = the bounding sphere)."""
    scene = load_scene(scene_dir)
    centre, radius = bounding_sphere(scene_dir)
    scale_mat = np.eye(4)
    scale_mat[:3, :3] *= radius
    scale_mat[:3, 3] = centre
    arrays = {}
    (out / "image").mkdir(parents=True)
    for index, view_id in enumerate(scene.view_ids):
        view = scene.views[view_id]
        shutil.copyfile(view.image_path, out / "image" / f"{index:03d}.png")
        world_mat = np.eye(4)
        world_mat[:3, :4] = (0.5 + index) * view.cam.intrinsic @ view.cam.extrinsic[:3, :4]
        arrays[f"world_mat_{index}"] = world_mat
        arrays[f"scale_mat_{index}"] = scale_mat
    np.savez(out / "cameras.npz", **arrays)
    return out


def assert_same_cameras(scene, reference) -> None:
    assert scene.view_ids == reference.view_ids
    for view_id in reference.view_ids:
        a, b = scene.views[view_id].cam, reference.views[view_id].cam
        assert np.abs(a.intrinsic - b.intrinsic).max() <= 1e-9 * np.abs(b.intrinsic).max()
        assert np.abs(a.rotation - b.rotation).max() <= 1e-9
        assert np.abs(a.translation - b.translation).max() <= 1e-9 * max(1.0, np.abs(b.translation).max())
        assert scene.views[view_id].size == reference.views[view_id].size


def assert_ranges_hold_truth(scene, scene_dir: Path) -> None:
    """Every depth a view sees (the exact ground truth) lies inside the view's depth range."""
    for view_id, view in scene.views.items():
        depth = read_pfm(scene_dir / "gt" / "depth" / f"{view_id:08d}.pfm")
        seen = depth[depth > 0]
        assert seen.size > 0
        assert view.cam.depth_min <= seen.min() and seen.max() <= view.cam.resolved_depth_max(), view_id


def assert_sources_sensible(scene, reference) -> None:
    """Each view's best source is among the best three of the exact (depth-map) view selection."""
    for view_id in scene.view_ids:
        best = scene.sources(view_id, 1)
        assert best and best[0] in reference.sources(view_id, 3), (view_id, scene.pairs[view_id])


def mvsnet_twin(scene, scene_dir: Path, out: Path) -> Path:
    """The MVSNet layout of the synthetic scene with the layout's depth ranges and sources (its own cameras
    and images): what must give the same depth maps as the layout read as it is."""
    reference = load_scene(scene_dir)
    (out / "cams").mkdir(parents=True)
    shutil.copytree(scene_dir / "images", out / "images")
    for view_id, view in reference.views.items():
        cam = scene.views[view_id].cam
        write_cam(out / "cams" / f"{view_id:08d}_cam.txt",
                  replace(view.cam, depth_min=cam.depth_min, depth_interval=cam.depth_interval,
                          depth_num=cam.depth_num, depth_max=cam.depth_max))
    write_pairs(out / "pair.txt", scene.pairs)
    return out


def assert_same_depth_maps(layout_dir: Path, twin_dir: Path, tmp_path: Path) -> None:
    options = InferOptions(model=DEMO_MODEL_PATH, progress=False, num_views=3)
    # A cam file cannot say that a layout's range is a bound of the scene (Camera.range_bound), which auto
    # samples linearly: the twin gets the spacing the layout's views get by default.
    chosen = {view.cam.depth_sampling() for view in read_scene(layout_dir).views.values()}
    assert len(chosen) == 1
    a = infer_scene(layout_dir, tmp_path / "run_layout", options)
    b = infer_scene(twin_dir, tmp_path / "run_twin", replace(options, depth_sampling=chosen.pop()))
    assert a.views_done == b.views_done and len(a.views_done) >= 3
    for view_id in a.views_done:
        depth_a = read_pfm(tmp_path / "run_layout" / "depth" / f"{view_id:08d}.pfm")
        depth_b = read_pfm(tmp_path / "run_twin" / "depth" / f"{view_id:08d}.pfm")
        assert np.all(np.isfinite(depth_a))
        # The twin's cam files hold 9 significant digits, the network computes in float32: equal inside to a
        # small fraction of the hypotheses' spacing (about 11 mm at D=48); at the border, where the
        # refinement's neighbourhood leaves the map, a few pixels may move further.
        difference = np.abs(depth_a - depth_b) / np.abs(depth_b)
        assert np.median(difference) < 1e-5 and difference[2:-2, 2:-2].max() <= 1e-3
        assert np.mean(difference <= 1e-3) >= 0.98


# --- IDR / NeuS --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def idr_scene(synthetic, tmp_path_factory) -> Path:
    return write_idr(synthetic, tmp_path_factory.mktemp("idr") / "idr")


def test_idr_layout_gives_the_mvsnet_cameras(idr_scene, synthetic):
    assert scene_layout(idr_scene) == "idr" and classify(idr_scene) == "idr"
    scene = read_scene(idr_scene)
    reference = load_scene(synthetic)
    assert_same_cameras(scene, reference)
    assert_ranges_hold_truth(scene, synthetic)
    assert_sources_sensible(scene, reference)


def test_idr_layout_gives_the_mvsnet_depth_maps(idr_scene, synthetic, tmp_path):
    scene = read_scene(idr_scene)
    assert_same_depth_maps(idr_scene, mvsnet_twin(scene, synthetic, tmp_path / "twin"), tmp_path)


def test_idr_faults_name_the_file(idr_scene, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(idr_scene, broken)
    arrays = dict(np.load(broken / "cameras.npz"))
    del arrays["scale_mat_2"]
    arrays["world_mat_1"] = np.zeros((4, 4))
    np.savez(broken / "cameras.npz", **arrays)
    with pytest.raises(InputError, match="cameras.npz") as caught:
        load_idr_scene(broken)
    assert "world_mat_1" in str(caught.value)
    scene = load_idr_scene(broken, strict=False)
    assert sorted(scene.views) == [0, 3, 4]
    assert [p.message.split(" (")[0] for p in scene.problems] == [
        "world_mat_1: the projection matrix is singular or has a non-finite number", "view 2 has no scale_mat_2"]
    (broken / "cameras.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable NumPy"):
        load_idr_scene(broken)


def test_training_reads_the_idr_layout_as_it_is(idr_scene, synthetic):
    torch = pytest.importorskip("torch")
    from m3vsnet.training.datasets import MVSNetScenesDataset, detect_data_kind

    assert detect_data_kind(idr_scene) == "mvsnet"
    dataset = MVSNetScenesDataset(idr_scene, num_views=3, depth_num=48, width=SIZE[0], height=SIZE[1])
    reference = MVSNetScenesDataset(synthetic, num_views=3, depth_num=48, width=SIZE[0], height=SIZE[1])
    sample, twin = dataset[0], reference[0]
    assert torch.equal(sample["images"][0], twin["images"][0])  # the reference image, as read
    assert torch.allclose(sample["intrinsics"][0], twin["intrinsics"][0])
    assert torch.allclose(sample["extrinsics"][0], twin["extrinsics"][0])
    cam = read_scene(idr_scene).views[0].cam
    assert sample["depth_values"][0] == pytest.approx(cam.depth_min) and sample["depth_values"][-1] == pytest.approx(
        cam.depth_max)
    assert dataset.describe(0).startswith("idr view 0")


def test_train_runs_on_the_idr_layout_as_it_is(idr_scene, tmp_path):
    """``m3vsnet train --data`` an IDR scene: two steps through the same reader, no converted copy."""
    pytest.importorskip("torch")
    from m3vsnet.cli import main

    run = tmp_path / "run"
    assert main(["train", "--data", str(idr_scene), "--out", str(run), "--resolution", "64x64", "--depth-num", "8",
                 "--max-steps", "2", "--workers", "0", "--threads", "1", "--no-feature-loss", "--no-validate",
                 "--no-progress"]) == 0
    rows = (run / "train_log.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 and (run / "last.pt").is_file()
    assert sorted(p.name for p in idr_scene.iterdir()) == ["cameras.npz", "image"]


def test_reconstruct_runs_on_the_idr_layout(idr_scene, tmp_path):
    from m3vsnet.cli import main

    out = tmp_path / "out"
    assert main(["reconstruct", str(idr_scene), "--out", str(out), "--model", str(DEMO_MODEL_PATH), "--quiet"]) == 0
    assert (out / "idr" / "points.ply").is_file()
    assert not (out / "idr" / "scene").exists()  # no converted copy
    assert len(read_ply(out / "idr" / "points.ply").points) > 100


def test_info_describes_the_idr_layout(idr_scene, capsys):
    from m3vsnet.cli import main

    assert main(["info", str(idr_scene)]) == 0
    text = capsys.readouterr().out
    assert "IDR / NeuS layout" in text and "5 valid" in text


# --- the real BK building (IDR) ----------------------------------------------------------------------
def test_bk_building_cameras_decompose_as_its_readme_says():
    root = shared_path("bk_building")
    scene = read_scene(root)
    assert len(scene.views) == 43 and scene_layout(root) == "idr"
    arrays = np.load(root / "cameras.npz")
    for view_id, view in scene.views.items():
        projection = arrays[f"world_mat_{view_id}"].astype(np.float64)[:3]
        recomposed = view.cam.intrinsic @ view.cam.extrinsic[:3]
        scale = projection[2, :3] @ view.cam.rotation[2]  # P's own factor
        assert np.abs(scale * recomposed - projection).max() <= 1e-9 * np.abs(projection).max()
        assert np.abs(view.cam.rotation @ view.cam.rotation.T - np.eye(3)).max() < 1e-9
        assert np.linalg.det(view.cam.rotation) > 0
        k = view.cam.intrinsic
        assert k[0, 0] == pytest.approx(1561.7, abs=0.1) and k[1, 1] == pytest.approx(1561.7, abs=0.1)
        assert (k[0, 2], k[1, 2]) == (pytest.approx(810, abs=0.5), pytest.approx(340, abs=0.5))
        assert abs(k[0, 1]) < 1e-3 * k[0, 0]
        distance = np.linalg.norm(view.cam.center - np.array([2.695, -0.623, 10.359]))
        assert 9 <= distance <= 13  # "camera centres lie 9-13 units from the centre"
    # views 000 and 001 are the same photograph with almost the same camera
    assert np.linalg.norm(scene.views[0].cam.center - scene.views[1].cam.center) < 1e-2


@pytest.mark.shared
def test_reconstruct_runs_on_the_real_bk_building(tmp_path):
    """Four views of the real facade reconstructed as the folder is (no converted copy): the fused points lie
    inside the scene's bounding sphere and nearly all on the building (inside each view's mask)."""
    import cv2

    from m3vsnet.cli import main
    from m3vsnet.runtime.layouts.idr import read_cameras_npz, sphere_of

    root = shared_path("bk_building")
    out = tmp_path / "out"
    assert main(["reconstruct", str(root), "--out", str(out), "--only", "10,11,12,13", "--max-side", "320",
                 "--quiet"]) == 0
    assert not (out / "bk_building" / "scene").exists()
    points = read_ply(out / "bk_building" / "points.ply").points.astype(np.float64)
    assert len(points) > 1000
    centre, radius = sphere_of(read_cameras_npz(root / "cameras.npz")["scale_mat_0"])
    assert np.mean(np.linalg.norm(points - centre, axis=1) <= radius) >= 0.99
    scene = read_scene(root)
    for view_id in (10, 13):
        view = scene.views[view_id]
        mask = cv2.imread(str(root / "mask" / f"{view_id:03d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        footprint = 2 * round(4 * view.size[0] / 320) + 1  # one depth-map pixel at --max-side 320, each side
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((footprint, footprint), np.uint8)) > 0
        pixels, depth = view.cam.project(points)
        seen = (depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < view.size[0] - 0.5) & (pixels[:, 1] >= 0) & \
            (pixels[:, 1] < view.size[1] - 0.5)
        cols, rows = np.rint(pixels[seen]).astype(int).T
        # the mask (dilated) covers 55-60 % of the image; the depth kept inside each view's mask keeps the
        # blanked background out of the cloud
        assert seen.mean() > 0.5 and mask[rows, cols].mean() >= 0.99, mask[rows, cols].mean()


def test_bk_building_depth_ranges_hold_its_visual_hull():
    """The points of the bounding sphere that at least ten views see and that lie inside the mask of every view
    that sees them (the object's visual hull) lie inside every view's depth range; the hull is a real part of
    the sphere."""
    import cv2

    from m3vsnet.runtime.layouts.bounded import sphere_samples, visible
    from m3vsnet.runtime.layouts.idr import read_cameras_npz, sphere_of

    root = shared_path("bk_building")
    scene = read_scene(root)
    centre, radius = sphere_of(read_cameras_npz(root / "cameras.npz")["scale_mat_0"])
    points = sphere_samples(centre, radius, side=40)
    inside, views = np.ones(len(points), bool), np.zeros(len(points), int)
    for view_id, view in scene.views.items():
        mask = cv2.imread(str(root / "mask" / f"{view_id:03d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        pixels, _ = view.cam.project(points)
        seen = visible(view.cam, view.size, points)
        cols = np.clip(np.rint(pixels[:, 0]), 0, view.size[0] - 1).astype(int)
        rows = np.clip(np.rint(pixels[:, 1]), 0, view.size[1] - 1).astype(int)
        inside &= ~seen | mask[rows, cols]
        views += seen
    hull = points[inside & (views >= 10)]
    assert 0.01 * len(points) < len(hull) < 0.5 * len(points), (len(hull), len(points))
    for view in scene.views.values():
        depth = (hull @ view.cam.rotation.T + view.cam.translation)[:, 2]
        assert view.cam.depth_min < depth.min() and depth.max() < view.cam.resolved_depth_max()


# --- NeRF / instant-ngp / nerfstudio transforms.json -----------------------------------------------------
def write_nerf(scene_dir: Path, out: Path, distortion: dict | None = None, points: bool = False) -> Path:
    """The synthetic scene as a transforms.json: OpenGL camera-to-world poses, per-frame intrinsics with
    pixel centres at i + 0.5, instant-ngp's box (aabb_scale, scale, offset) around the bounding sphere;
    ``distortion`` keys shared by every frame; ``points``: the ground-truth cloud as nerfstudio's sparse points."""
    scene = load_scene(scene_dir)
    centre, radius = bounding_sphere(scene_dir)
    scale = 0.5 / radius
    data = {"aabb_scale": 1, "scale": scale, "offset": (0.5 - centre * scale).tolist(), **(distortion or {}),
            "frames": []}
    (out / "images").mkdir(parents=True)
    for index, view_id in enumerate(scene.view_ids):
        view = scene.views[view_id]
        shutil.copyfile(view.image_path, out / "images" / f"frame_{index:05d}.png")
        k = view.cam.intrinsic
        c2w = np.linalg.inv(view.cam.extrinsic) @ np.diag([1.0, -1.0, -1.0, 1.0])
        data["frames"].append({"file_path": f"images/frame_{index:05d}.png", "transform_matrix": c2w.tolist(),
                               "fl_x": k[0, 0], "fl_y": k[1, 1], "cx": k[0, 2] + 0.5, "cy": k[1, 2] + 0.5,
                               "w": view.size[0], "h": view.size[1]})
    if points:
        shutil.copyfile(scene_dir / "gt" / "points.ply", out / "sparse_pc.ply")
        data["ply_file_path"] = "sparse_pc.ply"
    (out / "transforms.json").write_text(json.dumps(data, indent=1))
    return out


@pytest.fixture(scope="module")
def nerf_scene(synthetic, tmp_path_factory) -> Path:
    return write_nerf(synthetic, tmp_path_factory.mktemp("nerf") / "nerf")


def test_nerf_layout_gives_the_mvsnet_cameras(nerf_scene, synthetic):
    assert scene_layout(nerf_scene) == "nerf" and classify(nerf_scene) == "nerf"
    scene = read_scene(nerf_scene)
    reference = load_scene(synthetic)
    assert_same_cameras(scene, reference)
    assert_ranges_hold_truth(scene, synthetic)
    assert_sources_sensible(scene, reference)
    assert all(view.correction is None for view in scene.views.values())  # no distortion keys: images as stored


def test_nerf_sparse_points_give_the_depth_ranges(synthetic, tmp_path):
    box_scene = read_scene(write_nerf(synthetic, tmp_path / "box"))
    scene = read_scene(write_nerf(synthetic, tmp_path / "points", points=True))
    assert_ranges_hold_truth(scene, synthetic)
    assert_sources_sensible(scene, load_scene(synthetic))
    for view_id, view in scene.views.items():  # the points' percentiles are tighter than the box
        box = box_scene.views[view_id].cam
        assert view.cam.resolved_depth_max() - view.cam.depth_min < box.resolved_depth_max() - box.depth_min


def test_nerf_layout_gives_the_mvsnet_depth_maps(nerf_scene, synthetic, tmp_path):
    scene = read_scene(nerf_scene)
    assert_same_depth_maps(nerf_scene, mvsnet_twin(scene, synthetic, tmp_path / "twin"), tmp_path)


def test_a_bound_range_is_sampled_linearly_and_sparse_points_by_their_ratio(nerf_scene, idr_scene, synthetic,
                                                                            tmp_path):
    """A NeRF box and an IDR sphere give ranges wider than the rule's ratio because the cameras stand near the
    bound, not because the object is deep: auto samples them linearly; nerfstudio's sparse points give the
    surfaces' range, read by the ratio as a cam file's is."""
    from m3vsnet.runtime.geometry.cameras import INVERSE_DEPTH_RATIO

    box = read_scene(nerf_scene)
    ratios = [view.cam.resolved_depth_max() / view.cam.depth_min for view in box.views.values()]
    assert min(ratios) > INVERSE_DEPTH_RATIO  # the box's corners come close to the cameras
    for view in box.views.values():
        assert view.cam.range_bound == "box" and view.cam.depth_sampling() == "linear"
        assert view.cam.depth_sampling("inverse") == "inverse"
        assert replace(view.cam, range_bound=None).depth_sampling() == "inverse"  # as its twin's cam file reads
    assert all(view.cam.range_bound == "sphere" for view in read_scene(idr_scene).views.values())
    points = read_scene(write_nerf(synthetic, tmp_path / "points", points=True))
    assert all(view.cam.range_bound is None for view in points.views.values())
    # a box the cameras stand inside (an unbounded scene's) is as deep as the scene around them: the ratio rules
    around = tmp_path / "around"
    shutil.copytree(nerf_scene, around)
    data = json.loads((around / "transforms.json").read_text())
    centres = np.array([view.cam.center for view in box.views.values()])
    data["aabb"] = [(centres.min(axis=0) - 2000).tolist(), (centres.max(axis=0) + 2000).tolist()]
    (around / "transforms.json").write_text(json.dumps(data))
    for view in read_scene(around).views.values():
        assert view.cam.range_bound is None and view.cam.depth_sampling() == "inverse"


def test_nerf_box_linear_depth_is_closer_to_the_truth_than_inverse(nerf_scene, synthetic, tmp_path, caplog):
    """Why a bound is sampled linearly, on the exact geometry: over the same box ranges the default (auto:
    linear) depth maps are closer to the true depth than inverse-depth ones, which spend the planes on the
    empty space between the cameras and the object."""
    import logging

    caplog.set_level(logging.INFO, logger="m3vsnet")
    errors = {}
    for sampling in ("auto", "inverse"):
        run = tmp_path / sampling
        infer_scene(nerf_scene, run, InferOptions(model=DEMO_MODEL_PATH, progress=False, num_views=3,
                                                  depth_sampling=sampling))
        relative = []
        for view_id in read_scene(nerf_scene).view_ids:
            depth = read_pfm(run / "depth" / f"{view_id:08d}.pfm")
            truth = read_pfm(synthetic / "gt" / "depth" / f"{view_id:08d}.pfm")[2::4, 2::4][:depth.shape[0], :depth.shape[1]]
            seen = truth > 0
            relative.append(np.abs(depth[seen] - truth[seen]) / truth[seen])
        errors[sampling] = float(np.median(np.concatenate(relative)))
    assert "linear for 5 views" in caplog.text and "ranges from the scene's box, not its surfaces" in caplog.text
    assert errors["auto"] < 0.02 and errors["auto"] < errors["inverse"], errors


def test_nerf_distortion_is_undone_as_for_a_colmap_camera(synthetic, tmp_path):
    """instant-ngp's k1 k2 p1 p2: the new pinhole K and the undistorted pixels are those of the COLMAP path
    for an OPENCV camera of the same parameters (both put pixel centres at i + 0.5)."""
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.layouts.colmap import ColmapCamera
    from m3vsnet.runtime.sources.undistort import Undistortion

    coefficients = {"k1": -0.12, "k2": 0.03, "p1": 0.001, "p2": -0.0015}
    root = write_nerf(synthetic, tmp_path / "distorted", distortion=coefficients)
    scene = read_scene(root)
    frames = json.loads((root / "transforms.json").read_text())["frames"]
    for view_id, view in scene.views.items():
        frame = frames[view_id]
        camera = ColmapCamera(1, "OPENCV", *view.size, np.array([frame["fl_x"], frame["fl_y"], frame["cx"],
                                                                 frame["cy"], *coefficients.values()]))
        colmap = Undistortion(camera)
        assert np.abs(view.cam.intrinsic - colmap.new_intrinsic).max() < 1e-9
        assert np.array_equal(view.read_image(), colmap.undistort_image(read_image(view.image_path)))
        assert not np.array_equal(view.read_image(), read_image(view.image_path))


def test_nerf_shared_intrinsics_from_the_field_of_view(synthetic, tmp_path):
    """The original NeRF's files: camera_angle_x alone (shared), file paths without a suffix, the training
    split's file; the principal point at the image centre."""
    root = write_nerf(synthetic, tmp_path / "blender")
    data = json.loads((root / "transforms.json").read_text())
    width = data["frames"][0]["w"]
    focal = data["frames"][0]["fl_x"]
    for frame in data["frames"]:
        frame["file_path"] = "./" + frame["file_path"][:-4]
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            del frame[key]
    data["camera_angle_x"] = 2 * np.arctan(0.5 * width / focal)
    (root / "transforms.json").unlink()
    (root / "transforms_train.json").write_text(json.dumps(data))
    scene = read_scene(root)
    k = scene.views[0].cam.intrinsic
    assert k[0, 0] == pytest.approx(focal, rel=1e-12) and k[1, 1] == pytest.approx(focal, rel=1e-12)
    height = scene.views[0].size[1]
    assert (k[0, 2], k[1, 2]) == (pytest.approx((width - 1) / 2), pytest.approx((height - 1) / 2))


def test_nerf_faults_name_the_file(nerf_scene, tmp_path):
    from m3vsnet.runtime.layouts.nerf import load_nerf_scene

    broken = tmp_path / "broken"
    shutil.copytree(nerf_scene, broken)
    data = json.loads((broken / "transforms.json").read_text())
    data["frames"][1]["file_path"] = "images/missing.png"
    data["frames"][2]["transform_matrix"] = [[1, 0], [0, 1]]
    data["frames"][3]["w"] = 999
    (broken / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="transforms.json") as caught:
        load_nerf_scene(broken)
    assert "frame 1" in str(caught.value) and "missing" in str(caught.value)
    scene = load_nerf_scene(broken, strict=False)
    assert sorted(scene.views) == [0, 4] and len(scene.problems) == 3
    data["camera_model"] = "OPENCV_FISHEYE"
    (broken / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="OPENCV_FISHEYE is not read"):
        load_nerf_scene(broken)
    (broken / "transforms.json").write_text("{")
    with pytest.raises(InputError, match="not a readable JSON"):
        load_nerf_scene(broken)


def test_reconstruct_and_info_run_on_the_nerf_layout(nerf_scene, tmp_path, capsys):
    from m3vsnet.cli import main

    out = tmp_path / "out"
    assert main(["reconstruct", str(nerf_scene), "--out", str(out), "--model", str(DEMO_MODEL_PATH), "--quiet"]) == 0
    assert len(read_ply(out / "nerf" / "points.ply").points) > 100
    assert not (out / "nerf" / "scene").exists()  # no converted copy
    capsys.readouterr()
    assert main(["info", str(nerf_scene)]) == 0
    assert "NeRF transforms.json" in capsys.readouterr().out


def test_idr_a_nan_in_a_world_matrix_is_named_as_such(idr_scene, tmp_path, capsys):
    broken = tmp_path / "nan"
    shutil.copytree(idr_scene, broken)
    arrays = dict(np.load(broken / "cameras.npz"))
    arrays["world_mat_1"][0, 1] = np.nan
    np.savez(broken / "cameras.npz", **arrays)
    from m3vsnet.cli import main

    assert main(["infer", str(broken), "--out", str(tmp_path / "run"), "--model", str(DEMO_MODEL_PATH), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(broken / "cameras.npz") in err, err
    assert "world_mat_1 must be a finite matrix: 1 of its entries are not finite (NaN or infinite)" in err, err
    assert "not of shape" not in err


def test_idr_masks_keep_the_depth_inside_them(idr_scene, tmp_path):
    """IDR's DTU names its masks apart from its images (mask/000.png beside image/000000.png): the i-th each."""
    import cv2

    masked = tmp_path / "masked"
    shutil.copytree(idr_scene, masked)
    (masked / "mask").mkdir()
    for index, image in enumerate(sorted((masked / "image").iterdir())):
        mask = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
        mask[: SIZE[1] // 2] = 255  # the top half is the object
        cv2.imwrite(str(masked / "mask" / f"{index:03d}.png"), mask)
    scene = load_idr_scene(masked)
    assert [view.mask_path.name for view in scene.views.values()] == [f"{i:03d}.png" for i in range(5)]
    out = tmp_path / "run"
    infer_scene(masked, out, InferOptions(model=DEMO_MODEL_PATH, progress=False))
    for view_id in scene.views:
        depth = read_pfm(out / "depth" / f"{view_id:08d}.pfm")
        assert not depth[depth.shape[0] // 2:].any() and (depth[: depth.shape[0] // 2 - 1] > 0).mean() > 0.9


@pytest.mark.shared
def test_the_bk_building_carries_a_mask_for_every_view():
    scene = load_idr_scene(shared_path("bk_building"))
    assert scene.views and all(view.mask_path is not None for view in scene.views.values())


def _edited_nerf(nerf_scene: Path, out: Path, edit) -> Path:
    shutil.copytree(nerf_scene, out)
    data = json.loads((out / "transforms.json").read_text())
    edit(data, out)
    (out / "transforms.json").write_text(json.dumps(data))
    return out


def _infer_error(scene: Path, tmp_path: Path, capsys) -> str:
    from m3vsnet.cli import main

    assert main(["infer", str(scene), "--out", str(tmp_path / "run"), "--model", str(DEMO_MODEL_PATH), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(scene / "transforms.json") in err, err
    assert not (tmp_path / "run").exists()
    return err


def test_nerf_a_focal_length_of_zero_is_named(nerf_scene, tmp_path, capsys):
    def zero_focal(data, root):
        data["frames"][2]["fl_x"] = 0

    err = _infer_error(_edited_nerf(nerf_scene, tmp_path / "zero", zero_focal), tmp_path, capsys)
    assert "frame 2 (images/frame_00002.png): the focal length must be positive, not fl_x=0" in err, err


def test_nerf_a_path_without_suffix_finds_any_image_suffix_and_says_which_it_tried(nerf_scene, tmp_path, capsys):
    import cv2

    def jpeg_without_suffix(data, root):
        for frame in data["frames"]:
            png = root / frame["file_path"]
            cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
            png.unlink()
            frame["file_path"] = "./" + frame["file_path"][:-4]

    root = _edited_nerf(nerf_scene, tmp_path / "jpeg", jpeg_without_suffix)
    scene = read_scene(root)
    assert [view.image_path.name for view in scene.views.values()] == [f"frame_{i:05d}.jpg" for i in range(5)]
    (root / "images" / "frame_00003.jpg").unlink()
    err = _infer_error(root, tmp_path, capsys)
    assert "frame 3: its image ./images/frame_00003 is missing (tried ./images/frame_00003 and ./images/frame_00003 " \
           "with .jpg, .jpeg, .png, .bmp, .tif, .tiff, .webp, in either case)" in err, err


def test_nerf_two_frames_naming_one_image_with_other_poses_are_refused(nerf_scene, tmp_path, capsys):
    def twice(data, root):
        data["frames"][3]["file_path"] = data["frames"][1]["file_path"]

    err = _infer_error(_edited_nerf(nerf_scene, tmp_path / "twice", twice), tmp_path, capsys)
    assert "frames 1 and 3 name the same image images/frame_00001.png with different cameras" in err, err

    def repeated(data, root):  # the same frame listed twice: read once
        data["frames"].append(dict(data["frames"][1]))

    scene = read_scene(_edited_nerf(nerf_scene, tmp_path / "repeated", repeated))
    assert sorted(scene.views) == [0, 1, 2, 3, 4]


def test_nerf_frames_all_on_one_pose_are_refused_as_such(nerf_scene, tmp_path, capsys):
    def one_pose(data, root):
        for frame in data["frames"]:
            frame["transform_matrix"] = data["frames"][0]["transform_matrix"]

    err = _infer_error(_edited_nerf(nerf_scene, tmp_path / "one_pose", one_pose), tmp_path, capsys)
    assert "all 5 frames have their camera at one place" in err and "no depth can be triangulated" in err, err


@pytest.mark.parametrize("box", ["default", "aabb-elsewhere"])
def test_nerf_a_box_the_cameras_do_not_look_at_is_refused_naming_the_keys(nerf_scene, tmp_path, capsys, box):
    def unnormalised(data, root):  # the synthetic scene is in mm, its cameras ~600 units from the origin
        for key in ("scale", "offset", "aabb_scale"):
            data.pop(key)
        if box == "aabb-elsewhere":
            data["aabb"] = [[-20, -20, -5], [-10, -10, 5]]  # 10 units wide, ~600 away: a sliver of each view

    err = _infer_error(_edited_nerf(nerf_scene, tmp_path / box, unnormalised), tmp_path, capsys)
    source = "instant-ngp's box (no \"aabb\"; \"scale\" 0.33" if box == "default" else "the \"aabb\" box"
    assert source in err and "not what they look at" in err and "\"ply_file_path\"" in err, err
    assert "\"aabb\": [[xmin, ymin, zmin], [xmax, ymax, zmax]]" in err


def test_adapt_and_pseudo_labels_take_the_layouts_as_they_are(idr_scene, nerf_scene, tmp_path):
    """What adapt and pseudo-label read a scene through: the input itself (no conversion folder made), then
    the training dataset of the train test above."""
    from m3vsnet.pseudo_labels import find_label_scenes
    from m3vsnet.runtime.sources.inputs import input_scene

    for scene in (idr_scene, nerf_scene):
        assert input_scene(scene, tmp_path / "scene") == scene
        assert find_label_scenes(scene) == [scene]
    assert not (tmp_path / "scene").exists()
