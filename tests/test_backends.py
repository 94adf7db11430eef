"""Backend and precision selection (runtime/engine/backends.py), the CUDA path with its provider list mocked,
and bf16's and int8's depth agreement with fp32 on a synthetic scene (where OpenVINO and a bf16 CPU,
or an int8 CPU, are here)."""

from __future__ import annotations

import base64
import json
import subprocess
import sys

import numpy as np
import pytest

from m3vsnet.runtime.engine import backends
from m3vsnet.runtime.engine.backends import CUDA_PROVIDER, cpu_has_bf16, cpu_has_int8, openvino_installed, select
from m3vsnet.runtime.engine.inputs import network_inputs
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH, INT8_HEAD, DepthModel
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.synthetic import make_synthetic_scene

AMX = {"avx512f", "amx_bf16", "amx_tile", "amx_int8", "avx512_vnni"}
ZEN = {"avx2", "avx512f"}          # no bf16 arithmetic, no int8 dot products
ZEN4 = {"avx2", "avx512f", "avx512_vnni", "avx512_bf16"}
CPU = ["CPUExecutionProvider"]
#: a model whose bf16 depth was measured close to fp32 on both kinds of bf16 unit
MEASURED_WELL = {"amx_bf16": 0.99, "avx512_bf16": 0.99}
GPU = [CUDA_PROVIDER, "CPUExecutionProvider"]
bf16_here = pytest.mark.skipif(not (openvino_installed() and cpu_has_bf16()),
                               reason="needs OpenVINO and a CPU with AMX-BF16 or AVX512-BF16")
int8_here = pytest.mark.skipif(not cpu_has_int8(), reason="needs a CPU with VNNI or AMX-INT8")


@pytest.mark.parametrize("backend, precision, flags, has_openvino, providers, expected", [
    ("auto", "auto", AMX, False, CPU, ("onnxruntime", "cpu", "fp32")),     # base install
    ("auto", "auto", AMX, True, CPU, ("openvino", "cpu", "bf16")),
    ("auto", "auto", {"avx512_bf16"}, True, CPU, ("openvino", "cpu", "bf16")),
    ("auto", "auto", ZEN, True, CPU, ("openvino", "cpu", "fp32")),         # CPU lacks bf16
    ("auto", "fp32", AMX, True, CPU, ("openvino", "cpu", "fp32")),
    ("onnxruntime", "auto", AMX, True, CPU, ("onnxruntime", "cpu", "fp32")),
    ("openvino", "bf16", AMX, True, CPU, ("openvino", "cpu", "bf16")),
    ("auto", "bf16", AMX, True, GPU, ("openvino", "cpu", "bf16")),           # bf16 asked: the CPU's
    ("auto", "auto", AMX, True, GPU, ("onnxruntime", "cuda", "fp32")),      # onnxruntime-gpu present
    ("onnxruntime", "fp32", ZEN, False, GPU, ("onnxruntime", "cuda", "fp32")),
    ("openvino", "auto", AMX, True, GPU, ("openvino", "cpu", "bf16")),
    ("auto", "auto", ZEN4, True, CPU, ("openvino", "cpu", "bf16")),          # auto never picks int8
    ("auto", "int8", AMX, True, CPU, ("openvino", "cpu", "int8")),
    ("auto", "int8", ZEN4, False, CPU, ("onnxruntime", "cpu", "int8")),      # base install: onnxruntime's
    ("onnxruntime", "int8", AMX, True, CPU, ("onnxruntime", "cpu", "int8")),
    ("auto", "int8", {"avx_vnni"}, True, GPU, ("openvino", "cpu", "int8")),  # int8 is a CPU head
])
def test_selection(backend, precision, flags, has_openvino, providers, expected):
    chosen = select(backend, precision, flags=flags, has_openvino=has_openvino, providers=providers,
                    bf16_agreement=MEASURED_WELL)
    assert (chosen.backend, chosen.device, chosen.precision) == expected
    assert chosen.reason


#: CPU kinds as their flags show them (lscpu): what ``auto`` picks on each
AVX2_ONLY = {"avx", "avx2", "fma", "f16c"}                              # e.g. an AMD EPYC VM without AVX-512
SAPPHIRE_RAPIDS = {"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile", "amx_int8"}
ARM = {"fp", "asimd", "asimddp", "sve"}


