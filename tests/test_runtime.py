"""The torch-free runtime: model loading and checks, inputs, outputs, resume, memory refusal.

These tests use a tiny stand-in ONNX model built with ``onnx.helper`` that honours the model
contract (inputs, outputs, metadata) and outputs a known depth, so they run in milliseconds;
tests/test_export.py runs the real exported network through the same runtime.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from m3vsnet.runtime.layouts.mvsnet import load_scene
import pytest

from m3vsnet.runtime import Camera, DepthEstimator, InferOptions, InputError, infer_scene
from m3vsnet.runtime.engine.inputs import network_inputs
from m3vsnet.runtime.engine.memory import GIB, estimate_view_memory, fitting_size
from m3vsnet.runtime.engine.model import DepthModel
from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.formats.pairfile import read_pairs
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.formats.runfolder import view_outputs
from m3vsnet.runtime.geometry.cameras import depth_map_camera, relative_projections
from m3vsnet.runtime.synthetic import make_synthetic_scene

onnx = pytest.importorskip("onnx")

MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def stub_model(path: Path, depth_num: int = 8, num_views: str = "dynamic", metadata: dict | None = None) -> Path:
    """An ONNX model with the contract's signature whose depth is the mean hypothesis everywhere and
    whose confidence is the reference image's normalised red channel at 1/4 (average pooled)."""
    from onnx import TensorProto, helper

    n_dim = "N" if num_views == "dynamic" else int(num_views)
    inputs = [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, n_dim, 3, "H", "W"]),
              helper.make_tensor_value_info("proj_matrices", TensorProto.FLOAT, [1, "S", 4, 4]),
              helper.make_tensor_value_info("depth_values", TensorProto.FLOAT, [1, depth_num]),
              helper.make_tensor_value_info("inv_intrinsics", TensorProto.FLOAT, [1, 3, 3])]
    outputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, "h", "w"])
               for name in ("depth", "depth_initial", "confidence")]
    zero = helper.make_tensor("zero", TensorProto.INT64, [1], [0])
    one = helper.make_tensor("one", TensorProto.INT64, [1], [1])
    nodes = [
        helper.make_node("Gather", ["images", "zero"], ["ref5"], axis=1),                   # (1,1,3,H,W)
        helper.make_node("Squeeze", ["ref5", "one"], ["ref"]),                               # (1,3,H,W)
        helper.make_node("AveragePool", ["ref"], ["small"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Gather", ["small", "zero"], ["red4"], axis=1),                     # (1,1,h,w)
        helper.make_node("Squeeze", ["red4", "one"], ["red"]),                               # (1,h,w)
        helper.make_node("ReduceMean", ["depth_values"], ["mean_depth"], keepdims=0),
        helper.make_node("Mul", ["red", "fzero"], ["zeros"]),
        helper.make_node("Add", ["zeros", "mean_depth"], ["depth"]),
        helper.make_node("Identity", ["depth"], ["depth_initial"]),
        helper.make_node("Identity", ["red"], ["confidence"]),
    ]
    fzero = helper.make_tensor("fzero", TensorProto.FLOAT, [], [0.0])
    graph = helper.make_graph(nodes, "stub", inputs, outputs, initializer=[zero, one, fzero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    props = {"m3vsnet_version": "test", "depth_num": str(depth_num), "num_views": num_views,
             "image_mean": json.dumps(MEAN), "image_std": json.dumps(STD), "size_multiple": "32",
             "depth_scale": "4", "feature": "stub", "normal_depth": "false", "checkpoint": "none"}
    props.update(metadata or {})
    for key, value in props.items():
        if value is None:
            continue
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_synthetic_scene(tmp_path_factory.mktemp("rt") / "scene", seed=11, width=96, height=80, num_views=4)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    return stub_model(tmp_path_factory.mktemp("model") / "stub.onnx")


def test_scene_outputs_are_complete_and_consistent(scene, model_path, tmp_path):
    out = tmp_path / "out"
    summary = infer_scene(scene, out, InferOptions(model=model_path, progress=False))
    # 96x80 floored to multiples of 32 -> 96x64; every view done with 2 sources (N=3 by default).
    assert summary.input_size == (96, 64) and summary.num_views == 3
    assert sorted(summary.views_done) == [0, 1, 2, 3]
    pairs = read_pairs(out / "pair.txt")
    for ref in summary.views_done:
        paths = view_outputs(out, ref)
        assert all(p.is_file() for p in paths.values())
        depth = read_pfm(paths["depth"])
        cam = read_cam(paths["cam"])
        hyps = read_cam(scene / "cams" / f"{ref:08d}_cam.txt").depth_hypotheses(8)
        assert depth.shape == (16, 24)
        np.testing.assert_allclose(depth, hyps.mean(), rtol=1e-6)
        # The written camera is the 1/4 camera of the cropped input (80 -> 64 rows: 8 cut at the top).
        src_cam = read_cam(scene / "cams" / f"{ref:08d}_cam.txt")
        expected_k = src_cam.intrinsic.copy()
        expected_k[1, 2] -= 8
        expected_k[:2] /= 4
        np.testing.assert_allclose(cam.intrinsic, expected_k, rtol=1e-6)
        assert cam.depth_num == 8 and cam.depth_min == pytest.approx(hyps[0]) and cam.depth_max == pytest.approx(hyps[-1])
        # Confidence is the stub's normalised red channel of the image the network saw.
        from m3vsnet.runtime.formats.images import read_image
        seen = read_image(paths["image"]).astype(np.float32) / 255.0
        assert seen.shape == (64, 96, 3)
        red = ((seen[..., 0] - MEAN[0]) / STD[0]).reshape(16, 4, 24, 4).mean(axis=(1, 3))
        np.testing.assert_allclose(read_pfm(paths["confidence"]), red, atol=1e-5)
        # every usable source, best first (the network used the first two; fusion checks them all)
        assert [src for src, _ in pairs[ref]] == load_scene(scene).sources(ref)
    assert not list(out.rglob(".*")), "temporary files left behind"


def test_resume_skips_complete_views_and_redoes_incomplete(scene, model_path, tmp_path):
    out = tmp_path / "out"
    infer_scene(scene, out, InferOptions(model=model_path, progress=False))
    view_outputs(out, 2)["depth"].unlink()                    # view 2 interrupted before its last file
    stamp = view_outputs(out, 0)["depth"].stat().st_mtime_ns
    summary = infer_scene(scene, out, InferOptions(model=model_path, resume=True, progress=False))
    assert summary.views_done == [2] and sorted(summary.views_skipped) == [0, 1, 3]
    assert view_outputs(out, 0)["depth"].stat().st_mtime_ns == stamp
    assert view_outputs(out, 2)["depth"].is_file()


def test_mismatched_depth_num_and_views_are_clear_errors(scene, tmp_path):
    model = stub_model(tmp_path / "fixed.onnx", depth_num=8, num_views="3")
    with pytest.raises(InputError, match=r"exported with D=8 .* D=16 was asked; export it again with --depth-num 16"):
        infer_scene(scene, tmp_path / "o", InferOptions(model=model, depth_num=16, progress=False))
    with pytest.raises(InputError, match="takes exactly 3 views"):
        infer_scene(scene, tmp_path / "o", InferOptions(model=model, num_views=4, progress=False))
    est = DepthEstimator(model)
    images = [np.zeros((64, 64, 3), np.uint8)] * 3
    cams = [read_cam(scene / "cams" / f"{i:08d}_cam.txt") for i in range(3)]
    with pytest.raises(InputError, match="D=8 depth hypotheses, but D=5"):
        est.estimate(images, cams, depth_values=np.linspace(500, 600, 5))


def test_models_that_are_not_ours_are_refused(tmp_path):
    no_meta = stub_model(tmp_path / "plain.onnx", metadata={"depth_num": None, "image_mean": None})
    with pytest.raises(InputError, match="metadata depth_num, image_mean missing") as err:
        DepthModel(no_meta)
    assert str(no_meta) in str(err.value)
    lying = stub_model(tmp_path / "lying.onnx", depth_num=8, metadata={"depth_num": "16"})
    with pytest.raises(InputError, match="metadata says D=16 but its depth_values input takes 8"):
        DepthModel(lying)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model at all")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        DepthModel(garbage)
    with pytest.raises(InputError, match="model file is missing"):
        DepthModel(tmp_path / "absent.onnx")


def test_memory_refusal_names_a_size_that_fits(scene, model_path, tmp_path):
    estimate = estimate_view_memory(1600, 1184, 192, 3)
    budget = int(2.0 * GIB)
    assert estimate.bytes > budget
    fit = fitting_size(1600, 1184, 192, 3, budget)
    assert fit is not None and fit[0] % 32 == 0 and fit[1] % 32 == 0
    assert estimate_view_memory(*fit, 192, 3).bytes <= budget
    assert estimate_view_memory(fit[0] + 32, fit[1] + 32, 192, 3).bytes > budget
    est = DepthEstimator(stub_model(tmp_path / "d192.onnx", depth_num=192), max_memory=0.36)
    with pytest.raises(InputError, match=r"needs about .* GiB but only 0.4 GiB may be used; --max-side \d+ would fit"):
        infer_scene(scene, tmp_path / "o", InferOptions(progress=False), estimator=est)
    assert not (tmp_path / "o" / "depth").exists(), "nothing is written when the view cannot fit"


def test_network_inputs_match_camera_algebra(scene):
    cams = [read_cam(scene / "cams" / f"{i:08d}_cam.txt") for i in range(3)]
    images = [np.full((64, 96, 3), 255, np.uint8)] * 3
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(8), MEAN, STD)
    assert feeds["images"].shape == (1, 3, 3, 64, 96)
    np.testing.assert_allclose(feeds["images"][0, 0, :, 0, 0], (1 - np.array(MEAN)) / np.array(STD), rtol=1e-6)
    ref4 = depth_map_camera(cams[0])
    # A reference pixel lifted to depth z lands where the source camera projects that world point.
    u, v, z = 10.0, 7.0, 600.0
    world = ref4.unproject(np.array([u, v]), np.array(z))
    for proj, src in zip(feeds["proj_matrices"][0], cams[1:]):
        mapped = proj.astype(np.float64) @ np.array([u * z, v * z, z, 1.0])
        pix, depth = depth_map_camera(src).project(world)
        np.testing.assert_allclose(mapped[:2] / mapped[2], pix, rtol=1e-4)
        assert mapped[2] == pytest.approx(depth, rel=1e-5)
    np.testing.assert_allclose(feeds["inv_intrinsics"][0] @ ref4.intrinsic, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(feeds["proj_matrices"][0],
                               relative_projections(ref4, [depth_map_camera(c) for c in cams[1:]]))


def test_estimator_on_arrays_and_the_cli(scene, model_path, tmp_path):
    from m3vsnet.runtime.formats.images import read_image

    est = DepthEstimator(model_path, max_side=64)
    images = [read_image(scene / "images" / f"{i:08d}.png") for i in range(3)]
    cams: list[Camera] = [read_cam(scene / "cams" / f"{i:08d}_cam.txt") for i in range(3)]
    result = est.estimate(images, cams)
    assert result.image.shape == (32, 64, 3) and result.depth.shape == (8, 16)  # 96x80 -> 64x53 -> 64x32
    assert result.camera.intrinsic[0, 0] == pytest.approx(cams[0].intrinsic[0, 0] * 64 / 96 / 4)
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, "-m", "m3vsnet", "infer", str(scene), "--model", str(model_path),
                           "--out", str(out), "--only", "1,3", "--no-progress"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["views_done"] == [1, 3]
    proc = subprocess.run([sys.executable, "-m", "m3vsnet", "infer", str(scene), "--model", str(tmp_path / "x.onnx"),
                           "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 2 and "model file is missing" in proc.stderr and "Traceback" not in proc.stderr
