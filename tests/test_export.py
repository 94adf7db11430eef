"""Export (checkpoint -> verified ONNX) and the real network through the torch-free runtime.

* export + ``m3vsnet infer`` in a subprocess where importing torch fails;
* parity with PyTorch at two resolutions, D=192 and D=160;
* a briefly trained model's runtime depth beats the depth-range midpoint on a synthetic scene;
* bad checkpoints and failing parity are refused with clear errors, writing nothing.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from torchless import run_cli_without_torch  # noqa: E402

from m3vsnet.export.onnx_export import DEPTH_TOLERANCE, export_checkpoint, export_model, relative_error  # noqa: E402
from m3vsnet.runtime import DepthEstimator, InputError  # noqa: E402
from m3vsnet.runtime.images import read_image  # noqa: E402
from m3vsnet.runtime.inference import network_inputs  # noqa: E402
from m3vsnet.runtime.pfm import read_pfm  # noqa: E402
from m3vsnet.runtime.scene import load_scene  # noqa: E402
from m3vsnet.runtime.synthetic import make_synthetic_scene  # noqa: E402
from m3vsnet.training.checkpoint import save_checkpoint  # noqa: E402
from m3vsnet.training.geometry import IMAGE_MEAN, IMAGE_STD, network_inputs as torch_network_inputs  # noqa: E402
from m3vsnet.training.loss import LossConfig, MultiMetricLoss  # noqa: E402
from m3vsnet.training.network import M3VSNet  # noqa: E402

WIDTH, HEIGHT, TRAIN_D, TRAIN_STEPS = 128, 96, 16, 40



def scene_tensors(scene, ref: int, depth_num: int):
    """images01 (1,3,3,H,W), intrinsics, extrinsics and hypotheses of ``ref`` and its 2 best sources."""
    ids = [ref] + scene.sources(ref, 2)
    images = torch.stack([torch.from_numpy(read_image(scene.views[i].image_path)).permute(2, 0, 1).float() / 255
                          for i in ids])[None]
    intrinsics = torch.tensor(np.stack([scene.views[i].cam.intrinsic for i in ids]), dtype=torch.float32)[None]
    extrinsics = torch.tensor(np.stack([scene.views[i].cam.extrinsic for i in ids]), dtype=torch.float32)[None]
    depth_values = torch.from_numpy(scene.views[ref].cam.depth_hypotheses(depth_num))[None]
    return images, intrinsics, extrinsics, depth_values


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_synthetic_scene(tmp_path_factory.mktemp("exp") / "scene", seed=3, width=WIDTH, height=HEIGHT,
                                num_views=4)


@pytest.fixture(scope="module")
def checkpoint(scene, tmp_path_factory) -> Path:
    """A model overfitted for a few dozen steps on one view of the scene with the multi-metric loss
    (pixel-wise terms: photometric + gradient, SSIM; no VGG weights offline, and the edge-aware
    smoothness on raw depth dominates at this tiny 32x24 depth grid)."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = M3VSNet()
    loss_fn = MultiMetricLoss(LossConfig(feature=False, smooth=False))
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    images, intrinsics, extrinsics, depth_values = scene_tensors(load_scene(scene), 0, TRAIN_D)
    proj, inv_k = torch_network_inputs(intrinsics, extrinsics)
    normalised = (images - torch.tensor(IMAGE_MEAN).view(3, 1, 1)) / torch.tensor(IMAGE_STD).view(3, 1, 1)
    for _ in range(TRAIN_STEPS):
        out = model(normalised, proj, depth_values, inv_k)
        loss, _ = loss_fn(images, intrinsics, extrinsics, out["depth"])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    path = tmp_path_factory.mktemp("ckpt") / "trained.pt"
    save_checkpoint(path, model, optimizer, None, TRAIN_STEPS, 0, {"test": "overfit one view"})
    return path