@pytest.mark.parametrize("flags, agreement, expected, why", [
    (AVX2_ONLY, {"avx512_bf16": 0.99, "amx_bf16": 0.99}, "fp32", "no amx_bf16 or avx512_bf16"),
    (ZEN, {"avx512_bf16": 0.99}, "fp32", "no amx_bf16 or avx512_bf16"),
    (ARM, {"avx512_bf16": 0.99}, "fp32", "no amx_bf16 or avx512_bf16"),
    (ZEN4, {"avx512_bf16": 0.9822, "amx_bf16": 0.9662}, "bf16", "98.2 %"),        # the bundled model's measures
    (SAPPHIRE_RAPIDS, {"avx512_bf16": 0.9822, "amx_bf16": 0.9662}, "fp32", "only 96.6 %"),  # AMX's bf16 is used there
    (SAPPHIRE_RAPIDS, {"amx_bf16": 0.97}, "bf16", "97.0 %"),                     # the limit itself passes
    (AMX, {"avx512_bf16": 0.99}, "fp32", "not measured on real views"),           # AMX not measured
    (ZEN4, None, "fp32", "not measured on real views"),                           # a model never measured
])
def test_auto_picks_bf16_only_where_measured_accurate_enough(flags, agreement, expected, why):
    """auto on OpenVINO: bf16 needs the CPU's bf16 unit and the model's measured real-view agreement on
    that kind of unit (AMX first) of at least 97 %; every other CPU gets fp32, with the reason."""
    chosen = select("auto", "auto", flags=flags, has_openvino=True, providers=CPU, bf16_agreement=agreement)
    assert (chosen.backend, chosen.device, chosen.precision) == ("openvino", "cpu", expected)
    assert why in chosen.reason
    if expected == "fp32" and backends.cpu_has_bf16(flags):          # asking still gets bf16 there
        assert select("auto", "bf16", flags=flags, has_openvino=True, providers=CPU).precision == "bf16"


def test_bf16_unit_prefers_amx():
    assert backends.bf16_unit(SAPPHIRE_RAPIDS) == "amx_bf16"
    assert backends.bf16_unit(ZEN4) == "avx512_bf16"
    assert backends.bf16_unit(AVX2_ONLY) is None


def test_the_bundled_models_measures_are_read_and_name_their_results_files(tmp_path):
    """The measured agreement of the bundled model: read per unit, each entry naming a committed
    results file; a missing or broken table measures nothing (auto then stays fp32)."""
    from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH
    from m3vsnet.runtime.runs.fingerprint import file_sha256

    table = json.loads(backends.MEASURED_AGREEMENT_FILE.read_text())
    for entry in table.values():
        for measured in entry["bf16"].values():
            assert (backends.MEASURED_AGREEMENT_FILE.parents[2] / measured["results"]).is_file()
    measured = backends.measured_bf16_agreement(file_sha256(DEFAULT_MODEL_PATH))
    # every kind of unit is measured on a CPU that has it: the bundled model's entry names at least one
    assert measured and set(measured) <= {"amx_bf16", "avx512_bf16"} and all(0 < v <= 1 for v in measured.values())
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert backends.measured_bf16_agreement("0" * 64, broken) == {}
    assert backends.measured_bf16_agreement("0" * 64) == {}


def test_cpu_only_never_picks_cuda():
    chosen = select("auto", "auto", cpu_only=True, flags=ZEN, has_openvino=False, providers=GPU)
    assert (chosen.backend, chosen.device) == ("onnxruntime", "cpu")


@pytest.mark.parametrize("backend, precision, flags, has_openvino, message", [
    ("openvino", "auto", AMX, False, "OpenVINO is not installed .*m3vsnet\\[openvino\\]"),
    ("auto", "bf16", ZEN, True, "neither AMX-BF16 nor AVX512-BF16"),
    ("openvino", "bf16", ZEN, True, "neither AMX-BF16 nor AVX512-BF16"),
    ("onnxruntime", "bf16", AMX, True, "onnxruntime's CPU provider has no bf16"),
    ("auto", "bf16", AMX, False, "needs the OpenVINO backend, which is not installed"),
    ("auto", "int8", ZEN, True, "--precision int8: this CPU has no int8 dot-product instructions"),
    ("onnxruntime", "int8", {"avx2"}, False, "no int8 dot-product instructions"),
    ("openvino", "int8", AMX, False, "OpenVINO is not installed"),
    ("tensorrt", "auto", AMX, True, "--backend must be one of"),
    ("auto", "fp16", AMX, True, "--precision must be one of"),
])
def test_requests_that_cannot_be_met_are_clear_errors(backend, precision, flags, has_openvino, message):
    with pytest.raises(InputError, match=message):
        select(backend, precision, flags=flags, has_openvino=has_openvino, providers=CPU)


