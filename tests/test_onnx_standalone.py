"""The exported ONNX file on its own: the whole graph from plain onnxruntime (and OpenVINO where installed)
gives finite depth equal to PyTorch's, on real DTU views and on a synthetic view, both bundled models.

The refinement's normals are normalised by ``max(|n|, eps)``; a border pixel beside a depth edge (its
replicated neighbours give zero vectors, its kept pairs span no plane) has a zero normal there.  The
exported graph once divided by ``|n|`` alone (the exporter's optimiser had dropped ``+ eps``): 0/0 normals
at such pixels, which some engines let through to the depth.  These tests look at every intermediate of
the refinement, not only at its output, since whether a NaN normal reaches the depth is up to an
engine's comparisons.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH, DEFAULT_MODEL_PATH, INPUT_NAMES, OUTPUT_NAMES
from tests.conftest import REPO, shared_path

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

#: The export's parity tolerance (relative depth error against PyTorch), as m3vsnet.export records it.
DEPTH_TOLERANCE = 1e-4
CHECKPOINTS = REPO / "training" / "configs"


def metadata(path: Path) -> dict[str, str]:
    return {entry.key: entry.value for entry in onnx.load(str(path), load_external_data=False).metadata_props}


def checkpoint_of(path: Path) -> Path:
    """The committed checkpoint the model was exported from (its metadata's SHA-256)."""
    digest = metadata(path)["checkpoint"].split("sha256:")[-1]
    for candidate in sorted(CHECKPOINTS.glob("*.pt")):
        if hashlib.sha256(candidate.read_bytes()).hexdigest() == digest:
            return candidate
    pytest.fail(f"{path.name} was exported from a checkpoint that is not in {CHECKPOINTS} (sha256 {digest})")


def with_every_intermediate(graph: bytes) -> tuple[bytes, list[str]]:
    """``graph`` with each node's outputs added as graph outputs, and their names."""
    proto = onnx.load_from_string(graph)
    names = [name for node in proto.graph.node for name in node.output if name]
    known = {value.name for value in proto.graph.output}
    for name in names:
        if name not in known:
            proto.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
    return proto.SerializeToString(), names


def non_finite_tensors(graph: bytes, feeds: dict[str, np.ndarray]) -> dict[str, int]:
    """Every floating-point intermediate of ``graph`` on ``feeds`` (onnxruntime): name -> non-finite count."""
    full, names = with_every_intermediate(graph)
    session = ort.InferenceSession(full, providers=["CPUExecutionProvider"])
    values = session.run(names, feeds)
    return {name: int((~np.isfinite(value)).sum()) for name, value in zip(names, values)
            if np.asarray(value).dtype.kind == "f" and not np.isfinite(value).all()}


def refine_stage(path: Path) -> bytes:
    return base64.b64decode(metadata(path)["stage_refine"])


def border_edge_depth(height: int = 16, width: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A depth map whose first row and column lie 20 % in front of the rest (a depth edge one pixel in
    from the border: the kept neighbour pairs of those border pixels span no plane), the inverse K of
    its grid and a random guide image."""
    rng = np.random.default_rng(0)
    depth = np.full((1, height, width), 600.0, np.float32)
    depth[:, 0, :] = depth[:, :, 0] = 500.0
    depth += rng.normal(0.0, 0.5, depth.shape).astype(np.float32)
    intrinsic = np.array([[1.2 * width, 0.0, width / 2], [0.0, 1.2 * width, height / 2], [0.0, 0.0, 1.0]])
    guide = rng.random((1, 3, height, width), dtype=np.float32)
    return depth, np.linalg.inv(intrinsic).astype(np.float32)[None], guide


@pytest.mark.parametrize("model_path", [DEMO_MODEL_PATH, DEFAULT_MODEL_PATH], ids=["d48", "d192"])
def test_the_refinement_has_no_nan_anywhere_at_a_border_depth_edge(model_path):
    depth, inv_k, guide = border_edge_depth()
    feeds = {"depth_initial": depth, "inv_intrinsics": inv_k, "guide": guide}
    assert non_finite_tensors(refine_stage(model_path), feeds) == {}
    torch = pytest.importorskip("torch")
    from m3vsnet.training.network import normals_from_depth, refine_depth, same_surface

    depth_t, inv_k_t = torch.from_numpy(depth), torch.from_numpy(inv_k)
    normals = normals_from_depth(depth_t, inv_k_t, same_surface(depth_t))
    degenerate = (normals == 0).all(dim=1)
    assert degenerate[0, 0, :].sum() >= 10 and degenerate[0, :, 0].sum() >= 8   # the case is exercised
    expected = refine_depth(depth_t, inv_k_t, torch.from_numpy(guide), float(metadata(model_path)["alpha1"]))[0]
    session = ort.InferenceSession(refine_stage(model_path), providers=["CPUExecutionProvider"])
    refined = session.run(None, feeds)[0]
    np.testing.assert_allclose(refined, expected.numpy(), rtol=1e-6)


# --- the whole graph on views ------------------------------------------------------------------
def synthetic_view_inputs(scene_dir: Path, view: int, depth_num: int, mean, std) -> dict[str, np.ndarray]:
    """A view of a synthetic scene and its 2 best sources (N=3)."""
    from m3vsnet.runtime.engine.inputs import network_inputs
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    scene = load_scene(scene_dir)
    ids = [view] + scene.sources(view, 2)
    images = [read_image(scene.views[i].image_path) for i in ids]
    cams = [scene.views[i].cam for i in ids]
    return network_inputs(images, cams, cams[0].depth_hypotheses(depth_num), mean, std)


def degenerate_pixels(model_path: Path, feeds: dict[str, np.ndarray]) -> int:
    """How many pixels of the model's initial depth on ``feeds`` get the zero normal (no neighbour pair on
    their surface spans a plane): the refinement's degenerate case."""
    torch = pytest.importorskip("torch")
    from m3vsnet.export.onnx_export import load_network
    from m3vsnet.training.network import normals_from_depth, same_surface

    with torch.inference_mode():
        depth = load_network(checkpoint_of(model_path))(*(torch.from_numpy(feeds[name]) for name in INPUT_NAMES))
        depth = depth["depth_initial"]
        normals = normals_from_depth(depth, torch.from_numpy(feeds["inv_intrinsics"]), same_surface(depth))
    return int((normals == 0).all(dim=1).sum())


def dtu_view_inputs(scene_dir: Path, view: int, scale: float, depth_num: int, mean, std) -> dict[str, np.ndarray]:
    """A real DTU view and its 2 best sources, resized by ``scale`` (K's first two rows scaled with it)."""
    import cv2

    from m3vsnet.runtime.engine.inputs import network_inputs
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    scene = load_scene(scene_dir)
    ids = [view] + scene.sources(view, 2)
    images, cams = [], []
    for i in ids:
        image = read_image(scene.views[i].image_path)
        cam = scene.views[i].cam
        if scale != 1.0:
            size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            intrinsic = cam.intrinsic.copy()
            intrinsic[:2] *= scale
            cam = dataclasses.replace(cam, intrinsic=intrinsic)
        images.append(image)
        cams.append(cam)
    return network_inputs(images, cams, cams[0].depth_hypotheses(depth_num), mean, std)


def check_whole_graph(model_path: Path, feeds: dict[str, np.ndarray]) -> None:
    """The whole graph from plain onnxruntime and OpenVINO (where installed): finite, equal to PyTorch's
    and the refinement's every intermediate finite."""
    torch = pytest.importorskip("torch")
    from m3vsnet.export.onnx_export import load_network, relative_error
    from m3vsnet.training.network import normals_from_depth, same_surface

    model = load_network(checkpoint_of(model_path))
    with torch.inference_mode():
        expected = model(*(torch.from_numpy(feeds[name]) for name in INPUT_NAMES))
        depth_initial = expected["depth_initial"]
        normals = normals_from_depth(depth_initial, torch.from_numpy(feeds["inv_intrinsics"]), same_surface(depth_initial))
    assert (normals == 0).all(dim=1).any(), "the view has no degenerate border pixel: it does not test the case"
    session = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    outputs = {"onnxruntime": dict(zip(OUTPUT_NAMES, session.run(list(OUTPUT_NAMES), feeds)))}
    try:
        import openvino
    except ImportError:
        openvino = None
    if openvino is not None:
        compiled = openvino.Core().compile_model(str(model_path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
        result = compiled(feeds)
        outputs["openvino"] = {output.get_any_name(): result[output] for output in compiled.outputs}
    for engine, values in outputs.items():
        for name in OUTPUT_NAMES:
            assert np.isfinite(values[name]).all(), f"{engine}: non-finite {name}"
            assert relative_error(values[name], expected[name].numpy()) <= DEPTH_TOLERANCE or name == "confidence"
        # The confidence sums the 4 hypotheses around the expected index: where that index lies on a rounding
        # boundary, a float difference picks the neighbouring window (a few pixels, a step of under 0.05).
        off = np.abs(values["confidence"] - expected["confidence"].numpy())
        assert np.mean(off > 1e-4) <= 1e-3 and off.max() < 0.05, f"{engine}: confidence off by up to {off.max():.3g}"
    guide_graph = base64.b64decode(metadata(model_path)["stage_features"])
    guides = ort.InferenceSession(guide_graph, providers=["CPUExecutionProvider"]).run(
        ["guides"], {"images": feeds["images"][0]})[0]
    refine_feeds = {"depth_initial": outputs["onnxruntime"]["depth_initial"], "inv_intrinsics": feeds["inv_intrinsics"],
                    "guide": guides[:1]}
    assert non_finite_tensors(refine_stage(model_path), refine_feeds) == {}


@pytest.mark.parametrize("model_path", [DEMO_MODEL_PATH, DEFAULT_MODEL_PATH], ids=["d48", "d192"])
def test_the_whole_graph_on_a_synthetic_view_is_finite_and_equals_pytorch(model_path, tmp_path):
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    # an object scene (seed 0, 320x256): its first view whose depth, by this model, has pixels with the zero
    # normal beside depth edges (which views do depends on the weights), so that the case is exercised
    info = metadata(model_path)
    scene = make_synthetic_scene(tmp_path / "scene", seed=0, width=320, height=256, num_views=12)
    mean, std = json.loads(info["image_mean"]), json.loads(info["image_std"])
    for view in range(12):
        feeds = synthetic_view_inputs(scene, view, int(info["depth_num"]), mean, std)
        if degenerate_pixels(model_path, feeds):
            break
    else:
        pytest.fail(f"no view of the scene gives {model_path.name}'s depth a degenerate pixel: the case is untested")
    check_whole_graph(model_path, feeds)


@pytest.mark.parametrize("model_path, view, scale", [(DEMO_MODEL_PATH, 0, 1.0), (DEFAULT_MODEL_PATH, 0, 0.5)],
                         ids=["d48-640x512", "d192-320x256"])
def test_the_whole_graph_on_a_real_dtu_view_is_finite_and_equals_pytorch(model_path, view, scale):
    scene = shared_path("dtu", "scan37_640")
    info = metadata(model_path)
    feeds = dtu_view_inputs(scene, view, scale, int(info["depth_num"]), json.loads(info["image_mean"]),
                            json.loads(info["image_std"]))
    check_whole_graph(model_path, feeds)


# --- the docs page's example -------------------------------------------------------------------
def onnx_page_example() -> str:
    text = (REPO / "docs" / "onnx.md").read_text()
    section = text.split("## Example: plain onnxruntime", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_docs_example_is_short():
    assert len(onnx_page_example().strip().splitlines()) <= 36


def test_the_docs_example_runs_as_written_and_gives_the_packages_depth(tmp_path, monkeypatch):
    """docs/onnx.md's example, run unchanged in a folder holding a model and DTU's scan37 (NumPy, OpenCV
    and onnxruntime only), gives the package's depth and confidence for the same views."""

    scene = shared_path("dtu", "scan37_640")
    (tmp_path / "scan37_640").symlink_to(scene.resolve())
    (tmp_path / DEMO_MODEL_PATH.name).symlink_to(DEMO_MODEL_PATH)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["example.py", DEMO_MODEL_PATH.name, "scan37_640"])
    namespace: dict = {"__name__": "__main__"}
    exec(compile(onnx_page_example(), "docs/onnx.md", "exec"), namespace)
    depth, confidence = namespace["depth"], namespace["confidence"]
    assert depth.shape == confidence.shape == (128, 160)

    from m3vsnet.runtime.engine.model import DepthModel

    ids = namespace["ids"]
    package = DepthModel(DEMO_MODEL_PATH, threads=1, backend="onnxruntime", precision="fp32", cpu_only=True)
    info = metadata(DEMO_MODEL_PATH)
    feeds = dtu_view_inputs(scene, ids[0], 1.0, package.info.depth_num, json.loads(info["image_mean"]),
                            json.loads(info["image_std"]))
    assert [ids[0]] + load_sources(scene, ids[0]) == list(ids)
    out = package.run(**feeds)
    assert np.isfinite(depth).all() and np.isfinite(confidence).all()
    np.testing.assert_allclose(depth, out["depth"][0], rtol=1e-4)
    np.testing.assert_allclose(confidence, out["confidence"][0], atol=1e-4)


def load_sources(scene: Path, view: int) -> list[int]:
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    return load_scene(scene).sources(view, 2)
