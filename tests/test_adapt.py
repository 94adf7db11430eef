"""m3vsnet/adaptation.py and ``m3vsnet adapt`` / ``reconstruct --adapt``: self-supervised fine-tuning
on the scene itself, its export, resume, and the errors a user meets first."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from m3vsnet.cli import main  # noqa: E402
from m3vsnet.runtime.errors import InputError  # noqa: E402
from m3vsnet.runtime.synthetic import make_synthetic_scene  # noqa: E402
from m3vsnet.adaptation import adapt  # noqa: E402
from m3vsnet.training.checkpoint import load_checkpoint  # noqa: E402
from m3vsnet.training.vgg import default_vgg16_path  # noqa: E402

from torchless import run_cli_without_torch  # noqa: E402

pytestmark = pytest.mark.skipif(not default_vgg16_path().is_file(),
                                reason="adaptation uses the full loss: needs the VGG16 weights (m3vsnet fetch-weights vgg16)")

# TorchScript exports in about a tenth of dynamo's time; the default exporter is tested in tests/test_export.py.
SMALL = dict(size=(64, 64), depth_num=16, lr=5e-4, threads=1, progress=False, exporter="torchscript")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_synthetic_scene(tmp_path_factory.mktemp("adapt") / "scene", seed=11, width=128, height=96,
                                num_views=4)


def test_adapting_lowers_the_scene_loss_writes_a_verified_model_and_resumes(scene, tmp_path):
    """Four steps from the bundled checkpoint, then a resumed run to eight (one export each)."""
    from m3vsnet.runtime.engine.model import DepthModel

    out = tmp_path / "model.onnx"
    work = out.with_suffix(".adapt")
    first = adapt(scene, out, steps=4, **SMALL)
    assert first.steps == 4 and len((work / "train_log.csv").read_text().splitlines()) == 1 + 4
    resumed = adapt(scene, out, steps=8, resume=True, **SMALL)

    # the loss on the scene's centre windows falls; the model is exported and verified
    assert resumed.steps == 8 and resumed.loss_after < resumed.loss_before
    assert resumed.loss_before == first.loss_before          # measured once, with the starting weights
    assert resumed.export_error < 1e-4
    model = DepthModel(resumed.model)
    assert model.info.depth_num == 16
    verification = json.loads(model.info.metadata["verification"])
    assert verification["cases"] and all(c["depth_rel_error"] < 1e-4 for c in verification["cases"])
    summary = json.loads((work / "adapt.json").read_text())
    assert summary["complete"] and summary["steps"] == 8 and summary["source_checkpoint"].endswith("default_model.pt")

    # resume continued from the checkpoint: 5..8 appended to the first run's 1..4
    steps = [int(line.split(",")[0]) for line in (work / "train_log.csv").read_text().splitlines()[1:]]
    assert steps == list(range(1, 9))
    assert load_checkpoint(work / "last.pt")["step"] == 8
    again = adapt(scene, out, steps=8, resume=True, **SMALL)  # complete: nothing redone
    assert again.steps == 8 and again.minutes == resumed.minutes
    with pytest.raises(InputError, match="--resume"):         # never silently over an earlier run
        adapt(scene, out, steps=8, **SMALL)



def test_adapt_exports_its_lowest_loss_weights_when_the_last_steps_diverge(scene, tmp_path, monkeypatch):
    """A learning rate that blows up over the second half: the export is best.pt's weights (the lowest
    scene loss), not the last step's; the report and adapt.json give the best step, both losses and the curve."""
    from m3vsnet.export.onnx_export import load_network, verify_onnx
    from m3vsnet.training import train as train_module

    schedule = train_module.learning_rate
    rates = []

    def diverging(config, epoch, progress=0.0):
        rate = 0.5 if progress >= 0.5 else schedule(config, epoch, progress)
        rates.append(rate)
        return rate

    monkeypatch.setattr(train_module, "learning_rate", diverging)
    out = tmp_path / "model.onnx"
    work = out.with_suffix(".adapt")
    result = adapt(scene, out, steps=8, eval_every=2, **SMALL)

    losses = dict(result.curve)
    assert sorted(losses) == [0, 2, 4, 6, 8]                  # the start, every 2 steps, the end
    assert rates[:4] == sorted(rates[:4], reverse=True) and rates[0] == pytest.approx(SMALL["lr"])  # cosine decay
    assert losses[8] > min(losses.values())                   # the late steps made it worse (the premise)
    best_step = min(losses, key=losses.get)
    assert result.best_step == best_step < 8 and result.checkpoint == work / "best.pt"
    assert result.loss_after == losses[best_step] and result.last_loss == losses[8]
    assert result.loss_before == losses[0]
    assert load_checkpoint(work / "best.pt")["step"] == best_step and load_checkpoint(work / "last.pt")["step"] == 8
    # the exported model computes what best.pt computes, not what last.pt does
    case = [(64, 64, 3)]
    assert verify_onnx(out, load_network(work / "best.pt"), 16, case)[0]["depth_rel_error"] < 1e-4
    assert verify_onnx(out, load_network(work / "last.pt"), 16, case)[0]["depth_rel_error"] > 1e-3
    summary = json.loads((work / "adapt.json").read_text())
    assert summary["best_step"] == best_step and summary["curve"] == [list(point) for point in result.curve]
    assert f"best step ({best_step})" in result.format() and f"{losses[8]:.4f} at the last" in result.format()
    config = json.loads((work / "config.json").read_text())
    assert config["init_optimizer"] is False and config["lr_schedule"] == "cosine"
    assert config["val_windows"] == "grid" and config["depth_sampling"] == "auto"