def test_bf16_and_int8_flags():
    assert cpu_has_bf16({"amx_bf16"}) and cpu_has_bf16({"avx512_bf16"})
    assert not cpu_has_bf16(ZEN) and not cpu_has_bf16(set())
    assert all(cpu_has_int8({flag}) for flag in ("amx_int8", "avx512_vnni", "avx_vnni", "asimddp"))
    assert not cpu_has_int8(ZEN) and not cpu_has_int8({"amx_bf16"})
    assert isinstance(backends.cpu_flags(), frozenset)


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    return make_synthetic_scene(tmp_path_factory.mktemp("backends") / "s", seed=31, width=320, height=256,
                                num_views=3)


@pytest.fixture(scope="module")
def feeds(scene_root):
    """The network inputs of a synthetic view at 320x256 with two sources (the demo model's D)."""
    scene = load_scene(scene_root)
    ids = [0] + scene.sources(0, 2)
    model = DepthModel(DEMO_MODEL_PATH, threads=1, backend="onnxruntime", precision="fp32")
    return network_inputs([read_image(scene.views[i].image_path) for i in ids], [scene.views[i].cam for i in ids],
                          scene.views[0].cam.depth_hypotheses(model.info.depth_num), model.info.image_mean,
                          model.info.image_std)


@pytest.fixture(scope="module")
def fp32(feeds) -> dict[str, np.ndarray]:
    return DepthModel(DEMO_MODEL_PATH, threads=1, backend="onnxruntime", precision="fp32").run(**feeds)


def test_cuda_provider_runs_the_whole_graph(monkeypatch, feeds, fp32):
    """With onnxruntime-gpu's provider listed, auto runs the whole graph on it (here onnxruntime falls back
    to its CPU provider, so the depth is the fp32 depth)."""
    monkeypatch.setattr(backends, "onnxruntime_providers", lambda: GPU)
    model = DepthModel(DEMO_MODEL_PATH, threads=1)
    assert model.selection.device == "cuda" and not model.has_stages
    assert "whole graph" in model.describe_run() and "CUDA" in model.describe_run()
    np.testing.assert_allclose(model.run(**feeds)["depth"], fp32["depth"], rtol=1e-4)


def test_openvino_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(backends, "openvino_installed", lambda: False)
    with pytest.raises(InputError, match="OpenVINO is not installed"):
        DepthModel(DEMO_MODEL_PATH, threads=1, backend="openvino")
    assert DepthModel(DEMO_MODEL_PATH, threads=1).selection.backend in ("onnxruntime",)


