"""Bad paths and options of every command: exit 2, one line naming the file or option and the fault,
no traceback, nothing written; and runs that know their settings when resumed (README, "Promises").

The cases run in-process on real files: a synthetic scene with exact ground truth, its inference
run with the bundled D=48 model, and broken copies of them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from m3vsnet.cli import main
from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH, DEMO_MODEL_PATH
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.synthetic import make_synthetic_scene

pytestmark = pytest.mark.skipif(not DEMO_MODEL_PATH.is_file(), reason="no bundled model in this checkout")

SIZE = (160, 128)
MODEL = str(DEMO_MODEL_PATH)


@dataclass
class Files:
    """The inputs the cases break: a good scene, its run, and broken copies (made once per module)."""

    root: Path
    scene: Path
    run: Path
    file: Path          # a plain file where a folder is expected
    resized: Path       # the scene with one image resized to half its size after calibration
    run_missing: Path   # the run with one view's depth map deleted
    run_resized: Path   # the run with one depth map at half its size
    wrong_model: Path | None  # an ONNX graph of another kind carrying the bundled model's metadata
    colmap_no_cameras: Path


def _wrong_kind_model(path: Path) -> Path | None:
    """A graph whose outputs are 4-D feature maps, with the bundled model's inputs and metadata copied."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    real = onnx.load(str(DEMO_MODEL_PATH), load_external_data=False)
    inputs = [helper.make_tensor_value_info(i.name, i.type.tensor_type.elem_type,
                                            [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim])
              for i in real.graph.input]
    outputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, "n", 3, "h", "w"])
               for name in ("depth", "depth_initial", "confidence")]
    nodes = [helper.make_node("Identity", ["images"], [name]) for name in ("depth", "depth_initial", "confidence")]
    graph = helper.make_graph(nodes, "not_m3vsnet", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = real.ir_version
    for prop in real.metadata_props:
        if not prop.key.startswith("stage_"):  # the whole graph only: the wrong kind is what runs
            model.metadata_props.add(key=prop.key, value=prop.value)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Files:
    root = tmp_path_factory.mktemp("reliability")
    scene = make_synthetic_scene(root / "scene", seed=2001, kind="heightfield", width=SIZE[0], height=SIZE[1],
                                 num_views=6)
    run = root / "run"
    assert main(["infer", str(scene), "--out", str(run), "--model", MODEL, "--no-progress"]) == 0
    (root / "a_file").write_text("not a folder\n")

    resized = root / "resized"
    shutil.copytree(scene, resized)
    image = cv2.imread(str(resized / "images" / "00000002.png"))
    cv2.imwrite(str(resized / "images" / "00000002.png"), cv2.resize(image, (SIZE[0] // 2, SIZE[1] // 2)))

    run_missing = root / "run_missing"
    shutil.copytree(run, run_missing)
    (run_missing / "depth" / "00000003.pfm").unlink()

    run_resized = root / "run_resized"
    shutil.copytree(run, run_resized)
    from m3vsnet.runtime.formats.pfm import write_pfm

    depth = read_pfm(run_resized / "depth" / "00000001.pfm")
    write_pfm(run_resized / "depth" / "00000001.pfm", np.ascontiguousarray(depth[::2, ::2]))
    write_pfm(run_resized / "confidence" / "00000001.pfm",
              np.ascontiguousarray(read_pfm(run_resized / "confidence" / "00000001.pfm")[::2, ::2]))

    try:
        wrong = _wrong_kind_model(root / "wrong_kind.onnx")
    except pytest.skip.Exception:
        wrong = None
    colmap = root / "colmap_no_cameras"
    (colmap / "sparse").mkdir(parents=True)
    (colmap / "images").mkdir()
    (colmap / "sparse" / "images.txt").write_text("# no cameras.txt beside me\n")
    (colmap / "sparse" / "points3D.txt").write_text("")
    return Files(root, scene, run, root / "a_file", resized, run_missing, run_resized, wrong, colmap)


def snapshot(*folders: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under ``folders`` with its size and modification time."""
    state = {}
    for folder in folders:
        for dirpath, dirnames, filenames in os.walk(folder):
            for name in dirnames + filenames:
                path = Path(dirpath) / name
                info = path.lstat()
                state[str(path)] = (info.st_size, info.st_mtime_ns)
    return state


# Each case: command line (``{scene}``, ``{run}``, ``{out}`` (a fresh path), ``{file}``, ... filled in) and
# the words the one line must hold: the file or option, and the fault.
CASES: list[tuple[str, list[str], list[str]]] = [
    # reconstruct
    ("reconstruct-out-is-a-file", ["reconstruct", "{scene}", "--out", "{file}"], ["--out", "{file}", "is a file"]),
    ("reconstruct-input-is-a-file", ["reconstruct", "{file}", "--out", "{out}"], ["{file}", "is a file"]),
    ("reconstruct-input-missing", ["reconstruct", "{root}/nowhere", "--out", "{out}"], ["nowhere", "does not exist"]),
    ("reconstruct-preset", ["reconstruct", "{scene}", "--out", "{out}", "--preset", "bogus"],
     ["--preset", "invalid choice: 'bogus'"]),
    ("reconstruct-photometric", ["reconstruct", "{scene}", "--out", "{out}", "--photometric", "2"],
     ["--photometric", "must be in [0, 1)"]),
    ("reconstruct-voxel", ["reconstruct", "{scene}", "--out", "{out}", "--voxel", "-1"], ["--voxel", "positive"]),
    ("reconstruct-geo-views", ["reconstruct", "{scene}", "--out", "{out}", "--geo-views", "100"],
     ["--geo-views", "must be in 0..10"]),
    ("reconstruct-max-memory-nan", ["reconstruct", "{scene}", "--out", "{out}", "--max-memory", "nan"],
     ["--max-memory", "finite"]),
    ("reconstruct-max-memory-inf", ["reconstruct", "{scene}", "--out", "{out}", "--max-memory", "inf"],
     ["--max-memory", "finite"]),
    ("reconstruct-max-memory-zero", ["reconstruct", "{scene}", "--out", "{out}", "--max-memory", "0"],
     ["--max-memory", "positive"]),
    ("reconstruct-max-side", ["reconstruct", "{scene}", "--out", "{out}", "--max-side", "0"],
     ["--max-side", "at least 32"]),
    ("reconstruct-threads", ["reconstruct", "{scene}", "--out", "{out}", "--threads", "-3"],
     ["--threads", "positive"]),
    ("reconstruct-views-too-many", ["reconstruct", "{scene}", "--out", "{out}", "--model", MODEL, "--views", "100"],
     ["{scene}", "--views 100", "the scene has 6 views"]),
    ("reconstruct-only-unknown", ["reconstruct", "{scene}", "--out", "{out}", "--model", MODEL, "--only", "0,99"],
     ["{scene}", "views [99] are not in the scene"]),
    ("reconstruct-only-negative", ["reconstruct", "{scene}", "--out", "{out}", "--only", "-1"],
     ["--only", "at least 0"]),
    ("reconstruct-tile", ["reconstruct", "{scene}", "--out", "{out}", "--tile", "4"], ["--tile", "at least 8"]),
    ("reconstruct-shard", ["reconstruct", "{scene}", "--out", "{out}", "--shard", "2/2"], ["--shard", "0 <= I < N"]),
    ("reconstruct-model-is-a-folder", ["reconstruct", "{scene}", "--out", "{out}", "--model", "{root}"],
     ["--model", "is a folder, not an ONNX model file"]),
    ("reconstruct-model-missing", ["reconstruct", "{scene}", "--out", "{out}", "--model", "{root}/no.onnx"],
     ["--model", "no.onnx", "model file is missing"]),
    ("reconstruct-resized-image", ["reconstruct", "{resized}", "--out", "{out}", "--model", MODEL],
     ["00000002.png", "80x64 image", "does not match the camera"]),
    # infer
    ("infer-scene-is-a-file", ["infer", "{file}", "--out", "{out}"], ["{file}", "is a file, not a scene folder"]),
    ("infer-out-is-a-file", ["infer", "{scene}", "--out", "{file}"], ["--out", "{file}", "is a file"]),
    ("infer-out-below-a-file", ["infer", "{scene}", "--out", "{file}/x"], ["--out", "{file}", "is a file"]),
    ("infer-window-zero", ["infer", "{scene}", "--out", "{out}", "--method", "planesweep", "--window", "0"],
     ["--window", "positive"]),
    ("infer-window-even", ["infer", "{scene}", "--out", "{out}", "--method", "planesweep", "--window", "4"],
     ["--window", "odd"]),
    ("infer-best-k", ["infer", "{scene}", "--out", "{out}", "--method", "planesweep", "--best-k", "0"],
     ["--best-k", "positive"]),
    ("infer-views-one", ["infer", "{scene}", "--out", "{out}", "--views", "1"], ["--views", "at least 2"]),
    ("infer-only-text", ["infer", "{scene}", "--out", "{out}", "--only", "a,b"], ["--only", "comma-separated"]),
    ("infer-depth-num-model", ["infer", "{scene}", "--out", "{out}", "--model", MODEL, "--depth-num", "96"],
     ["m3vsnet_d48.onnx", "exported with D=48", "D=96"]),
    ("infer-not-onnx", ["infer", "{scene}", "--out", "{out}", "--model", "{file}"],
     ["a_file", "not a loadable ONNX model"]),
    ("infer-wrong-kind-model", ["infer", "{scene}", "--out", "{out}", "--model", "{wrong_model}"],
     ["wrong_kind.onnx", "output has shape", "not an M3VSNet depth model"]),
    ("infer-resized-image", ["infer", "{resized}", "--out", "{out}", "--model", MODEL],
     ["00000002.png", "principal point", "does not match the camera"]),
    # fuse
    ("fuse-run-missing", ["fuse", "{root}/norun"], ["norun", "run folder does not exist"]),
    ("fuse-preview-below-a-file", ["fuse", "{run}", "--out", "{out}.ply", "--preview", "{file}/x.png"],
     ["--preview", "{file}", "is a file"]),
    ("fuse-out-is-a-folder", ["fuse", "{run}", "--out", "{root}"], ["--out", "is a folder, not a file name"]),
    ("fuse-geo-depth-nan", ["fuse", "{run}", "--out", "{out}.ply", "--geo-depth", "nan"], ["--geo-depth", "finite"]),
    ("fuse-geo-views-above-sources", ["fuse", "{run}", "--out", "{out}.ply", "--geo-views", "11"],
     ["--geo-views 11", "cannot exceed --num-sources 10"]),
    ("fuse-photometric-one", ["fuse", "{run}", "--out", "{out}.ply", "--photometric", "1"],
     ["--photometric", "[0, 1)"]),
    ("fuse-missing-depth-map", ["fuse", "{run_missing}", "--out", "{out}.ply"],
     ["00000003.pfm", "depth map is missing", "--skip-bad-views"]),
    ("fuse-depth-map-resized", ["fuse", "{run_resized}", "--out", "{out}.ply"],
     ["00000001.pfm", "20x16 depth map", "does not match the camera"]),
    ("fuse-keeps-no-point", ["fuse", "{run}", "--out", "{out}.ply", "--geo-views", "10"],
     ["{run}", "fusion kept no point", "no pixel agreed with --geo-views 10 sources"]),
    # evaluate
    ("evaluate-max-dist", ["evaluate", "--cloud", "{file}", "--gt-cloud", "{file}", "--max-dist", "0"],
     ["--max-dist", "positive"]),
    ("evaluate-threshold", ["evaluate", "--cloud", "{file}", "--gt-cloud", "{file}", "--threshold", "-1"],
     ["--threshold", "positive"]),
    ("evaluate-cloud-missing", ["evaluate", "--cloud", "{root}/none.ply", "--gt-cloud", "{file}"],
     ["--cloud", "none.ply", "is missing"]),
    ("evaluate-depth-dir-is-a-file", ["evaluate", "--depth-dir", "{file}", "--gt-dir", "{run}/depth"],
     ["--depth-dir", "is a file"]),
    ("evaluate-thresholds-zero", ["evaluate", "--depth-dir", "{run}/depth", "--gt-dir", "{run}/depth",
                                  "--thresholds", "0"], ["--thresholds", "positive"]),
    ("evaluate-json-is-a-folder", ["evaluate", "--depth-dir", "{run}/depth", "--gt-dir", "{run}/depth",
                                   "--json", "{root}"], ["--json", "is a folder"]),
    # info
    ("info-file", ["info", "{file}"], ["{file}", "is a file, not a scene folder"]),
    ("info-resized-image", ["info", "{resized}"], ["problem:", "00000002.png", "does not match the camera"]),
    ("info-sources", ["info", "{scene}", "--sources", "0"], ["--sources", "positive"]),
    ("info-colmap-without-cameras", ["info", "{colmap_no_cameras}"],
     ["colmap_no_cameras/sparse", "no cameras.bin or cameras.txt"]),
    # convert
    ("convert-out-is-a-file", ["convert", "{colmap_no_cameras}", "{file}"], ["{file}", "is a file"]),
    ("convert-out-not-empty", ["convert", "{colmap_no_cameras}", "{scene}"], ["{scene}", "not empty"]),
    ("convert-alpha", ["convert", "{colmap_no_cameras}", "{out}", "--alpha", "2"], ["--alpha", "must be in [0, 1]"]),
    ("convert-margin", ["convert", "{colmap_no_cameras}", "{out}", "--margin", "1"], ["--margin", "[0, 1)"]),
    ("convert-project-missing", ["convert", "{root}/noproject", "{out}"], ["noproject", "does not exist"]),
    ("convert-no-cameras", ["convert", "{colmap_no_cameras}", "{out}"], ["no cameras.bin or cameras.txt"]),
    # synth, export, train, fetch-weights
    ("synth-out-is-a-file", ["synth", "{file}"], ["{file}", "is a file"]),
    ("synth-seed", ["synth", "{out}", "--seed", "-1"], ["--seed", "at least 0"]),
    ("export-checkpoint-missing", ["export", "{root}/none.pt", "--out", "{out}.onnx"],
     ["none.pt", "checkpoint file is missing"]),
    ("export-depth-num", ["export", "{file}", "--out", "{out}.onnx", "--depth-num", "50"],
     ["--depth-num", "multiple of 8"]),
    ("quantize-model-missing", ["quantize", "{root}/none.onnx"], ["none.onnx", "model file is missing"]),
    ("quantize-model-is-a-folder", ["quantize", "{root}"], ["{root}", "is a folder"]),
    ("quantize-not-onnx", ["quantize", "{file}"], ["{file}", "not a loadable ONNX model"]),
    ("quantize-wrong-kind-model", ["quantize", "{wrong_model}"], ["{wrong_model}", "not an M3VSNet depth model"]),
    ("train-out-is-a-file", ["train", "--data", "{scene}", "--out", "{file}"], ["--out", "is a file"]),
    ("train-config-missing", ["train", "--data", "{scene}", "--out", "{out}", "--config", "{root}/none.json"],
     ["--config", "none.json", "is missing"]),
    ("adapt-scene-missing", ["adapt", "{root}/none", "--out", "{out}.onnx"], ["none", "does not exist"]),
    ("adapt-out-is-a-folder", ["adapt", "{scene}", "--out", "{root}"], ["--out", "is a folder"]),
    ("adapt-steps", ["adapt", "{scene}", "--out", "{out}.onnx", "--steps", "-5"], ["--steps", "at least 0"]),
    ("adapt-size", ["adapt", "{scene}", "--out", "{out}.onnx", "--size", "100x64"], ["--size", "multiples of 32"]),
    ("adapt-from-missing", ["adapt", "{scene}", "--out", "{out}.onnx", "--from", "{root}/none.pt"],
     ["none.pt", "is missing"]),
    ("reconstruct-adapt-with-model", ["reconstruct", "{scene}", "--out", "{out}", "--adapt", "3", "--model",
                                      "{file}"], ["--adapt", "--model"]),
    ("mesh-run-missing", ["mesh", "{root}/none"], ["none", "does not exist"]),
    ("mesh-depth", ["mesh", "{run}", "--depth", "0"], ["--depth"]),
    ("fetch-weights-from-missing", ["fetch-weights", "vgg16", "--from", "{root}/none.tar.gz"],
     ["--from", "none.tar.gz", "does not exist"]),
    ("fetch-weights-output-folder", ["fetch-weights", "vgg16", "--output", "{root}"], ["--output", "is a folder"]),
]


def test_the_table_covers_every_command_with_forty_cases():
    from m3vsnet.cli import COMMANDS

    assert len({name for name, _, _ in CASES}) == len(CASES) >= 40
    assert {argv[0] for _, argv, _ in CASES} == set(COMMANDS)


@pytest.mark.parametrize("name, argv, words", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(files, tmp_path, capsys, caplog, name, argv, words):
    if "{wrong_model}" in " ".join(argv) and files.wrong_model is None:
        pytest.skip("onnx is not installed")
    values = {key: str(getattr(files, key)) for key in ("root", "scene", "run", "file", "resized", "run_missing",
                                                       "run_resized", "wrong_model", "colmap_no_cameras")}
    values["out"] = str(tmp_path / "out")
    argv = [part.format(**values) for part in argv]
    words = [word.format(**values) for word in words]
    before = snapshot(files.root, tmp_path)

    status = main(argv)

    captured = capsys.readouterr()
    text = captured.out + captured.err + caplog.text
    assert status == 2, text
    assert "Traceback" not in text
    lines = [line for line in text.splitlines() if all(word in line for word in words)]
    assert lines, f"no line holds {words}:\n{text}"
    assert len(lines[0]) < 600
    if argv[0] != "reconstruct" or "--model" not in argv:  # not a failed scene of a batch: one error line
        errors = [line for line in captured.err.splitlines() if "error:" in line or "problem:" in line]
        assert len(errors) == 1 and all(word in errors[0] for word in words), captured.err
    after = snapshot(files.root, tmp_path)
    assert after == before, f"written: {sorted(set(after) - set(before))}, changed: " \
                            f"{sorted(k for k in before if after.get(k) != before[k])}"


def test_a_read_only_output_folder_is_refused_before_any_work(files, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    immutable = False
    if os.geteuid() == 0:  # root writes through file modes: only the immutable attribute stops it
        immutable = shutil.which("chattr") is not None and subprocess.run(
            ["chattr", "+i", str(locked)], capture_output=True).returncode == 0
        if not immutable:
            pytest.skip("running as root without chattr +i: no folder is read-only")
    else:
        locked.chmod(0o555)
    try:
        for argv in (["reconstruct", str(files.scene), "--out", str(locked / "out")],
                     ["infer", str(files.scene), "--out", str(locked)],
                     ["fuse", str(files.run), "--out", str(locked / "points.ply")],
                     ["synth", str(locked / "s")]):
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert len(err.strip().splitlines()) == 1 and str(locked) in err and "cannot write" in err, err
        assert not any(locked.iterdir())
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(locked)], check=True)
        else:
            locked.chmod(0o755)


def test_libpng_messages_do_not_reach_the_terminal(files, tmp_path):
    """The decoder's raw lines are folded into the one-line message (a separate process: fd 2 itself)."""
    scene = tmp_path / "scene"
    shutil.copytree(files.scene, scene)
    data = bytearray((scene / "images" / "00000001.png").read_bytes())
    data[16:20] = b"\x00\x00\x00\x00"  # width 0 in IHDR: its CRC no longer matches
    (scene / "images" / "00000001.png").write_bytes(bytes(data))
    proc = subprocess.run([sys.executable, "-m", "m3vsnet", "infer", str(scene), "--out", str(tmp_path / "r"),
                           "--model", MODEL], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert "00000001.png: image file is unreadable or corrupt (libpng error: IHDR: CRC error)" in proc.stderr
    assert not (tmp_path / "r").exists()


def test_a_cloud_of_no_point_fails_the_scene_with_the_reason(files, tmp_path, capsys):
    out = tmp_path / "out"
    assert reconstruct(str(files.scene), "--out", str(out), "--geo-views", "10") == 2
    captured = capsys.readouterr()
    row = next(line for line in captured.out.splitlines() if " mvsnet " in line)
    assert "failed" in row and "fusion kept no point: no pixel agreed with --geo-views 10 sources" in row
    assert "1 of 1 scenes failed" in captured.err
    report = json.loads((out / files.scene.name / "report.json").read_text())
    assert report["complete"] is False and "fusion kept no point" in report["error"]
    assert not (out / files.scene.name / "points.ply").exists()


# --- resume knows its settings ------------------------------------------------------------------------
def reconstruct(*args: str) -> int:
    return main(["reconstruct", "--model", MODEL, "--quiet", "--photometric", "0.3", *args])


def stamps(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in sorted(folder.glob("*.pfm"))}


def test_changed_fusion_options_redo_the_fusion_only(files, tmp_path):
    out = tmp_path / "out"
    assert reconstruct(str(files.scene), "--out", str(out)) == 0
    run = out / files.scene.name
    depth_stamps, first = stamps(run / "depth"), read_ply(run / "points.ply")

    assert reconstruct(str(files.scene), "--out", str(out), "--resume", "--geo-views", "1") == 0
    report = json.loads((run / "report.json").read_text())
    assert stamps(run / "depth") == depth_stamps  # no view computed again
    assert report["inference"]["views_done"] == [] and len(report["inference"]["views_skipped"]) == 6
    assert report["settings"]["fusion"]["geo_views"] == 1
    second = read_ply(run / "points.ply")
    assert len(second) > len(first)  # one agreeing source instead of three keeps more points
    assert report["points"] == len(second)

    ply_stamp = (run / "points.ply").stat().st_mtime_ns  # same settings again: the scene is skipped whole
    assert reconstruct(str(files.scene), "--out", str(out), "--resume", "--geo-views", "1") == 0
    assert (run / "points.ply").stat().st_mtime_ns == ply_stamp


def test_a_changed_input_size_redoes_inference(files, tmp_path):
    out = tmp_path / "out"
    run = out / files.scene.name
    # The reproduction: two views at a smaller size, then the whole scene resumed at full size.
    assert main(["infer", str(files.scene), "--out", str(run), "--model", MODEL, "--max-side", "96", "--only", "0,1",
                 "--no-progress"]) == 0
    assert read_pfm(run / "depth" / "00000000.pfm").shape == (16, 24)
    assert reconstruct(str(files.scene), "--out", str(out), "--resume") == 0
    report = json.loads((run / "report.json").read_text())
    assert sorted(report["inference"]["views_done"]) == list(range(6))
    assert "input_size 96x64 -> 160x128" in report["inference"]["redone"]
    assert {read_pfm(p).shape for p in (run / "depth").glob("*.pfm")} == {(SIZE[1] // 4, SIZE[0] // 4)}
    settings = json.loads((run / "settings.json").read_text())["inference"]
    assert settings["input_size"] == list(SIZE) and settings["depth_num"] == 48


def test_a_changed_size_for_some_views_only_is_refused_in_one_line(files, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["infer", str(files.scene), "--out", str(run), "--model", MODEL, "--max-side", "96", "--only", "0,1",
                 "--no-progress"]) == 0
    capsys.readouterr()
    before = snapshot(run)
    assert main(["infer", str(files.scene), "--out", str(run), "--model", MODEL, "--only", "0", "--resume",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert f"{run}: views [1] were made with other settings (input_size 96x64 -> 160x128)" in err
    assert snapshot(run) == before


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled D=192 model")
def test_a_changed_model_redoes_inference_and_a_moved_one_does_not(files, tmp_path):
    run = tmp_path / "run"
    assert main(["infer", str(files.scene), "--out", str(run), "--model", MODEL, "--no-progress"]) == 0
    first = stamps(run / "depth")
    moved = tmp_path / "copy_of_the_model.onnx"
    shutil.copyfile(DEMO_MODEL_PATH, moved)
    assert main(["infer", str(files.scene), "--out", str(run), "--model", str(moved), "--resume",
                 "--no-progress"]) == 0
    assert stamps(run / "depth") == first  # the same model by content: nothing to redo
    assert main(["infer", str(files.scene), "--out", str(run), "--model", str(DEFAULT_MODEL_PATH), "--resume",
                 "--no-progress"]) == 0
    again = stamps(run / "depth")
    assert all(again[name] != first[name] for name in first)
    settings = json.loads((run / "settings.json").read_text())["inference"]
    assert settings["depth_num"] == 192 and settings["model"] == str(DEFAULT_MODEL_PATH)


def test_kill_9_then_resume_leaves_no_temporary_file_and_the_same_outputs(tmp_path):
    scene = make_synthetic_scene(tmp_path / "scene", seed=2003, kind="relief", width=320, height=256, num_views=6)
    whole = tmp_path / "whole"
    assert main(["infer", str(scene), "--out", str(whole), "--model", MODEL, "--no-progress", "--threads", "1"]) == 0

    run = tmp_path / "killed"
    command = [sys.executable, "-m", "m3vsnet", "infer", str(scene), "--out", str(run), "--model", MODEL,
               "--no-progress", "--threads", "1"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((run / "depth").glob("*.pfm"))) >= 2:
            break
        time.sleep(0.01)
    try:
        proc.send_signal(signal.SIGKILL)
    except ProcessLookupError:  # it finished first: the planted files below still test the clean-up
        pass
    proc.wait(timeout=30)
    # What a kill during a write leaves: mkstemp's hidden, empty file beside the target.
    (run / "depth").mkdir(parents=True, exist_ok=True)
    (run / "depth" / ".00000005.pfm.k9x_2ab.pfm").write_bytes(b"")
    (run / "preview" / ".00000005_depth.png.q1w2e3.png").parent.mkdir(parents=True, exist_ok=True)
    (run / "preview" / ".00000005_depth.png.q1w2e3.png").write_bytes(b"")

    assert main(command[3:] + ["--resume"]) == 0
    hidden = [p for p in run.rglob(".*")]
    assert hidden == [], hidden
    for path in sorted((whole / "depth").glob("*.pfm")):
        np.testing.assert_allclose(read_pfm(run / "depth" / path.name), read_pfm(path), rtol=1e-5)
    assert sorted(p.name for p in run.rglob("*") if p.is_file()) == \
        sorted(p.name for p in whole.rglob("*") if p.is_file())