def test_the_scene_loss_windows_cover_each_scored_view(scene):
    """The scene loss is measured on windows that tile the whole of each scored image (on the 1/4 grid)."""
    from m3vsnet.training.datasets import MVSNetScenesDataset, WindowGrid, window_origins

    assert window_origins((128, 96), (64, 64)) == [(0, 0), (64, 0), (0, 32), (64, 32)]
    assert window_origins((50, 40), (64, 64)) == [(0, 0)]
    dataset = MVSNetScenesDataset(scene, num_views=3, depth_num=16, width=64, height=64)
    dataset.set_crop("centre")
    grid = WindowGrid(dataset, [0, 2])
    assert len(grid) == 8
    covered = np.zeros((96, 128), bool)
    centre_cx = float(dataset[0]["intrinsics"][0, 0, 2])          # the centre window's origin is x = 32
    for item, (index, (x, y)) in enumerate(grid.items[:4]):
        assert index == 0
        covered[y:y + 64, x:x + 64] = True
        assert float(grid[item]["intrinsics"][0, 0, 2]) == pytest.approx(centre_cx + 32 - x, abs=1e-3)
    assert covered.all()


def test_reconstruct_with_adapt_records_the_adaptation(scene, tmp_path, monkeypatch):
    monkeypatch.setattr("m3vsnet.adaptation.DEFAULT_EXPORTER", "torchscript")  # see SMALL
    assert main(["reconstruct", str(scene), "--out", str(tmp_path / "out"), "--adapt", "2", "--quiet",
                 "--max-side", "128", "--photometric", "0.05"]) == 0
    report = json.loads((tmp_path / "out" / scene.name / "report.json").read_text())
    adaptation = report["adaptation"]
    assert adaptation["steps"] == 2 and np.isfinite(adaptation["loss_before"]) and np.isfinite(adaptation["loss_after"])
    assert adaptation["model"] == str(tmp_path / "out" / scene.name / "adapted" / "model.onnx")
    # the adaptation trains at the scale and with the depth sampling the inference runs with
    assert adaptation["max_side"] == 128 and adaptation["depth_sampling"] == "auto"
    config = json.loads((tmp_path / "out" / scene.name / "adapted" / "model.adapt" / "config.json").read_text())
    assert config["max_side"] == 128 and config["depth_sampling"] == "auto"
    assert report["points"] > 0 and "adapt" in report["seconds"]


@pytest.mark.parametrize("args,message", [
    (["--steps", "-2"], "argument --steps: must be positive"),
    (["--size", "100x64"], "multiples of 32"),
    (["--steps", "3", "--minutes", "2"], "not allowed with argument"),
])
def test_bad_options_fail_in_one_line(scene, tmp_path, capsys, args, message):
    assert main(["adapt", str(scene), "--out", str(tmp_path / "m.onnx"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_bad_scene_fails_in_one_line_before_any_training(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    lonely = make_synthetic_scene(tmp_path / "lonely", seed=3, width=64, height=64, num_views=2)
    (lonely / "pair.txt").write_text("2\n0\n0\n1\n0\n")         # no view has a source
    for scene, fault in ((empty, "not a scene"), (tmp_path / "missing", "does not exist"),
                         (lonely, "sources in pair.txt")):
        out = tmp_path / f"{scene.name}.onnx"
        assert main(["adapt", str(scene), "--out", str(out), "--steps", "1", "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fault in err[0] and str(scene.name) in err[0], err
        assert not out.exists() and not (out.with_suffix(".adapt") / "last.pt").exists()
    assert main(["adapt", str(empty), "--out", str(tmp_path / "x.txt")]) == 2
    assert ".onnx" in capsys.readouterr().err


def test_without_torch_adapt_says_what_to_install(scene, tmp_path):
    for args in (["adapt", scene, "--out", tmp_path / "m.onnx"],
                 ["reconstruct", scene, "--out", tmp_path / "out", "--adapt", "5"]):
        result = run_cli_without_torch(*args)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "pip install torch==2.13.0" in lines[0] and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.onnx").exists()
