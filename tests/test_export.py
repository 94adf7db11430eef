"""Export (checkpoint -> verified ONNX) and the real network through the torch-free runtime.

* export + ``m3vsnet infer`` in a subprocess where importing torch fails;
* parity with PyTorch at two resolutions, D=192 and D=160;
* a briefly trained model's runtime depth beats the depth-range midpoint on a synthetic scene;
* bad checkpoints and failing parity are refused with clear errors, writing nothing.
"""

from __future__ import annotations

import base64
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
from m3vsnet.runtime.engine.backends import cpu_has_int8  # noqa: E402
from m3vsnet.runtime.engine.inputs import network_inputs  # noqa: E402
from m3vsnet.runtime.engine.model import INT8_HEAD, DepthModel  # noqa: E402
from m3vsnet.runtime.formats.images import read_image  # noqa: E402
from m3vsnet.runtime.formats.pfm import read_pfm  # noqa: E402
from m3vsnet.runtime.layouts.mvsnet import load_scene  # noqa: E402
from m3vsnet.runtime.synthetic import make_synthetic_scene  # noqa: E402
from m3vsnet.runtime.synthetic import synthetic_views  # noqa: E402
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
                             "--out", str(model_path), "--no-int8"], capture_output=True, text=True)
    assert export.returncode == 0, export.stderr[-3000:]
    assert INT8_HEAD not in DepthEstimator(model_path).info.metadata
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
    report = export_checkpoint(checkpoint, out, depth_num, exporter="torchscript", verify_cases=cases,
                               int8=depth_num == 192)  # the int8 head once (it is tested below)
    assert [(c["width"], c["height"], c["num_views"]) for c in report.parity] == list(cases)
    assert report.max_depth_error < DEPTH_TOLERANCE
    est = DepthEstimator(out)
    assert est.info.depth_num == depth_num
    with pytest.raises(InputError, match=f"exported with D={depth_num}"):
        est.model.check_request(depth_num=depth_num - 8)
    assert (INT8_HEAD in est.info.metadata) == (depth_num == 192)
    if depth_num == 192 and cpu_has_int8():
        check_int8_head(out, cases)


def check_int8_head(path: Path, cases) -> None:
    """The model at ``path`` carries an int8 head: quantised convolutions, its recipe, its error measured on
    the verification views, and the runtime runs it near the fp32 depth (at a size it was not measured at)."""
    import onnx

    meta = DepthEstimator(path, backend="onnxruntime", precision="fp32").info.metadata
    head = onnx.load_from_string(base64.b64decode(meta[INT8_HEAD]))
    ops = [node.op_type for node in head.graph.node]
    assert ops.count("QuantizeLinear") >= 10 and ops.count("Conv") == 11   # all but the logits' conv quantised
    assert json.loads(meta["int8_recipe"])["format"] == "QDQ"
    measured = json.loads(meta["precision_errors"])["int8@onnxruntime"]
    assert measured["pixels"] == sum(w * h // 16 for w, h, _ in cases)
    # a toy model (40 steps on one view): int8 is much further from fp32 than on the trained model
    # (tests/test_backends.py bounds that); here only: close everywhere, and really quantised
    assert measured["within_1pct"] >= 0.5 and measured["within_0.1pct"] < 1 and measured["max_rel"] < 0.1
    images, cams = synthetic_views(128, 96, 3)
    fp32 = DepthModel(path, threads=1, backend="onnxruntime", precision="fp32")
    int8 = DepthModel(path, threads=1, backend="onnxruntime", precision="int8")
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(fp32.info.depth_num), IMAGE_MEAN, IMAGE_STD)
    expected, actual = fp32.run(**feeds)["depth"], int8.run(**feeds)["depth"]
    relative = np.abs(actual - expected) / expected
    assert relative.mean() < 0.02 and relative.max() < 0.1 and not np.array_equal(actual, expected)


def test_quantize_adds_an_int8_head_without_torch(checkpoint, tmp_path):
    """``m3vsnet quantize`` on a model exported without int8 (torch not importable): the head is added, the
    file rewritten atomically, ``--precision int8`` runs; a file that is not a model is a one-line error
    that leaves it as it was."""
    model_path = tmp_path / "model.onnx"
    export_checkpoint(checkpoint, model_path, TRAIN_D, exporter="torchscript", verify_cases=((64, 64, 3),), int8=False)
    before = DepthEstimator(model_path).info.metadata
    proc = run_cli_without_torch("quantize", model_path, "--threads", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    errors = json.loads(proc.stdout)["precision_errors"]
    after = DepthEstimator(model_path).info.metadata
    assert INT8_HEAD in after and after["stage_head"] == before["stage_head"] and after["checkpoint"] == before["checkpoint"]
    assert json.loads(after["precision_errors"]) == errors
    if cpu_has_int8():
        assert "int8@onnxruntime" in errors
        est = DepthEstimator(model_path, backend="onnxruntime", precision="int8")
        assert est.model.stage_precision["head"] == "int8"
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not a model")
    proc = run_cli_without_torch("quantize", broken)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert str(broken) in proc.stderr and broken.read_bytes() == b"not a model"
    assert not list(tmp_path.glob("*.tmp*"))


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