def test_export_then_runtime_without_torch(scene, checkpoint, tmp_path):
    model_path = tmp_path / "model.onnx"
    export = subprocess.run([sys.executable, "-m", "m3vsnet", "export", str(checkpoint), "--depth-num", str(TRAIN_D),
                             "--out", str(model_path)], capture_output=True, text=True)
    assert export.returncode == 0, export.stderr[-3000:]
    out = tmp_path / "out"
    infer = run_cli_without_torch("infer", scene, "--model", model_path, "--out", out, "--no-progress",
                                  "--backend", "onnxruntime", "--precision", "fp32")
    assert infer.returncode == 0, infer.stderr[-3000:]
    summary = json.loads(infer.stdout)
    assert summary["views_done"] == [0, 1, 2, 3] and summary["input_size"] == [WIDTH, HEIGHT]

    est = DepthEstimator(model_path)
    meta = est.info.metadata
    assert est.info.depth_num == TRAIN_D and est.info.num_views is None
    assert meta["checkpoint"].startswith("trained.pt sha256:") and meta["exporter"] in ("dynamo", "torchscript")
    assert json.loads(meta["image_mean"]) == list(IMAGE_MEAN) and int(meta["opset"]) >= 18
    assert max(c["depth_rel_error"] for c in json.loads(meta["verification"])["cases"]) < DEPTH_TOLERANCE

    # The runtime's depth is PyTorch's depth on the same views (whole runtime path, this resolution).
    loaded = load_scene(scene)
    network = M3VSNet()
    network.load_state_dict(torch.load(checkpoint, weights_only=True)["model_state"])
    network.eval()
    errors, midpoint_errors = [], []
    for ref in summary["views_done"]:
        ids = [ref] + loaded.sources(ref, 2)
        images = [read_image(loaded.views[i].image_path) for i in ids]
        cams = [loaded.views[i].cam for i in ids]
        feeds = network_inputs(images, cams, cams[0].depth_hypotheses(TRAIN_D), IMAGE_MEAN, IMAGE_STD)
        with torch.inference_mode():
            expected = network(*(torch.from_numpy(feeds[k]) for k in
                                 ("images", "proj_matrices", "depth_values", "inv_intrinsics")))["depth"][0].numpy()
        depth = read_pfm(out / "depth" / f"{ref:08d}.pfm")
        assert relative_error(depth, expected) < DEPTH_TOLERANCE
        truth = read_pfm(scene / "gt" / "depth_4" / f"{ref:08d}.pfm")
        valid = truth > 0
        hyps = cams[0].depth_hypotheses(TRAIN_D)
        errors.append(np.abs(depth - truth)[valid].mean())
        midpoint_errors.append(np.abs((hyps[0] + hyps[-1]) / 2 - truth)[valid].mean())
    # Sanity of geometry and camera wiring: the trained view (0) and the scene on average beat the midpoint.
    assert errors[0] < midpoint_errors[0]
    assert np.mean(errors) < np.mean(midpoint_errors)


@pytest.mark.parametrize("depth_num", [192, 160])
def test_parity_at_two_resolutions(checkpoint, depth_num, tmp_path):
    out = tmp_path / f"d{depth_num}.onnx"
    cases = ((64, 64, 3), (128, 96, 4))
    report = export_checkpoint(checkpoint, out, depth_num, exporter="torchscript", verify_cases=cases)
    assert [(c["width"], c["height"], c["num_views"]) for c in report.parity] == list(cases)
    assert report.max_depth_error < DEPTH_TOLERANCE
    est = DepthEstimator(out)
    assert est.info.depth_num == depth_num
    with pytest.raises(InputError, match=f"exported with D={depth_num}"):
        est.model.check_request(depth_num=depth_num - 8)


def test_bad_checkpoints_are_refused(checkpoint, tmp_path, capsys):
    from m3vsnet.cli import main

    not_ours = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, not_ours)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(checkpoint.read_bytes()[:5000])
    other_arch = tmp_path / "plain.pt"
    state = torch.load(checkpoint, weights_only=True)
    state["model_state"] = M3VSNet(feature="plain").state_dict()
    torch.save(state, other_arch)
    for path, reason in ((not_ours, "not an m3vsnet checkpoint"), (truncated, "truncated or damaged"),
                         (other_arch, "different architecture")):
        target = tmp_path / f"{path.stem}.onnx"
        assert main(["export", str(path), "--depth-num", "16", "--out", str(target)]) == 2
        err = capsys.readouterr().err
        assert reason in err and str(path) in err and "Traceback" not in err
        assert not target.exists()


def test_export_refuses_a_model_that_fails_parity(tmp_path):
    out = tmp_path / "strict.onnx"
    with pytest.raises(InputError, match="refusing to write the model"):
        export_model(M3VSNet(feature="plain", normal_depth=False), out, 16, exporter="torchscript",
                     verify_cases=((64, 64, 3),), tolerance=0.0)
    assert not out.exists() and not list(tmp_path.iterdir())
