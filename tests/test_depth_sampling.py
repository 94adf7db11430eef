"""How depth hypotheses are spaced: one rule (``auto``: inverse depth for wide ranges) in training and
inference alike, its options (``--depth-sampling``, the older ``--inverse-depth``), and what a run records."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

import numpy as np
import pytest

from m3vsnet.cli import main
from m3vsnet.runtime.engine.driver import InferOptions, infer_scene
from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import read_cam, write_cam
from m3vsnet.runtime.geometry.cameras import INVERSE_DEPTH_RATIO, depth_sampling_of
from m3vsnet.runtime.synthetic import DEPTH_MAX, DEPTH_MIN, make_synthetic_scene

D = 16
#: A range around the synthetic scene's surfaces (425..935 mm) far wider than the rule's ratio.
WIDE = (200.0, 4000.0)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """The same synthetic scene twice: its own DTU-like range (ratio 2.2) and a wide one (ratio 20)."""
    root = tmp_path_factory.mktemp("sampling")
    narrow = make_synthetic_scene(root / "narrow", seed=5, width=128, height=96, num_views=3)
    wide = make_synthetic_scene(root / "wide", seed=5, width=128, height=96, num_views=3)
    for path in sorted((wide / "cams").glob("*_cam.txt")):
        cam = read_cam(path)
        write_cam(path, replace(cam, depth_min=WIDE[0], depth_max=WIDE[1],
                                depth_interval=(WIDE[1] - WIDE[0]) / (D - 1)))
    return {"narrow": narrow, "wide": wide}


def expected_inverse(near: float, far: float, count: int) -> np.ndarray:
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, count)


def check_inverse(values, near: float, far: float) -> None:
    """First and last at the range's ends, equal steps in inverse depth, increasing depth."""
    values = np.asarray(values, np.float64)
    assert values[0] == pytest.approx(near, rel=1e-6) and values[-1] == pytest.approx(far, rel=1e-6)
    steps = np.diff(1.0 / values)
    np.testing.assert_allclose(steps, (1.0 / far - 1.0 / near) / (len(values) - 1), rtol=1e-4)
    assert np.all(np.diff(values) > 0)
    np.testing.assert_allclose(values, expected_inverse(near, far, len(values)), rtol=1e-6)


def test_the_rule_is_inverse_above_the_ratio_and_linear_below():
    assert depth_sampling_of("auto", 425.0, 935.0) == "linear"            # DTU: the quick start stays linear
    assert depth_sampling_of("auto", DEPTH_MIN, DEPTH_MAX) == "linear"     # the synthetic scenes too
    assert depth_sampling_of("auto", 10.0, 10.0 * INVERSE_DEPTH_RATIO) == "linear"
    assert depth_sampling_of("auto", 10.0, 10.0 * INVERSE_DEPTH_RATIO * 1.01) == "inverse"
    assert depth_sampling_of("linear", *WIDE) == "linear" and depth_sampling_of("inverse", 425.0, 935.0) == "inverse"
    assert depth_sampling_of(True, 425.0, 935.0) == "inverse" and depth_sampling_of(False, *WIDE) == "linear"
    with pytest.raises(InputError, match="depth sampling must be one of"):
        depth_sampling_of("log", 1.0, 2.0)


def test_training_and_inference_give_the_same_hypotheses(scenes):
    """A training sample of the wide scene (windows cut at the images' own scale) carries exactly the
    network's and the plane sweep's hypotheses for that view: inverse by the rule; linear when asked."""
    pytest.importorskip("torch")
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
    from m3vsnet.training.config import TrainConfig
    from m3vsnet.training.datasets import build_dataset

    network = DepthEstimator(DEMO_MODEL_PATH, threads=1)
    depth_num = network.info.depth_num
    for name, near, far in (("wide", *WIDE), ("narrow", DEPTH_MIN, DEPTH_MAX)):
        config = TrainConfig(width=64, height=64, depth_num=depth_num, num_views=3, native_crop=True)
        dataset = build_dataset(str(scenes[name]), "mvsnet", config)
        trained = dataset[0]["depth_values"].numpy()
        cam = read_cam(scenes[name] / "cams" / "00000000_cam.txt")
        np.testing.assert_array_equal(trained, network.depth_values(cam))
        np.testing.assert_array_equal(trained, PlaneSweepEstimator(depth_num=depth_num).depth_values(cam))
        if name == "wide":
            check_inverse(trained, near, far)
            assert "inverse for 3 views" in dataset.describe_sampling()
        else:
            np.testing.assert_allclose(trained, np.linspace(near, far, depth_num), rtol=1e-6)
    linear = build_dataset(str(scenes["wide"]), "mvsnet", TrainConfig(width=64, height=64, depth_num=depth_num,
                                                                      native_crop=True, depth_sampling="linear"))
    np.testing.assert_allclose(linear[0]["depth_values"].numpy(), np.linspace(*WIDE, depth_num), rtol=1e-6)


