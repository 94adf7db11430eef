"""Scene layouts read as they are: IDR / NeuS ``cameras.npz`` (and NeRF ``transforms.json``).

A synthetic scene written in each layout gives the cameras of its MVSNet layout (to 1e-9), depth ranges
that hold every depth its views see, and the depth maps its MVSNet layout gives with the same ranges and
sources; ``info``, ``reconstruct`` and training read the layouts with no conversion.  The real BK building
(``../shared/data/bk_building``, IDR) decomposes into the cameras its README states.
"""

from __future__ import annotations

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
    a = infer_scene(layout_dir, tmp_path / "run_layout", options)
    b = infer_scene(twin_dir, tmp_path / "run_twin", options)
    assert a.views_done == b.views_done and len(a.views_done) >= 3
    for view_id in a.views_done:
        depth_a = read_pfm(tmp_path / "run_layout" / "depth" / f"{view_id:08d}.pfm")
        depth_b = read_pfm(tmp_path / "run_twin" / "depth" / f"{view_id:08d}.pfm")
        assert np.all(np.isfinite(depth_a))
        assert np.abs(depth_a - depth_b).max() <= 1e-4 * np.abs(depth_b).max()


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
    assert [p.message.split(" (")[0] for p in scene.problems] == ["world_mat_1: the projection matrix is singular "
                                                                  "or has a non-finite number", "view 2 has no scale_mat_2"]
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
