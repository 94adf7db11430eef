"""The default install's engine and precision on real views: what ``auto`` picks on this CPU keeps the
bundled model's depth within 0.1 % of fp32 (onnxruntime) on at least 97 % of the pixels of real DTU views
(``$M3VSNET_DATA/dtu/scan37_640``, skipped without it), and the base install carries OpenVINO on x86-64."""

from __future__ import annotations

import platform
import tomllib
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.runtime.engine.backends import BF16_MIN_AGREEMENT, openvino_installed
from m3vsnet.runtime.engine.estimator import DepthEstimator
from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH, DepthModel
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.layouts.mvsnet import load_scene

REPO = Path(__file__).resolve().parents[1]
X86 = platform.machine() in ("x86_64", "AMD64")
#: reference views of scan37 (one from each end of the scan), each with its two best sources
REFERENCE_VIEWS = (0, 30)


def test_the_base_install_has_openvino_on_x86_64_only():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    openvino = [d for d in project["dependencies"] if d.startswith("openvino")]
    assert len(openvino) == 1 and "platform_machine == 'x86_64'" in openvino[0] and "AMD64" in openvino[0]
    assert any(d.startswith("onnxruntime") for d in project["dependencies"])      # still everywhere
    assert "openvino" in project["optional-dependencies"]                         # for the other machines


@pytest.mark.skipif(not X86, reason="OpenVINO is in the base install on x86-64 only")
def test_auto_is_openvino_on_x86_64():
    assert openvino_installed()
    model = DepthModel(DEFAULT_MODEL_PATH, threads=1)
    assert model.selection.backend == "openvino" and model.selection.device == "cpu"
    assert model.stage_precision["features"] == "fp32" and model.stage_precision.get("refine", "fp32") == "fp32"


@pytest.mark.shared
@pytest.mark.slow
def test_autos_choice_keeps_real_view_depth_within_0_1_percent_of_fp32(dtu_scan37_640):
    """The accuracy condition, measured for the choice auto makes here (bf16 or fp32 on OpenVINO, or
    onnxruntime), on two real 640x512 DTU views with the bundled D=192 model, N=3."""
    scene = load_scene(dtu_scan37_640)
    chosen = DepthEstimator(DEFAULT_MODEL_PATH, threads=2)
    fp32 = DepthEstimator(DEFAULT_MODEL_PATH, threads=2, backend="onnxruntime", precision="fp32")
    within, total = 0, 0
    for ref in REFERENCE_VIEWS:
        ids = [ref] + scene.sources(ref, 2)
        images = [read_image(scene.views[i].image_path) for i in ids]
        cams = [scene.views[i].cam for i in ids]
        depth = chosen.estimate(images, cams).depth.astype(np.float64)
        reference = fp32.estimate(images, cams).depth.astype(np.float64)
        valid = reference > 0
        within += int(np.count_nonzero(np.abs(depth - reference)[valid] <= 1e-3 * reference[valid]))
        total += int(np.count_nonzero(valid))
    share = within / total
    print(f"auto: {chosen.describe_run()}; depth within 0.1 % of onnxruntime fp32 on {100 * share:.2f} % of pixels")
    assert share >= BF16_MIN_AGREEMENT
