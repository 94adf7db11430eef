"""The DTU training layout loader (runtime/layouts/dtu.py): file names, cameras at 640x512, 7 lightings, errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import DATA
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import read_cam, write_cam
from m3vsnet.runtime.formats.images import write_image
from m3vsnet.runtime.formats.pairfile import write_pairs
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.geometry.cameras import look_at
from m3vsnet.runtime.layouts.dtu import DTU_LIGHTINGS, depth_path, find_scans, image_path, is_dtu_training_layout, \
    load_dtu_training

SHARED_SAMPLE = DATA / "dtu" / "train_sample_2view"


def make_layout(root: Path, scans=(3, 8), views=3, with_depth=True, seed=0) -> dict:
    """A small DTU training layout with analytic cameras: light ``l`` of view ``v`` of scan ``s`` is
    the constant image (s, v, 10 * l) so that every file can be recognised from its pixels."""
    rng = np.random.default_rng(seed)
    cams = {}
    for view in range(views):
        k = np.array([[361.5, 0, 80.2], [0, 360.4, 64.1], [0, 0, 1]])
        center = np.array([60.0 * view - 60.0, 0.0, -600.0])
        cams[view] = Camera(look_at(center, np.zeros(3), up=(0.0, -1.0, 0.0)), k, 425.0, 2.5)
        write_cam(root / "Cameras" / "train" / f"{view:08d}_cam.txt", cams[view])
    write_pairs(root / "Cameras" / "pair.txt",
                {v: [(s, 1.0 - 0.1 * s) for s in range(views) if s != v] for v in range(views)})
    for scan in scans:
        for view in range(views):
            for light in DTU_LIGHTINGS:
                image = np.zeros((512, 640, 3), np.uint8)
                image[...] = (scan, view, 10 * light)
                write_image(image_path(root, scan, view, light), image)
            if with_depth:
                write_pfm(depth_path(root, scan, view), rng.uniform(500, 800, (128, 160)).astype(np.float32))
    return cams


def test_generated_layout_reads_every_lighting_and_scales_cameras(tmp_path):
    cams = make_layout(tmp_path)
    assert is_dtu_training_layout(tmp_path)
    assert find_scans(tmp_path) == [3, 8]
    layout = load_dtu_training(tmp_path)
    assert layout.scans == [3, 8] and layout.views == [0, 1, 2]
    assert layout.lightings == tuple(range(7))
    # the files' K is for 160x128: the layout's cameras are for the 640x512 images
    for view, cam in cams.items():
        k = layout.cameras[view].intrinsic
        np.testing.assert_allclose(k[:2], cam.intrinsic[:2] * 4, rtol=1e-6)
        np.testing.assert_allclose(layout.cameras[view].extrinsic, cam.extrinsic, atol=1e-6)
    assert layout.sources(1, 2) == [0, 2]
    for light in DTU_LIGHTINGS:  # file name rect_{view+1:03d}_{light}: view 2 of scan 8
        image = layout.read_image(8, 2, light)
        assert image.shape == (512, 640, 3)
        assert tuple(image[0, 0]) == (8, 2, 10 * light)
    assert layout.read_depth(3, 1).shape == (128, 160)


def test_missing_pieces_are_input_errors_naming_the_file(tmp_path):
    make_layout(tmp_path, scans=(3,), views=2, with_depth=False)
    layout = load_dtu_training(tmp_path)
    assert layout.read_depth(3, 0) is None  # depth maps are optional (metrics only)
    image_path(tmp_path, 3, 1, 5).unlink()
    with pytest.raises(InputError, match="light 5") as err:
        load_dtu_training(tmp_path)
    assert "rect_002_5_r5000.png" in str(err.value)
    assert load_dtu_training(tmp_path, lightings=[0, 1]).lightings == (0, 1)
    with pytest.raises(InputError, match="scans \\[4\\]"):
        load_dtu_training(tmp_path, scans=[4])
    with pytest.raises(InputError, match="0..6"):
        load_dtu_training(tmp_path, lightings=[7])
    (tmp_path / "Cameras" / "train" / "00000001_cam.txt").write_text("extrinsic\n1 0 0\n")
    with pytest.raises(InputError) as err:
        load_dtu_training(tmp_path, lightings=[0])
    assert "00000001_cam.txt" in str(err.value)
    with pytest.raises(InputError, match="Cameras/train"):
        load_dtu_training(tmp_path / "Cameras")


def test_wrong_image_and_depth_sizes(tmp_path):
    make_layout(tmp_path, scans=(3,), views=2)
    write_image(image_path(tmp_path, 3, 0, 0), np.zeros((100, 120, 3), np.uint8))
    write_pfm(depth_path(tmp_path, 3, 1), np.ones((64, 80), np.float32))
    layout = load_dtu_training(tmp_path)
    with pytest.raises(InputError, match="120x100"):
        layout.read_image(3, 0, 0)
    with pytest.raises(InputError, match="80x64"):
        layout.read_depth(3, 1)


def test_real_dtu_sample_in_training_layout(tmp_path):
    """The shared two-view DTU training sample, rearranged into the layout, gives the documented camera."""
    if not SHARED_SAMPLE.is_dir():
        pytest.skip(f"needs {SHARED_SAMPLE} (a data set of docs/data.md; set M3VSNET_DATA to its folder)")
    root = tmp_path / "dtu"
    for view in (0, 1):
        target = root / "Cameras" / "train" / f"{view:08d}_cam.txt"
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SHARED_SAMPLE / f"{view:08d}_cam.txt", target)
        shutil.copy(SHARED_SAMPLE / f"depth_map_{view:04d}.pfm", depth_path(root, 1, view).parent.mkdir(
            parents=True, exist_ok=True) or depth_path(root, 1, view))
        for light in DTU_LIGHTINGS:  # the sample has light 0 only: stand it in for all seven
            image_path(root, 1, view, light).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(SHARED_SAMPLE / f"rect_{view + 1:03d}_0_r5000.png", image_path(root, 1, view, light))
    write_pairs(root / "Cameras" / "pair.txt", {0: [(1, 1.0)], 1: [(0, 1.0)]})
    layout = load_dtu_training(root)
    cam = layout.cameras[0]
    # README: f = 361.54125 = 1446.165 / 4, cx = 82.900625 at 160x128
    np.testing.assert_allclose(cam.intrinsic[0], [1446.165, 0, 331.6025], rtol=1e-7)
    assert cam.depth_min == 425.0 and cam.depth_interval == 2.5
    assert read_cam(SHARED_SAMPLE / "00000000_cam.txt").intrinsic[0, 0] == pytest.approx(361.54125)
    depth = layout.read_depth(1, 0)
    valid = depth > 0
    assert 0.78 < valid.mean() < 0.83  # README: 0.8088 valid
    assert 490 < depth[valid].min() and depth[valid].max() < 815
    # the ground truth agrees with the cameras: a valid pixel of view 0 at its depth lands in view 1
    v, u = np.argwhere(valid)[len(np.argwhere(valid)) // 2]
    point = cam.unproject(np.array([4.0 * u, 4.0 * v]), np.array(depth[v, u]))
    pix, z = layout.cameras[1].project(point)
    assert 0 <= pix[0] < 640 and 0 <= pix[1] < 512 and z > 0
    assert [layout.read_image(1, 0, light).shape for light in DTU_LIGHTINGS] == [(512, 640, 3)] * 7