def test_infer_refuses_bf16_on_onnxruntime_in_one_line(tmp_path):
    scene = make_synthetic_scene(tmp_path / "s", seed=3, width=96, height=64, num_views=3)
    proc = subprocess.run([sys.executable, "-m", "m3vsnet", "infer", str(scene), "--out", str(tmp_path / "o"),
                           "--backend", "onnxruntime", "--precision", "bf16"], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--precision bf16" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()                                # nothing written


@pytest.mark.skipif(not openvino_installed(), reason="needs OpenVINO")
def test_openvino_fp32_equals_onnxruntime(feeds, fp32):
    model = DepthModel(DEMO_MODEL_PATH, threads=1, backend="openvino", precision="fp32")
    assert set(model.stage_precision.values()) == {"fp32"}
    out = model.run(**feeds)
    # the refinement's depth-edge test is a hard decision: where a neighbour lies at the 5 % limit, a 1e-6
    # difference of the engines flips it; the unrefined depth and nearly every refined pixel agree exactly
    np.testing.assert_allclose(out["depth_initial"], fp32["depth_initial"], rtol=1e-4)
    assert _share_within(out["depth"], fp32["depth"], 1e-4) >= 0.999
    np.testing.assert_allclose(out["confidence"], fp32["confidence"], atol=1e-3)
    tiled = model.run(**feeds, tile=24)  # a second window shape: its own compiled model
    assert _share_within(tiled["depth"], fp32["depth"], 1e-4) >= 0.999


def _share_within(depth: np.ndarray, reference: np.ndarray, relative: float) -> float:
    return float(np.mean(np.abs(depth.astype(np.float64) - reference) <= relative * np.abs(reference)))


@bf16_here
def test_bf16_depth_agrees_with_fp32(feeds, fp32):
    """bf16 in the head, the features and the refinement in fp32: the depth within 0.1 % of fp32's on
    nearly every pixel (measured 100 % at D=192 on DTU), and the export's measurement is in the
    model and printed."""
    model = DepthModel(DEMO_MODEL_PATH, threads=1, backend="openvino", precision="bf16")
    assert model.stage_precision == {"features": "fp32", "head": "bf16", "refine": "fp32"}
    out = model.run(**feeds)
    relative = np.abs(out["depth"].astype(np.float64) - fp32["depth"]) / fp32["depth"]
    assert np.mean(relative <= 1e-3) >= 0.98
    assert np.mean(relative < 1e-2) >= 0.999   # the refinement's edge test may flip a pixel or two
    assert not np.array_equal(out["depth"], fp32["depth"])           # bf16 really ran
    measured = json.loads(model.info.metadata["precision_errors"])["bf16"]
    assert measured["within_0.1pct"] >= 0.98 and 0 < measured["max_rel"] < 0.05  # (a flipped edge pixel: ~1e-2)
    assert "bf16 vs fp32 at export: depth within 0.1 %" in model.describe_run()


@int8_here
@pytest.mark.parametrize("backend", ["onnxruntime", pytest.param("openvino", marks=pytest.mark.skipif(
    not openvino_installed(), reason="needs OpenVINO"))])
def test_int8_depth_agrees_with_fp32(backend, feeds, fp32, scene_root):
    """The model's int8 head (calibrated at export) on either engine: the depth within 1 % of fp32's on
    nearly every pixel and within 0.1 % on most (the export measured 72 % at D=48, 96 % at D=192), no
    worse against the ground truth, and the export's measurement printed."""
    model = DepthModel(DEMO_MODEL_PATH, threads=1, backend=backend, precision="int8")
    assert model.stage_precision == {"features": "fp32", "head": "int8", "refine": "fp32"}
    out = model.run(**feeds)
    relative = np.abs(out["depth"].astype(np.float64) - fp32["depth"]) / fp32["depth"]
    assert np.mean(relative <= 1e-3) >= 0.6 and np.mean(relative <= 1e-2) >= 0.97
    assert not np.array_equal(out["depth_initial"], fp32["depth_initial"])   # int8 really ran
    assert np.abs(out["confidence"] - fp32["confidence"]).mean() < 0.02
    truth = read_pfm(scene_root / "gt" / "depth_4" / "00000000.pfm")
    valid = truth > 0
    error, fp32_error = (np.abs(d[0] - truth)[valid].mean() for d in (out["depth"], fp32["depth"]))
    assert error <= 1.05 * fp32_error
    measured = json.loads(model.info.metadata["precision_errors"])[f"int8@{backend}"]
    assert 0.6 <= measured["within_0.1pct"] < 1 and measured["pixels"] > 0
    assert f"int8 vs fp32 at export: depth within 0.1 % on {measured['within_0.1pct'] * 100:.2f}" in model.describe_run()


@int8_here
def test_infer_runs_int8_and_says_so(tmp_path):
    scene = make_synthetic_scene(tmp_path / "s", seed=3, width=96, height=64, num_views=3)
    proc = subprocess.run([sys.executable, "-m", "m3vsnet", "infer", str(scene), "--out", str(tmp_path / "o"),
                           "--model", str(DEMO_MODEL_PATH), "--backend", "onnxruntime", "--precision", "int8",
                           "--no-progress", "--threads", "1"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "head int8" in proc.stderr and "int8 vs fp32 at export" in proc.stderr
    assert len(list((tmp_path / "o" / "depth").glob("*.pfm"))) == 3


def test_int8_needs_the_models_int8_head(tmp_path, monkeypatch):
    import onnx

    proto = onnx.load(str(DEMO_MODEL_PATH))
    kept = [(e.key, e.value) for e in proto.metadata_props if e.key != INT8_HEAD]
    del proto.metadata_props[:]
    for key, text in kept:
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, text
    older = tmp_path / "older.onnx"
    onnx.save(proto, str(older))
    monkeypatch.setattr(backends, "cpu_flags", lambda: frozenset(AMX))
    with pytest.raises(InputError, match="no int8 head .*m3vsnet quantize") as caught:
        DepthModel(older, threads=1, backend="onnxruntime", precision="int8")
    assert str(older) in str(caught.value)


@pytest.mark.skipif(not openvino_installed(), reason="needs OpenVINO")
def test_an_export_with_the_refinement_in_its_head_runs_that_head_in_fp32(tmp_path, monkeypatch, caplog):
    """An earlier export (no refine stage; the head ends in the refined depth) cannot run its head in bf16
    without the refinement's error: its head falls back to fp32 and says so."""
    import onnx
    from onnx import TensorProto, helper

    def value(name, shape):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)

    head = helper.make_model(helper.make_graph(
        [helper.make_node("ReduceMean", ["variance"], ["depth_initial"], axes=[0, 3], keepdims=0),
         helper.make_node("Identity", ["depth_initial"], ["depth"]),
         helper.make_node("Identity", ["depth_initial"], ["confidence"])],
        "earlier_head",
        [value("variance", ["d", "h", "w", 32]), value("depth_values", [1, "D"]), value("inv_intrinsics", [1, 3, 3]),
         value("guide", [1, 3, "h", "w"])],
        [value("depth", ["one", "h", "w"]), value("depth_initial", ["one", "h", "w"]),
         value("confidence", ["one", "h", "w"])]), opset_imports=[helper.make_opsetid("", 13)])
    proto = onnx.load(str(DEMO_MODEL_PATH))
    kept = [(e.key, e.value) for e in proto.metadata_props if e.key != "stage_refine"]
    del proto.metadata_props[:]
    for key, text in kept:
        entry = proto.metadata_props.add()
        entry.key = key
        entry.value = base64.b64encode(head.SerializeToString()).decode("ascii") if key == "stage_head" else text
    earlier = tmp_path / "earlier.onnx"
    onnx.save(proto, str(earlier))
    monkeypatch.setattr(backends, "cpu_has_bf16", lambda flags=None: True)
    model = DepthModel(earlier, threads=1, backend="openvino", precision="bf16")
    assert model.stage_precision["head"] == "fp32"
    assert "refinement inside" in model.describe_run() and "export it again" in model.describe_run()


def test_non_finite_refined_pixels_keep_their_initial_depth(feeds, fp32):
    """A NaN out of the refinement stage (seen at a real view's corner) never reaches the depth map."""
    model = DepthModel(DEMO_MODEL_PATH, threads=1, backend="onnxruntime", precision="fp32")
    refine = model.stages["refine"]
    exact_run = refine.run

    def broken_run(refine_feeds):
        values = exact_run(refine_feeds)
        values[0] = values[0].copy()
        values[0].reshape(-1)[:3] = np.nan
        return values

    refine.run = broken_run
    out = model.run(**feeds)
    assert np.isfinite(out["depth"]).all()
    np.testing.assert_array_equal(out["depth"].reshape(-1)[:3], out["depth_initial"].reshape(-1)[:3])
    np.testing.assert_array_equal(out["depth"].reshape(-1)[3:], fp32["depth"].reshape(-1)[3:])


def test_openvino_compiles_the_head_and_refinement_while_the_first_volume_is_built(monkeypatch):
    """On OpenVINO (which compiles per shape) the first view starts compiling the head for its window and
    the refinement for its map on threads before its cost volume; the view's run then reuses exactly
    those compilations (no second compile) and its depth is that of onnxruntime's dynamic graphs."""
    pytest.importorskip("openvino")
    from m3vsnet.export.onnx_export import synthetic_views
    from m3vsnet.runtime.engine.backends import OpenVinoGraph
    from m3vsnet.runtime.engine.inputs import network_inputs
    from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH, DepthModel

    prepared, compiled = [], []
    prepare = OpenVinoGraph.prepare

    def recording_prepare(self, shapes):
        prepared.append((self.inputs[0], dict(shapes)))
        prepare(self, shapes)

    class CountingCore:  # the graph's OpenVINO core, counting its compilations
        def __init__(self, core, name):
            self.core, self.name = core, name

        def compile_model(self, *args, **kwargs):
            compiled.append(self.name)
            return self.core.compile_model(*args, **kwargs)

    monkeypatch.setattr(OpenVinoGraph, "prepare", recording_prepare)
    model = DepthModel(DEMO_MODEL_PATH, threads=1, backend="openvino", precision="fp32")
    for graph in model.stages.values():
        graph.core = CountingCore(graph.core, graph.inputs[0])
    images, cams = synthetic_views(160, 128, 3, seed=4)
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(model.info.depth_num), model.info.image_mean,
                           model.info.image_std)
    depth = model.run(**feeds)["depth"]
    assert [name for name, _ in prepared] == ["variance", "depth_initial"]            # the head, the refinement
    assert prepared[0][1]["variance"] == (model.info.depth_num + 2, 32, 40, 32)
    assert sorted(compiled) == ["depth_initial", "images", "variance"]                # each stage once
    reference = DepthModel(DEMO_MODEL_PATH, threads=1, backend="onnxruntime", precision="fp32").run(**feeds)["depth"]
    assert np.max(np.abs(depth - reference) / reference) < 1e-3
    model.run(**feeds)
    assert len(compiled) == 3                                                           # the next view: none