def test_a_run_records_the_sampling_and_says_it(scenes, tmp_path, caplog):
    """The plane sweep of the wide scene by default: inverse-depth planes (the depth map's cam spans the
    range), settings.json says auto with the rule's ratio, and the log says which views went inverse."""
    caplog.set_level(logging.INFO, logger="m3vsnet")
    run = tmp_path / "run"
    infer_scene(scenes["wide"], run, InferOptions(progress=False), estimator=PlaneSweepEstimator(depth_num=D))
    settings = json.loads((run / "settings.json").read_text())["inference"]
    assert settings["depth_sampling"] == "auto" and settings["inverse_depth_ratio"] == INVERSE_DEPTH_RATIO
    assert "depth sampling auto" in caplog.text and "inverse for 3 views" in caplog.text
    out_cam = read_cam(run / "cams" / "00000000_cam.txt")
    assert out_cam.depth_min == pytest.approx(WIDE[0], rel=1e-5) and out_cam.depth_max == pytest.approx(WIDE[1], rel=1e-5)
    # the depths the sweep picked lie on the inverse planes
    from m3vsnet.runtime.formats.pfm import read_pfm

    depth = read_pfm(run / "depth" / "00000000.pfm")
    assert np.all((depth >= WIDE[0] * 0.999) & (depth <= WIDE[1] * 1.001))

    narrow = tmp_path / "narrow"
    infer_scene(scenes["narrow"], narrow, InferOptions(progress=False), estimator=PlaneSweepEstimator(depth_num=D))
    assert "linear for 3 views" in caplog.text


@pytest.mark.parametrize("flags,expected", [([], "auto"), (["--depth-sampling", "linear"], "linear"),
                                            (["--inverse-depth"], "inverse")])
def test_infer_options_and_the_older_flag(scenes, tmp_path, flags, expected):
    out = tmp_path / "run"
    assert main(["infer", str(scenes["wide"]), "--method", "planesweep", "--depth-num", str(D), "--out", str(out),
                 "--quiet", *flags]) == 0
    settings = json.loads((out / "settings.json").read_text())["inference"]
    assert settings["depth_sampling"] == expected
    assert ("inverse_depth_ratio" in settings) == (expected == "auto")


def test_a_resumed_run_with_another_sampling_is_redone(scenes, tmp_path):
    run = tmp_path / "run"
    infer_scene(scenes["wide"], run, InferOptions(progress=False), estimator=PlaneSweepEstimator(depth_num=D))
    summary = infer_scene(scenes["wide"], run, InferOptions(progress=False, resume=True),
                          estimator=PlaneSweepEstimator(depth_num=D, depth_sampling="linear"))
    assert summary.redone and "depth_sampling auto -> linear" in summary.redone
    with pytest.raises(InputError, match="depth sampling must be one of"):
        PlaneSweepEstimator(depth_num=D, depth_sampling="log")


def test_a_training_run_records_its_sampling_and_earlier_configs_stay_linear(tmp_path):
    """New runs follow the rule (auto) and config.json says so; a config file written before the rule (an
    earlier run's, resumed) and the recipe's files (the bundled model's training) sample linearly."""
    from pathlib import Path

    from m3vsnet.training.config import TrainConfig

    config = TrainConfig()
    assert config.depth_sampling == "auto"
    config.save(tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text())["depth_sampling"] == "auto"
    assert TrainConfig.load(tmp_path / "config.json").depth_sampling == "auto"
    earlier = config.to_dict()
    del earlier["depth_sampling"]
    (tmp_path / "earlier.json").write_text(json.dumps(earlier))
    assert TrainConfig.load(tmp_path / "earlier.json").depth_sampling == "linear"
    recipe = Path(__file__).resolve().parents[1] / "training" / "configs"
    for name in ("default_model.json", "default_model_crops.json", "default_model_mixed.json"):
        assert TrainConfig.load(recipe / name).depth_sampling == "linear", name


@pytest.mark.parametrize("flags,expected", [([], "auto"), (["--depth-sampling", "linear"], "linear"),
                                            (["--inverse-depth"], "inverse")])
def test_reconstruct_gives_the_sampling_to_both_runners(tmp_path, monkeypatch, flags, expected):
    """reconstruct's options (made once, given as they are to every scene's job and to Ray's tasks) carry
    the sampling into this machine's inference options and into the estimator a Ray task builds."""
    import tempfile

    from m3vsnet.cli import build_parser, parse
    from m3vsnet.cli_reconstruct import reconstruct_options
    from m3vsnet.cluster import ShippedEstimator, ShippedModel
    from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
    from m3vsnet.runtime.hashing import file_sha256

    options = reconstruct_options(parse(build_parser(), ["reconstruct", *flags]))
    assert options.depth_sampling == expected
    infer = options.infer_options(DEMO_MODEL_PATH)
    assert infer.depth_sampling == expected
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the node's copy of the shipped model, made here
    sha = file_sha256(DEMO_MODEL_PATH)
    (tmp_path / "m3vsnet-models").mkdir()
    (tmp_path / "m3vsnet-models" / f"{sha}.onnx").write_bytes(DEMO_MODEL_PATH.read_bytes())
    estimator = ShippedEstimator(ShippedModel(str(DEMO_MODEL_PATH), sha, None), infer)
    assert estimator.depth_sampling == expected and estimator.settings()["depth_sampling"] == expected
