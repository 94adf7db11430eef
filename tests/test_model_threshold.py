"""A model's own fusion confidence threshold: stored in its metadata, printed by ``info`` and ``infer``,
recorded in the run and used by ``fuse`` / ``reconstruct`` when no threshold or preset is given."""

from __future__ import annotations

import json
import shutil

import pytest

pytest.importorskip("onnx")

from m3vsnet.cli import main  # noqa: E402
from m3vsnet.export.onnx_export import set_confidence_threshold  # noqa: E402
from m3vsnet.fusion.options import default_photometric  # noqa: E402
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH, DepthModel  # noqa: E402
from m3vsnet.runtime.errors import InputError  # noqa: E402
from m3vsnet.runtime.synthetic import make_synthetic_scene  # noqa: E402


@pytest.fixture(scope="module")
def stamped(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.onnx"
    shutil.copyfile(DEMO_MODEL_PATH, path)
    set_confidence_threshold(path, None)                                  # as exported, without one
    shutil.copyfile(path, path.with_name("plain.onnx"))
    set_confidence_threshold(path, 0.25)
    return path


def test_threshold_round_trips_and_leaves_the_rest_of_the_model_alone(stamped, tmp_path):
    before, after = DepthModel(stamped.with_name("plain.onnx")).info, DepthModel(stamped).info
    assert before.confidence_threshold is None and after.confidence_threshold == 0.25
    assert {k: v for k, v in after.metadata.items() if k != "confidence_threshold"} == before.metadata
    assert DepthModel(stamped).stages is not None                         # the stages still load
    set_confidence_threshold(stamped, 0.3)                                # replaced, not duplicated
    assert DepthModel(stamped).info.confidence_threshold == 0.3
    set_confidence_threshold(stamped, 0.25)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        set_confidence_threshold(stamped, 1.5)
    assert DepthModel(stamped).info.confidence_threshold == 0.25          # a refused value changes nothing


def test_info_prints_the_models_threshold(stamped, capsys):
    assert main(["info", str(stamped)]) == 0
    out = capsys.readouterr().out
    assert "fusion confidence threshold: 0.25" in out and "verified at" in out
    if "int8@onnxruntime" in DepthModel(stamped).info.metadata.get("precision_errors", ""):
        assert "int8 on onnxruntime vs fp32 at export: depth within 0.1 % on" in out
        assert "no int8 head" not in out


def test_fuse_defaults_to_the_models_threshold_and_presets_override_it(stamped, tmp_path, capsys):
    scene = make_synthetic_scene(tmp_path / "scene", seed=4, width=128, height=96, num_views=4)
    run = tmp_path / "run"
    assert main(["infer", str(scene), "--model", str(stamped), "--out", str(run), "--no-progress"]) == 0
    assert json.loads((run / "model.json").read_text())["confidence_threshold"] == 0.25

    def fused_with(*args) -> str:
        status = main(["fuse", str(run), "--no-preview", "--quiet", *args])
        err = capsys.readouterr().err
        return (run / "points.ply").read_bytes()[:600].decode("latin-1") if status == 0 else err

    assert "photometric=0.25 " in fused_with()
    assert "photometric=0.05 " in fused_with("--photometric", "0.05")
    assert default_photometric(run, "dtu", None) is None                  # a preset: the preset's own (0.8)
    assert default_photometric(run, None, None) == 0.25
    (run / "model.json").unlink()                                         # an older run: the preset's
    assert default_photometric(run, None, None) is None
