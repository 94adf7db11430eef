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
    twin: Path          # the scene with a JPEG beside view 0's PNG
    huge: Path          # the scene with one camera translated beyond float32's range
    quarter: Path       # the scene's images with the run's quarter-resolution cams
    one_source: Path    # the scene with a pair.txt of one source per view
    notes: Path         # a folder of notes (not empty, not a scene, not ours)
    run_line: Path      # the run with a fused cloud of 200 collinear points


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
    twin = _copy(scene, root / "twin")
    cv2.imwrite(str(twin / "images" / "00000000.jpg"), cv2.imread(str(twin / "images" / "00000000.png")))
    huge = _copy(scene, root / "huge")
    cam_text = (huge / "cams" / "00000004_cam.txt").read_text().splitlines()
    row = cam_text[2].split()
    cam_text[2] = " ".join(row[:3] + ["1e40"])
    (huge / "cams" / "00000004_cam.txt").write_text("\n".join(cam_text) + "\n")
    quarter = _copy(scene, root / "quarter")
    for cam in (run / "cams").glob("*_cam.txt"):
        shutil.copyfile(cam, quarter / "cams" / cam.name)
    one_source = _copy(scene, root / "one_source")
    (one_source / "pair.txt").write_text("6\n" + "".join(f"{i}\n1 {(i + 1) % 6} 1.0\n" for i in range(6)))
    notes = root / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("my notes\n")
    run_line = _copy(run, root / "run_line")
    from m3vsnet.runtime.formats.ply import PointCloud, write_ply

    line = np.linspace(0, 1, 200, dtype=np.float32)[:, None] * np.array([[10.0, 5.0, 600.0]], np.float32)
    write_ply(run_line / "points.ply", PointCloud(line, np.tile(np.float32([[0, 0, -1]]), (200, 1)),
                                                  np.full((200, 3), 128, np.uint8)))
    return Files(root, scene, run, root / "a_file", resized, run_missing, run_resized, wrong, colmap, twin, huge,
                 quarter, one_source, notes, run_line)


def _copy(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def tree_digest(*folders: Path) -> dict[str, str]:
    """Every file under ``folders`` with the SHA-256 of its bytes: inputs must come out byte-identical."""
    import hashlib

    return {str(path): hashlib.sha256(path.read_bytes()).hexdigest()
            for folder in folders for path in sorted(folder.rglob("*")) if path.is_file()}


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
     ["--geo-views 100", "cannot exceed --sources 10"]),
    ("reconstruct-max-memory-nan", ["reconstruct", "{scene}", "--out", "{out}", "--max-memory", "nan"],
     ["--max-memory", "finite"]),
    ("reconstruct-max-memory-inf", ["reconstruct", "{scene}", "--out", "{out}", "--max-memory", "inf"],
     ["--max-memory", "finite"]),
    ("reconstruct-max-memory-zero", ["reconstruct", "{scene}", "--out", "{out}", "--max-memory", "0"],
     ["--max-memory", "positive"]),
    ("reconstruct-frames", ["reconstruct", "{scene}", "--out", "{out}", "--frames", "2"], ["--frames", "at least 3"]),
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
     ["--model", "is a folder, not a model file"]),
    ("reconstruct-model-missing", ["reconstruct", "{scene}", "--out", "{out}", "--model", "{root}/no.onnx"],
     ["--model", "no.onnx", "model file is missing"]),
    ("reconstruct-resized-image", ["reconstruct", "{resized}", "--out", "{out}", "--model", MODEL],
     ["00000002.png", "80x64 image", "does not match the camera"]),
    # reconstruct: outputs never overwrite an input or a folder that is not ours
    ("reconstruct-out-holds-the-scene", ["reconstruct", "{scene}", "--out", "{root}"],
     ["--out", "contains the input", "give another --out"]),
    ("reconstruct-out-is-the-scene", ["reconstruct", "{scene}", "--out", "{scene}"],
     ["--out is the input", "would be overwritten"]),
    ("reconstruct-folder-of-scenes-into-itself", ["reconstruct", "{root}", "--out", "{root}"],
     ["--out contains the input", "{root}"]),
    ("reconstruct-out-inside-the-scene", ["reconstruct", "{scene}", "--out", "{scene}/out"],
     ["--out lies inside the input"]),
    ("reconstruct-out-is-another-scene", ["reconstruct", "{scene}", "--out", "{resized}"],
     ["{resized}", "is an MVSNet-layout scene, not an m3vsnet output folder"]),
    ("reconstruct-out-is-a-run-folder", ["reconstruct", "{scene}", "--out", "{run}"],
     ["{run}", "is a run folder", "not a batch folder"]),
    ("reconstruct-out-not-ours", ["reconstruct", "{scene}", "--out", "{notes}"],
     ["{notes}", "not empty and not an m3vsnet output folder"]),
    ("reconstruct-same-scene-twice-into-it", ["reconstruct", "{scene}", "{scene}", "--out", "{scene}"],
     ["--out is the input"]),
    # reconstruct: what the scene and the options decide, before the first view
    ("reconstruct-geo-views-above-sources", ["reconstruct", "{scene}", "--out", "{out}", "--model", MODEL,
                                             "--geo-views", "9"],
     ["--geo-views 9 asks for 9 agreeing sources", "no view has more than 5"]),
    ("reconstruct-geo-views-one-source-pairs", ["reconstruct", "{one_source}", "--out", "{out}", "--model", MODEL,
                                                "--geo-views", "3"],
     ["--geo-views 3 asks for 3 agreeing sources", "no view has more than 1 source"]),
    ("reconstruct-only-one-view", ["reconstruct", "{scene}", "--out", "{out}", "--model", MODEL, "--only", "1"],
     ["no view has a source view with a depth map", "--geo-views 0"]),
    ("reconstruct-only-repeated", ["reconstruct", "{scene}", "--out", "{out}", "--only", "1,1,1"],
     ["--only", "lists view 1 more than once"]),
    ("reconstruct-camera-overflows", ["reconstruct", "{huge}", "--out", "{out}", "--model", MODEL],
     ["00000004_cam.txt", "overflow float32"]),
    ("reconstruct-two-images-for-a-view", ["reconstruct", "{twin}", "--out", "{out}", "--model", MODEL],
     ["view 0 has 2 images (00000000.jpg, 00000000.png)"]),
    ("reconstruct-quarter-cams", ["reconstruct", "{quarter}", "--out", "{out}", "--model", MODEL],
     ["its camera (0000000", "_cam.txt)", "outside its central part", "not of this image's size"]),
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
    ("infer-out-is-the-scene", ["infer", "{scene}", "--out", "{scene}"], ["--out is the input", "{scene}"]),
    ("infer-out-is-another-scene", ["infer", "{scene}", "--out", "{resized}"],
     ["{resized}", "is an MVSNet-layout scene", "would be overwritten"]),
    ("infer-out-inside-the-scene", ["infer", "{scene}", "--out", "{scene}/run"], ["--out lies inside the input"]),
    ("infer-out-holds-the-scene", ["infer", "{scene}", "--out", "{root}"], ["--out contains the input"]),
    ("infer-out-is-a-broken-colmap-project", ["infer", "{scene}", "--out", "{colmap_no_cameras}"],
     ["{colmap_no_cameras}", "not empty and not an m3vsnet output folder"]),
    ("infer-out-not-ours", ["infer", "{scene}", "--out", "{notes}"],
     ["{notes}", "not empty and not an m3vsnet output folder (no settings.json)"]),
    ("infer-two-images-for-a-view", ["infer", "{twin}", "--out", "{out}", "--model", MODEL],
     ["{twin}/images", "view 0 has 2 images (00000000.jpg, 00000000.png); keep one"]),
    ("infer-camera-overflows", ["infer", "{huge}", "--out", "{out}", "--model", MODEL],
     ["00000004_cam.txt", "overflow float32"]),
    ("infer-quarter-cams", ["infer", "{quarter}", "--out", "{out}", "--model", MODEL],
     ["_cam.txt", "not of this image's size"]),
    ("infer-unknown-option", ["infer", "{scene}", "--out", "{out}", "--bogus"],
     ["m3vsnet infer: error: unrecognized arguments: --bogus"]),
    ("infer-only-repeated", ["infer", "{scene}", "--out", "{out}", "--only", "2,0,2"],
     ["--only", "lists view 2 more than once"]),
    # fuse
    ("fuse-run-missing", ["fuse", "{root}/norun"], ["norun", "run folder does not exist"]),
    ("fuse-preview-below-a-file", ["fuse", "{run}", "--out", "{out}.ply", "--preview", "{file}/x.png"],
     ["--preview", "{file}", "is a file"]),
    ("fuse-out-is-a-folder", ["fuse", "{run}", "--out", "{root}"], ["--out", "is a folder, not a file name"]),
    ("fuse-geo-depth-nan", ["fuse", "{run}", "--out", "{out}.ply", "--geo-depth", "nan"], ["--geo-depth", "finite"]),
    ("fuse-geo-views-above-sources", ["fuse", "{run}", "--out", "{out}.ply", "--geo-views", "11"],
     ["--geo-views 11", "cannot exceed --sources 10"]),
    ("fuse-photometric-one", ["fuse", "{run}", "--out", "{out}.ply", "--photometric", "1"],
     ["--photometric", "[0, 1)"]),
    ("fuse-missing-depth-map", ["fuse", "{run_missing}", "--out", "{out}.ply"],
     ["00000003.pfm", "depth map is missing", "--skip-bad-views"]),
    ("fuse-depth-map-resized", ["fuse", "{run_resized}", "--out", "{out}.ply"],
     ["00000001.pfm", "20x16 depth map", "does not match the camera"]),
    ("fuse-geo-views-above-the-views-sources", ["fuse", "{run}", "--out", "{out}.ply", "--geo-views", "10"],
     ["{run}", "--geo-views 10 asks for 10 agreeing sources", "no view has more than 5"]),
    ("fuse-keeps-no-point", ["fuse", "{run}", "--out", "{out}.ply", "--geo-views", "5", "--geo-depth", "1e-9"],
     ["{run}", "fusion kept no point", "no pixel agreed with --geo-views 5 sources"]),
    # export-colmap
    ("export-colmap-run-missing", ["export-colmap", "{root}/norun", "{out}"], ["norun", "run folder does not exist"]),
    ("export-colmap-into-the-run", ["export-colmap", "{run}", "{run}"], ["{run}", "the run folder itself"]),
    ("export-colmap-over-a-scene", ["export-colmap", "{run}", "{scene}"],
     ["{scene}", "not a COLMAP workspace written by m3vsnet"]),
    ("export-colmap-geo-views-above-sources", ["export-colmap", "{run}", "{out}", "--geo-views", "11"],
     ["--geo-views 11", "cannot exceed"]),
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
    ("info-two-images-for-a-view", ["info", "{twin}"], ["problem:", "view 0 has 2 images"]),
    ("info-camera-overflows", ["info", "{huge}"], ["problem:", "00000004_cam.txt", "overflow float32"]),
    ("info-colmap-without-cameras", ["info", "{colmap_no_cameras}"],
     ["colmap_no_cameras/sparse", "no cameras.bin or cameras.txt"]),
    # convert
    ("convert-out-is-a-file", ["convert", "{colmap_no_cameras}", "{file}"], ["{file}", "is a file"]),
    ("convert-out-not-empty", ["convert", "{colmap_no_cameras}", "{scene}"], ["{scene}", "not empty"]),
    ("convert-alpha", ["convert", "{colmap_no_cameras}", "{out}", "--alpha", "2"], ["--alpha", "must be in [0, 1]"]),
    ("convert-margin", ["convert", "{colmap_no_cameras}", "{out}", "--margin", "1"], ["--margin", "[0, 1)"]),
    ("convert-every", ["convert", "{colmap_no_cameras}", "{out}", "--every", "0"], ["--every", "positive"]),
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
    ("adapt-steps", ["adapt", "{scene}", "--out", "{out}.onnx", "--steps", "-5"], ["--steps", "positive"]),
    ("adapt-steps-zero", ["adapt", "{scene}", "--out", "{out}.onnx", "--steps", "0"], ["--steps", "positive"]),
    ("adapt-minutes-zero", ["adapt", "{scene}", "--out", "{out}.onnx", "--minutes", "0"], ["--minutes", "positive"]),
    ("adapt-size", ["adapt", "{scene}", "--out", "{out}.onnx", "--size", "100x64"], ["--size", "multiples of 32"]),
    ("adapt-from-missing", ["adapt", "{scene}", "--out", "{out}.onnx", "--from", "{root}/none.pt"],
     ["none.pt", "is missing"]),
    ("reconstruct-adapt-with-model", ["reconstruct", "{scene}", "--out", "{out}", "--adapt", "3", "--model",
                                      "{file}"], ["--adapt", "--model"]),
    ("mesh-run-missing", ["mesh", "{root}/none"], ["none", "does not exist"]),
    ("mesh-depth", ["mesh", "{run}", "--depth", "0"], ["--depth"]),
    ("mesh-collinear-cloud", ["mesh", "{run_line}", "--out", "{out}.ply"], ["200 points lie on a line"]),
    ("pseudo-label-data-missing", ["pseudo-label", "{root}/none", "--out", "{out}"], ["none", "does not exist"]),
    ("pseudo-label-out-is-the-scene", ["pseudo-label", "{scene}", "--out", "{scene}"],
     ["--out is the input", "would be overwritten"]),
    ("pseudo-label-out-holds-the-scene", ["pseudo-label", "{scene}", "--out", "{root}"],
     ["--out contains the input", "would overwrite it"]),
    ("pseudo-label-geo-views-above-sources", ["pseudo-label", "{scene}", "--out", "{out}", "--geo-views", "5",
                                              "--sources", "4"], ["--geo-views 5", "cannot exceed --sources 4"]),
    ("pseudo-label-max-side", ["pseudo-label", "{scene}", "--out", "{out}", "--max-side", "8"],
     ["--max-side", "at least 32"]),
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
                                                       "run_resized", "wrong_model", "colmap_no_cameras", "twin",
                                                       "huge", "quarter", "one_source", "notes", "run_line")}
    values["out"] = str(tmp_path / "out")
    argv = [part.format(**values) for part in argv]
    words = [word.format(**values) for word in words]
    before, contents = snapshot(files.root, tmp_path), tree_digest(files.root)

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
    assert tree_digest(files.root) == contents  # every input byte-identical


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


def test_info_names_every_view_whose_camera_is_of_another_size(files, capsys):
    assert main(["info", str(files.quarter)]) == 2
    problems = [line for line in capsys.readouterr().err.splitlines() if "problem:" in line]
    assert len(problems) == 6 and all("not of this image's size" in line for line in problems), problems


def test_a_cloud_of_no_point_fails_the_scene_with_the_reason(files, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["reconstruct", "--model", MODEL, "--quiet", str(files.scene), "--out", str(out),
                 "--photometric", "0.9999"]) == 2
    captured = capsys.readouterr()
    row = next(line for line in captured.out.splitlines() if " mvsnet " in line)
    assert "failed" in row and "fusion kept no point: the confidence threshold (--photometric 0.9999) kept no" in row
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
    # The reported failure: two views at a smaller size, then the whole scene resumed at full size.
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


# --- resume redoes exactly what changed -------------------------------------------------------------
def _replace_image(run_scene: Path, view: int) -> None:
    path = run_scene / "images" / f"{view:08d}.png"
    image = cv2.imread(str(path))
    cv2.imwrite(str(path), np.ascontiguousarray(image[:, ::-1]))  # mirrored: same size, other content


def _shift_camera(run_scene: Path, view: int) -> None:
    path = run_scene / "cams" / f"{view:08d}_cam.txt"
    lines = path.read_text().splitlines()
    row = lines[1].split()
    lines[1] = " ".join(row[:3] + [str(float(row[3]) + 5.0)])
    path.write_text("\n".join(lines) + "\n")


def _truncate_depth(run: Path, view: int) -> None:
    path = run / "depth" / f"{view:08d}.pfm"
    path.write_bytes(path.read_bytes()[:-100])


def _reorder_pair(run_scene: Path, view: int) -> None:
    from m3vsnet.runtime.formats.pairfile import format_pairs, read_pairs

    pairs = read_pairs(run_scene / "pair.txt")
    pairs[view] = pairs[view][::-1]
    (run_scene / "pair.txt").write_text(format_pairs(pairs))


def _readers(scene: Path, changed: int, num_views: int = 3) -> list[int]:
    """The views whose depth map reads view ``changed``: itself and the views that take it as a source."""
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    loaded = load_scene(scene)
    return sorted(v for v in loaded.view_ids if v == changed or changed in loaded.sources(v, num_views - 1))


# name, what is changed (in the scene or the run), the views that must be computed again
STALE_CASES = [
    ("image-replaced", lambda scene, run: _replace_image(scene, 2), lambda scene: _readers(scene, 2)),
    ("cam-changed", lambda scene, run: _shift_camera(scene, 4), lambda scene: _readers(scene, 4)),
    ("pair-line-changed", lambda scene, run: _reorder_pair(scene, 1), lambda scene: [1]),
    ("depth-map-truncated", lambda scene, run: _truncate_depth(run, 3), lambda scene: [3]),
    ("preview-deleted", lambda scene, run: (run / "preview" / "00000005_depth.png").unlink(), lambda scene: [5]),
    ("nothing-changed", lambda scene, run: None, lambda scene: []),
]


@pytest.mark.parametrize("name, change, expected", STALE_CASES, ids=[c[0] for c in STALE_CASES])
def test_resume_recomputes_exactly_the_views_whose_inputs_or_outputs_changed(files, tmp_path, caplog, name, change,
                                                                           expected):
    scene = _copy(files.scene, tmp_path / "scene")
    run = tmp_path / "run"
    infer = ["infer", str(scene), "--out", str(run), "--model", MODEL, "--no-progress"]
    assert main(infer) == 0
    change(scene, run)
    redo = expected(scene)
    before = stamps(run / "depth")
    caplog.clear()
    assert main(infer + ["--resume"]) == 0
    after = stamps(run / "depth")
    assert sorted(n for n in after if after[n] != before.get(n)) == [f"{v:08d}.pfm" for v in redo]
    if redo:
        assert "computed again" in caplog.text and f"view {redo[0]}" in caplog.text, caplog.text
    settings = json.loads((run / "settings.json").read_text())
    assert settings["kind"] == "m3vsnet run" and sorted(map(int, settings["views"])) == list(range(6))


def test_a_reconstruct_resumed_after_its_input_changed_serves_no_stale_cloud(files, tmp_path):
    scene = _copy(files.scene, tmp_path / "scene")
    out = tmp_path / "out"
    assert reconstruct(str(scene), "--out", str(out)) == 0
    ply = (out / "scene" / "points.ply").read_bytes()
    _replace_image(scene, 0)
    assert reconstruct(str(scene), "--out", str(out), "--resume") == 0
    report = json.loads((out / "scene" / "report.json").read_text())
    assert report["status"] == "done" and 0 in report["inference"]["views_done"]
    assert (out / "scene" / "points.ply").read_bytes() != ply


# --- one run per folder -------------------------------------------------------------------------------
def test_a_second_run_into_a_locked_folder_is_one_line_and_touches_nothing(files, tmp_path, capsys):
    from m3vsnet.runtime.runs.ownership import RunLock

    run = _copy(files.run, tmp_path / "run")
    before = tree_digest(run)
    with RunLock(run, "run folder"):
        assert main(["infer", str(files.scene), "--out", str(run), "--model", MODEL, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and f"{run}: another m3vsnet run is writing this run folder (pid " in err, err
        out = tmp_path / "batch"
        out.mkdir()
        with RunLock(out, "batch folder"):
            assert reconstruct(str(files.scene), "--out", str(out)) == 2
            err = capsys.readouterr().err.strip()
            assert err.count("\n") == 0 and "another m3vsnet run is writing this batch folder" in err, err
        assert not any(out.iterdir())
    digest = tree_digest(run)
    digest.pop(str(run / ".m3vsnet.lock"), None)
    assert digest == before


def test_the_lock_of_a_killed_run_is_taken_over(files, tmp_path):
    run = tmp_path / "run"
    code = ("import os, sys\nfrom pathlib import Path\nfrom m3vsnet.runtime.runs.ownership import RunLock\n"
            "RunLock(Path(sys.argv[1])).acquire()\nos._exit(0)\n")  # dies holding it: no release
    subprocess.run([sys.executable, "-c", code, str(run)], check=True, timeout=60)
    assert (run / ".m3vsnet.lock").is_file()
    assert main(["infer", str(files.scene), "--out", str(run), "--model", MODEL, "--no-progress"]) == 0
    assert not (run / ".m3vsnet.lock").exists()


# --- faults of one scene are that scene's, and the batch goes on ---------------------------------------
def _engine_fault(monkeypatch):
    from m3vsnet.runtime.engine import estimator as inference

    real = inference.DepthEstimator.estimate_prepared

    def flaky(self, images, cams, depth_values=None):
        if cams[0].extrinsic[0, 3] == FAULTY_MARK:
            raise RuntimeError("[ONNXRuntimeError] : 1 : FAIL : Non-zero status code returned while running "
                               "GatherElements node")
        return real(self, images, cams, depth_values)

    monkeypatch.setattr(inference.DepthEstimator, "estimate_prepared", flaky)


FAULTY_MARK = 12.5


def _faulty_scene(files, tmp_path, kind):
    scene = _copy(files.scene, tmp_path / "a_faulty")
    if kind == "engine":
        path = scene / "cams" / "00000000_cam.txt"
        lines = path.read_text().splitlines()
        row = lines[1].split()
        lines[1] = " ".join(row[:3] + [str(FAULTY_MARK)])
        path.write_text("\n".join(lines) + "\n")
    else:
        shutil.rmtree(scene)
        shutil.copytree(files.huge, scene)
    return scene


@pytest.mark.parametrize("kind, words", [("engine", "RuntimeError: [ONNXRuntimeError]"),
                                         ("overflow", "overflow float32")])
def test_a_fault_fails_its_scene_and_the_batch_finishes(files, tmp_path, monkeypatch, capsys, kind, words):
    if kind == "engine":
        _engine_fault(monkeypatch)
    faulty = _faulty_scene(files, tmp_path, kind)
    good = _copy(files.scene, tmp_path / "b_good")
    out = tmp_path / "out"
    assert reconstruct(str(faulty), str(good), "--out", str(out)) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    rows = {line.split()[0]: line for line in captured.out.splitlines() if line.split()[:1] in (["a_faulty"],
                                                                                               ["b_good"])}
    assert "failed" in rows["a_faulty"] and words in rows["a_faulty"], captured.out
    assert " done " in rows["b_good"]
    assert "1 of 2 scenes failed: a_faulty" in captured.err
    assert (out / "index.html").is_file() and (out / "b_good" / "points.ply").is_file()
    batch = json.loads((out / "batch.json").read_text())
    assert [s["status"] for s in batch["scenes"]] == ["failed", "done"]


def test_a_full_disk_fails_the_scene_in_one_line(files, tmp_path, capsys):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    full = tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(full)],
                      capture_output=True).returncode != 0:
        pytest.skip("this machine does not let the test mount a tmpfs")
    try:
        status = reconstruct(str(files.scene), "--out", str(full / "out"))
        captured = capsys.readouterr()
        assert status == 2 and "Traceback" not in captured.out + captured.err
        text = captured.out + captured.err
        assert "No space left on device" in text, text
        assert sum("No space left on device" in line for line in captured.err.splitlines()) <= 1
    finally:
        subprocess.run(["umount", str(full)], check=True)


def test_sigterm_says_so_and_exits_143(files, tmp_path):
    command = [sys.executable, "-m", "m3vsnet", "infer", str(files.scene), "--out", str(tmp_path / "run"),
               "--model", MODEL, "--no-progress", "--threads", "1"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not (tmp_path / "run" / "settings.json").exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal")
    assert proc.returncode == 143 and "m3vsnet infer: terminated (SIGTERM)" in err and "Traceback" not in err, err


def test_sigterm_stops_a_batch_with_143_and_resume_completes_it_to_a_clean_runs_bytes(files, tmp_path):
    """SIGTERM during a batch's first scene: exit 143, the next scene never starts (a scene's error handler
    does not take the signal for that scene's fault), and ``--resume`` finishes both to a clean run's depth."""
    second = _copy(files.scene, tmp_path / "inputs" / "b_scene")
    first = _copy(files.scene, tmp_path / "inputs" / "a_scene")
    out = tmp_path / "out"
    command = [sys.executable, "-m", "m3vsnet", "reconstruct", str(first), str(second), "--out", str(out),
               "--model", MODEL, "--quiet", "--threads", "1", "--backend", "onnxruntime"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not any((out / "a_scene" / "depth").glob("*.pfm")):
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the batch finished before the signal")
    assert proc.returncode == 143 and "terminated (SIGTERM)" in err and "Traceback" not in err, err
    assert not (out / "b_scene" / "depth").is_dir() or not any((out / "b_scene" / "depth").iterdir())
    assert reconstruct(str(first), str(second), "--out", str(out), "--model", MODEL, "--threads", "1",
                       "--backend", "onnxruntime", "--resume") == 0
    clean = tmp_path / "clean"
    assert reconstruct(str(first), str(second), "--out", str(clean), "--model", MODEL, "--threads", "1",
                       "--backend", "onnxruntime") == 0
    for name in ("a_scene", "b_scene"):
        assert tree_digest(out / name / "depth") and (
            _relative_digest(out / name / "depth") == _relative_digest(clean / name / "depth"))


# --- defaults that just work, and what they say ------------------------------------------------------
def test_a_two_view_scene_reconstructs_with_the_defaults_and_says_how(tmp_path, capsys, caplog):
    scene = make_synthetic_scene(tmp_path / "two", seed=2005, kind="heightfield", width=SIZE[0], height=SIZE[1],
                                 num_views=2)
    out = tmp_path / "out"
    assert reconstruct(str(scene), "--out", str(out)) == 0, capsys.readouterr()
    report = json.loads((out / "two" / "report.json").read_text())
    assert report["inference"]["num_views"] == 2 and report["fusion"]["geo_views"] == 1
    assert report["points"] > 0 and "2 views: each depth map from 2 views" in caplog.text, caplog.text
    assert "the geometric check asks 1 to agree" in caplog.text


def test_a_view_named_twice_is_one_scene_and_a_scene_with_ground_truth_is_scored(files, tmp_path, capsys):
    out = tmp_path / "out"
    assert reconstruct(str(files.scene), str(files.scene), "--out", str(out)) == 0
    captured = capsys.readouterr().out
    assert sum(1 for line in captured.splitlines() if " mvsnet " in line) == 1, captured
    assert "scene: accuracy" in captured and "scene: depth maps" in captured
    report = json.loads((out / "scene" / "report.json").read_text())
    assert report["metrics"]["cloud"]["overall"] > 0 and "depth" in report["metrics"]


def test_a_cam_file_with_a_byte_order_mark_reads(files, tmp_path, capsys):
    scene = _copy(files.scene, tmp_path / "bom")
    for cam in (scene / "cams").glob("*_cam.txt"):
        cam.write_bytes(b"\xef\xbb\xbf" + cam.read_bytes())
    assert main(["info", str(scene)]) == 0
    assert "problem" not in capsys.readouterr().out


def test_fusing_without_confidence_maps_says_the_photometric_filter_is_off(files, tmp_path, caplog):
    run = _copy(files.run, tmp_path / "run")
    shutil.rmtree(run / "confidence")
    assert main(["fuse", str(run), "--quiet", "--no-report"]) == 0
    assert "no confidence/ folder: the photometric filter" in caplog.text
    assert "fusing with the model's confidence threshold" not in caplog.text


def test_adapt_resumed_with_another_window_size_is_refused(files, tmp_path, capsys):
    pytest.importorskip("torch")
    work = tmp_path / "model.adapt"
    work.mkdir()
    (work / "last.pt").write_bytes(b"an earlier run's checkpoint")
    (work / "config.json").write_text(json.dumps({"width": 160, "height": 128, "depth_num": 192, "num_views": 3}))
    assert main(["adapt", str(files.scene), "--out", str(tmp_path / "model.onnx"), "--resume", "--size", "224x160",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--size 160x128 (asked 224x160)" in err and err.count("\n") == 1, err


def test_photos_with_an_exif_rotation_are_found(tmp_path):
    import struct

    from m3vsnet.runtime.formats.images import exif_rotated

    image = (np.random.default_rng(0).random((64, 96, 3)) * 255).astype(np.uint8)
    jpeg = cv2.imencode(".jpg", image)[1].tobytes()
    tiff = b"MM\x00\x2a" + struct.pack(">IH", 8, 1) + struct.pack(">HHII", 0x0112, 3, 1, 6 << 16) + struct.pack(">I", 0)
    app1 = b"Exif\x00\x00" + tiff  # one IFD entry: Orientation = 6 (turned 90 degrees when shown)
    (tmp_path / "plain.jpg").write_bytes(jpeg)
    (tmp_path / "turned.jpg").write_bytes(jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:])
    cv2.imwrite(str(tmp_path / "plain.png"), image)
    assert not exif_rotated(tmp_path / "plain.jpg") and not exif_rotated(tmp_path / "plain.png")
    assert exif_rotated(tmp_path / "turned.jpg")


# --- inputs of the same name ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def namesakes(files) -> tuple[Path, Path]:
    """Two different scenes in folders of the same name: ``x1/scan`` (the module's scene) and ``x2/scan``."""
    first = _copy(files.scene, files.root / "x1" / "scan")
    second = make_synthetic_scene(files.root / "x2" / "scan", seed=2002, kind="heightfield", width=SIZE[0],
                                  height=SIZE[1], num_views=6)
    return first, second


def _relative_digest(folder: Path) -> dict[str, str]:
    return {str(Path(path).relative_to(folder)): digest for path, digest in tree_digest(folder).items()}


def test_another_input_of_the_same_name_is_refused_and_the_results_stay(files, namesakes, tmp_path, capsys):
    """``reconstruct x1/scan --out OUT`` then ``reconstruct x2/scan --out OUT``: the second is refused in one
    line naming both inputs (with or without --resume), OUT/scan untouched; --overwrite replaces it whole."""
    first, second = namesakes
    out = tmp_path / "out"
    assert reconstruct(str(first), "--out", str(out)) == 0
    inputs, results = tree_digest(first, second), tree_digest(out)
    capsys.readouterr()
    for extra in ([], ["--resume"]):
        assert reconstruct(str(second), "--out", str(out), *extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(first.absolute()) in err[0] and str(second.absolute()) in err[0], err
        assert "--overwrite" in err[0] and str(out / "scan") in err[0]
        assert tree_digest(out) == results and tree_digest(first, second) == inputs
    assert reconstruct(str(second), "--out", str(out), "--overwrite") == 0
    assert json.loads((out / "scan" / "input.json").read_text())["input"] == str(second.absolute())
    alone = tmp_path / "alone"
    assert reconstruct(str(second), "--out", str(alone)) == 0
    replaced, fresh = _relative_digest(out / "scan"), _relative_digest(alone / "scan")
    assert replaced.keys() == fresh.keys()  # nothing of x1/scan's results is left beside x2/scan's
    assert {k: v for k, v in replaced.items() if k.startswith(("depth/", "confidence/"))} == \
           {k: v for k, v in fresh.items() if k.startswith(("depth/", "confidence/"))}
    # a copy of x1/scan elsewhere, --overwrite --resume: nothing of x2/scan's is kept as "complete"
    copy = _copy(first, tmp_path / "x3" / "scan")
    assert reconstruct(str(copy), "--out", str(out), "--overwrite", "--resume") == 0
    assert json.loads((out / "scan" / "input.json").read_text())["input"] == str(copy.absolute())
    report = json.loads((out / "scan" / "report.json").read_text())
    assert report["inference"]["views_skipped"] == [] and len(report["inference"]["views_done"]) == 6
    assert _relative_digest(out / "scan").keys() == fresh.keys()
    assert tree_digest(first, second) == inputs


def test_inputs_of_the_same_name_in_one_command_get_folders_of_their_own(files, namesakes, tmp_path):
    first, second = namesakes
    out = tmp_path / "out"
    inputs = tree_digest(first, second)
    assert reconstruct(str(first), str(second), "--out", str(out)) == 0
    for name, scene in (("x1_scan", first), ("x2_scan", second)):
        assert json.loads((out / name / "input.json").read_text())["input"] == str(scene.absolute())
        assert json.loads((out / name / "report.json").read_text())["status"] == "done"
    assert tree_digest(out / "x1_scan" / "depth") != tree_digest(out / "x2_scan" / "depth")
    assert not (out / "scan").exists() and tree_digest(first, second) == inputs


def test_distinct_names_tell_every_scene_apart():
    from m3vsnet.batch import distinct_names

    assert distinct_names([Path("a/s1"), Path("a/s2")]) == ["s1", "s2"]
    assert distinct_names([Path("x1/scan"), Path("x2/scan"), Path("y/other")]) == ["x1_scan", "x2_scan", "other"]
    assert distinct_names([Path("a/x/scan"), Path("b/x/scan"), Path("c/scan")]) == ["a_x_scan", "b_x_scan", "c_scan"]
    names = distinct_names([Path("x1/scan"), Path("x2/scan"), Path("z/x1_scan")])
    assert len(set(names)) == 3 and names[1] == "x2_scan"


# --- adapt's model goes neither into a scene nor into the package ------------------------------------
def _package_models() -> dict[str, str]:
    digest = tree_digest(DEFAULT_MODEL_PATH.parent)
    assert any(path.endswith(".onnx") for path in digest)
    return digest


ADAPT_OUT_CASES = [
    ("bundled-default", lambda f, t: [str(DEFAULT_MODEL_PATH)], "--out is a bundled model of m3vsnet"),
    ("bundled-demo", lambda f, t: [str(DEMO_MODEL_PATH)], "--out is a bundled model of m3vsnet"),
    ("models-folder", lambda f, t: [str(DEFAULT_MODEL_PATH.parent / "mine.onnx")], "bundled models' folder"),
    ("package", lambda f, t: [str(DEFAULT_MODEL_PATH.parents[1] / "mine.onnx")],
     "lies inside the installed m3vsnet package"),
    ("in-scene", lambda f, t: [str(t / "scene" / "model.onnx")], "lies inside the input"),
    ("over-scene", lambda f, t: [str(t / "scene" / "images" / "00000000.onnx")], "lies inside the input"),
    ("existing", lambda f, t: [str(f.file.parent / "existing.onnx")], "--out exists: give --overwrite to replace it"),
    ("work-in-scene", lambda f, t: [str(t / "model.onnx"), "--work", str(t / "scene" / "work")],
     "--work lies inside the input"),
    ("work-in-package", lambda f, t: [str(t / "model.onnx"), "--work", str(DEFAULT_MODEL_PATH.parents[1] / "w")],
     "--work lies inside the installed m3vsnet package"),
]


@pytest.mark.parametrize("name, out, words", ADAPT_OUT_CASES, ids=[c[0] for c in ADAPT_OUT_CASES])
def test_adapt_refuses_an_out_in_the_package_or_the_scene_or_over_a_file(files, tmp_path, capsys, name, out,
                                                                          words):
    pytest.importorskip("torch")
    scene = _copy(files.scene, tmp_path / "scene")
    existing = files.file.parent / "existing.onnx"
    existing.write_bytes(b"an earlier model")
    models, inputs = _package_models(), tree_digest(scene, existing)
    package = snapshot(DEFAULT_MODEL_PATH.parents[1])
    argv = ["adapt", str(scene), "--out", *out(files, tmp_path), "--steps", "1", "--quiet"]

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err and "Traceback" not in err, err
    assert _package_models() == models and tree_digest(scene, existing) == inputs
    assert snapshot(DEFAULT_MODEL_PATH.parents[1]) == package  # no model, no .adapt folder in the package
    assert not list(tmp_path.glob("*.adapt")) and not list(scene.rglob("*.adapt"))


def test_adapt_replaces_an_existing_model_only_when_forced_or_by_its_own_run(files, tmp_path):
    from m3vsnet.adaptation import SUMMARY_NAME, _check_outputs
    from m3vsnet.runtime.errors import InputError

    out = tmp_path / "model.onnx"
    out.write_bytes(b"an earlier model")
    work = out.with_suffix(".adapt")
    with pytest.raises(InputError, match="--overwrite"):
        _check_outputs(out, files.scene, work, overwrite=False)  # not this adaptation's model
    _check_outputs(out, files.scene, work, overwrite=True)
    work.mkdir()
    (work / SUMMARY_NAME).write_text("{}")
    _check_outputs(out, files.scene, work, overwrite=False)


# --- a run folder belongs to its scene ----------------------------------------------------------------
@pytest.mark.parametrize("resume", [False, True])
def test_infer_into_another_scenes_run_folder_is_refused_and_touches_nothing(files, tmp_path, capsys, resume):
    run = _copy(files.run, tmp_path / "run")
    assert main(["fuse", str(run), "--quiet", "--no-preview"]) == 0
    assert (run / "points.ply").is_file()
    other = make_synthetic_scene(tmp_path / "other", seed=2002, kind="heightfield", width=SIZE[0], height=SIZE[1],
                                 num_views=6)
    capsys.readouterr()
    before = tree_digest(run, other)

    assert main(["infer", str(other), "--out", str(run), "--model", MODEL, "--quiet",
                 *(["--resume"] if resume else [])]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{run}: --out is the run folder of another scene" in err, err
    assert "points.ply" in err and str(other) in err
    assert tree_digest(run, other) == before

    # its own scene, moved: still its run folder (the files' content decides, not their place)
    moved = _copy(files.scene, tmp_path / "moved")
    depth = tree_digest(run / "depth")
    assert main(["infer", str(moved), "--out", str(run), "--model", MODEL, "--quiet", "--resume"]) == 0
    assert tree_digest(run / "depth") == depth


# --- export-colmap on a full disk ---------------------------------------------------------------------
def _workspace_run(files, tmp_path) -> Path:
    run = _copy(files.run, tmp_path / "run")
    assert main(["fuse", str(run), "--quiet", "--no-preview", "--no-report", "--photometric", "0.05"]) == 0
    return run


def _export(run: Path, out: Path) -> int:
    return main(["export-colmap", str(run), str(out), "--quiet", "--photometric", "0.05"])


@pytest.mark.parametrize("earlier", [False, True])
def test_a_full_disk_in_export_colmap_names_the_file_and_leaves_out_as_it_was(files, tmp_path, monkeypatch, capsys,
                                                                            earlier):
    import errno

    run, out = _workspace_run(files, tmp_path), tmp_path / "ws"
    if earlier:
        assert _export(run, out) == 0
        (out / "stereo" / "depth_maps" / "a-file-of-an-earlier-export.bin").write_bytes(b"old")
    before = tree_digest(out) if earlier else None
    real, writes = Path.write_bytes, []

    def full_after_four(self, data):
        if str(out) in str(self):
            writes.append(self)
            if len(writes) > 4:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full_after_four)
    capsys.readouterr()
    assert _export(run, out) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{out}/" in err and ": No space left on device" in err, err
    assert ".m3vsnet-partial" not in err and f"{out}/." not in err  # the file's own name, not a temporary one
    if earlier:
        assert tree_digest(out) == before  # the earlier workspace whole
    else:
        assert not out.exists()             # no partial workspace

    monkeypatch.setattr(Path, "write_bytes", real)  # space freed: the retry writes the workspace
    assert _export(run, out) == 0
    assert json.loads((out / "m3vsnet-workspace.json").read_text())["views"] == 6
    assert not list(out.glob(".*")) and not (out / "stereo" / "depth_maps" / "a-file-of-an-earlier-export.bin").exists()


def test_export_colmap_onto_a_real_full_disk_then_the_retry(files, tmp_path, capsys):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    run, full = _workspace_run(files, tmp_path), tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(full)],
                      capture_output=True).returncode != 0:
        pytest.skip("this machine does not let the test mount a tmpfs")
    try:
        capsys.readouterr()
        assert _export(run, full / "ws") == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{full / 'ws'}/" in err and "No space left on device" in err, err
        assert not any(full.iterdir())
        subprocess.run(["mount", "-o", "remount,size=64m", str(full)], check=True)
        assert _export(run, full / "ws") == 0
        assert (full / "ws" / "m3vsnet-workspace.json").is_file()
    finally:
        subprocess.run(["umount", str(full)], check=True)


# --- the library checks what the commands check -------------------------------------------------------
def _views(scene: Path, ids=(0, 1, 2)):
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.formats.images import read_image

    return ([read_image(scene / "images" / f"{i:08d}.png") for i in ids],
            [read_cam(scene / "cams" / f"{i:08d}_cam.txt") for i in ids])


@pytest.fixture(scope="module")
def estimator():
    from m3vsnet.runtime.engine.estimator import DepthEstimator

    return DepthEstimator(MODEL, threads=1)


def test_the_library_refuses_an_image_resized_after_calibration(files, estimator):
    from m3vsnet.runtime.errors import InputError

    images, cams = _views(files.scene)
    images[2] = cv2.resize(images[2], (SIZE[0] // 2, SIZE[1] // 2))
    with pytest.raises(InputError, match=r"^view 2 \(images\[2\], cams\[2\]\): the principal point .* not of this "
                                         r"image's size"):
        estimator.estimate(images, cams)


def test_the_library_refuses_cameras_of_another_size_than_the_images(files, estimator):
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.runtime.geometry.cameras import scale_camera

    images, cams = _views(files.scene)
    with pytest.raises(InputError, match=r"^view 0 .*the camera is not of this image's size"):
        estimator.estimate(images, [scale_camera(cam, 2.0) for cam in cams])  # full-size cams, half-size images
    small = [cv2.resize(image, (SIZE[0] // 2, SIZE[1] // 2)) for image in images]
    with pytest.raises(InputError, match=r"not of this image's size"):
        estimator.estimate(small, cams)
    assert estimator.estimate(small, [scale_camera(cam, 0.5) for cam in cams]).depth.shape == (16, 16)  # 64x64 in


@pytest.mark.parametrize("break_views, words", [
    (lambda images, cams, scene: ([str(scene / "images" / f"{i:08d}.png") for i in range(3)], cams),
     r"images\[0\] is the path '.*00000000.png', not an image: give uint8 RGB \(H, W, 3\) arrays"),
    (lambda images, cams, scene: (images, [None] * 3), r"cams\[0\] is NoneType, not a Camera"),
    (lambda images, cams, scene: ([image.astype(np.float32) for image in images], cams),
     r"images\[0\] must be a uint8 RGB \(H, W, 3\) array, not float32"),
    (lambda images, cams, scene: (images, cams[:2]), r"3 images but 2 cameras"),
], ids=["paths", "no-cameras", "float-images", "fewer-cameras"])
def test_the_library_says_what_is_wrong_with_its_arguments(files, estimator, break_views, words):
    from m3vsnet.runtime.errors import InputError

    images, cams = break_views(*_views(files.scene), files.scene)
    with pytest.raises(InputError, match=words):
        estimator.estimate(images, cams)


# --- one estimator, many threads --------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_one_estimator_called_from_four_threads_gives_the_serial_bytes(tmp_path, backend):
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from m3vsnet.runtime.engine.backends import openvino_installed
    from m3vsnet.runtime.engine.estimator import DepthEstimator

    if backend == "openvino" and not openvino_installed():
        pytest.skip("OpenVINO is not installed")
    scene = make_synthetic_scene(tmp_path / "scene", seed=2007, kind="heightfield", width=256, height=192,
                                 num_views=6)
    requests = [_views(scene, (ref, (ref + 1) % 6, (ref + 2) % 6)) for ref in range(4)]
    estimator = DepthEstimator(MODEL, threads=1, backend=backend, precision="fp32")
    serial = [estimator.estimate(images, cams) for images, cams in requests]
    assert serial[0].depth.tobytes() == estimator.estimate(*requests[0]).depth.tobytes()  # serial repeats exactly
    start = threading.Barrier(4)

    def call(index: int):
        start.wait()
        return estimator.estimate(*requests[index])

    for _ in range(3):
        with ThreadPoolExecutor(4) as pool:
            concurrent = list(pool.map(call, range(4)))
        for alone, together in zip(serial, concurrent):
            for name in ("depth", "confidence", "depth_initial"):
                assert getattr(together, name).tobytes() == getattr(alone, name).tobytes(), name


# --- reports hold numbers as numbers ----------------------------------------------------------------------
def test_report_counts_are_integers_and_the_index_shows_no_none(files, tmp_path, capsys):
    failing = _copy(files.huge, tmp_path / "a_failing")
    good = _copy(files.scene, tmp_path / "b_good")
    out = tmp_path / "out"
    assert reconstruct(str(failing), str(good), "--out", str(out)) == 2
    capsys.readouterr()
    report = json.loads((out / "b_good" / "report.json").read_text())
    per_view = report["fusion"]["per_view"]
    assert per_view and all(isinstance(v[key], int) and not isinstance(v[key], bool)
                            for v in per_view.values() for key in ("valid", "photometric", "kept")), per_view
    page = (out / "index.html").read_text()
    assert "None" not in page
    failed_row = next(row for row in page.split("<tr>") if "a_failing" in row)
    assert "failed" in failed_row and "&ndash;" in failed_row


# --- messages that say the real fault ---------------------------------------------------------------------
@pytest.mark.parametrize("photos", [1, 2])
def test_a_folder_of_too_few_photos_says_so(files, tmp_path, capsys, photos):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(photos):
        shutil.copyfile(files.scene / "images" / f"{i:08d}.png", folder / f"IMG_{i}.png")
    assert reconstruct(str(folder), "--out", str(tmp_path / "out")) == 2
    captured = capsys.readouterr()
    text = captured.out + captured.err
    assert "Traceback" not in text
    assert f"structure from motion needs at least 3 images, found {photos}" in text, text
    if photos == 1:
        assert captured.err.count("\n") == 1 and f"{folder}: a folder of photos" in captured.err, captured.err
        assert "IMG_0.png" in captured.err and not (tmp_path / "out").exists()


def test_a_portrait_view_among_landscape_views_is_not_cropped_silently(files, tmp_path, caplog):
    scene = _copy(files.scene, tmp_path / "mixed")
    portrait = make_synthetic_scene(tmp_path / "portrait", seed=2001, kind="heightfield", width=SIZE[1],
                                    height=SIZE[0], num_views=6)
    for name in ("images/00000005.png", "cams/00000005_cam.txt"):
        shutil.copyfile(portrait / name, scene / name)
    assert main(["infer", str(scene), "--out", str(tmp_path / "run"), "--model", MODEL, "--quiet", "--only", "0"]) == 0
    lines = [r.getMessage() for r in caplog.records if "cropped to a central band" in r.getMessage()]
    assert len(lines) == 1 and "1 view of another shape than the scene's 160x128 input is cropped" in lines[0], lines
    assert "view 5 (00000005.png, 128x160): 64 %" in lines[0] and "--resize" in lines[0]
    caplog.clear()
    assert main(["infer", str(scene), "--out", str(tmp_path / "whole"), "--model", MODEL, "--quiet", "--only", "0",
                 "--resize"]) == 0
    assert "cropped" not in caplog.text


def test_adapt_without_the_vgg_weights_says_the_command_that_fetches_them(files, tmp_path, capsys, monkeypatch):
    pytest.importorskip("torch")
    monkeypatch.setattr("m3vsnet.training.vgg.default_vgg16_path", lambda: tmp_path / "cache" / "vgg16.pth")
    out = tmp_path / "model.onnx"
    assert main(["adapt", str(files.scene), "--out", str(out), "--steps", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs ImageNet VGG16 weights" in err and "`m3vsnet fetch-weights vgg16`" in err
    assert not out.exists() and not out.with_suffix(".adapt").exists()
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| `m3vsnet adapt "))
    assert "m3vsnet fetch-weights vgg16" in row


# --- the layouts' object masks -------------------------------------------------------------------------
def _masked_copy(scene: Path, target: Path) -> Path:
    """The scene with masks/ marking the left half of each image as the object."""
    masked = _copy(scene, target)
    (masked / "masks").mkdir()
    for image in sorted((masked / "images").glob("*.png")):
        mask = np.zeros((SIZE[1], SIZE[0]), np.uint8)
        mask[:, : SIZE[0] // 2] = 255
        cv2.imwrite(str(masked / "masks" / image.name), mask)
    return masked


def test_depth_and_fusion_are_kept_inside_the_layouts_masks_unless_no_masks(files, tmp_path, caplog):
    scene = _masked_copy(files.scene, tmp_path / "masked")
    run, whole = tmp_path / "run", tmp_path / "whole"
    assert main(["infer", str(scene), "--out", str(run), "--model", MODEL, "--quiet"]) == 0
    assert "6 of 6 views carry an object mask: depth is kept inside it" in caplog.text
    assert main(["infer", str(scene), "--out", str(whole), "--model", MODEL, "--quiet", "--no-masks"]) == 0
    for view in range(6):
        depth, unmasked = read_pfm(run / "depth" / f"{view:08d}.pfm"), read_pfm(whole / "depth" / f"{view:08d}.pfm")
        half = depth.shape[1] // 2
        assert not depth[:, half:].any() and not read_pfm(run / "confidence" / f"{view:08d}.pfm")[:, half:].any()
        assert np.array_equal(depth[:, : half - 1], unmasked[:, : half - 1])  # inside: the same depth
        assert (unmasked[:, half + 1:] > 0).mean() > 0.9
    assert json.loads((run / "settings.json").read_text())["inference"]["masks"] == "used"
    assert json.loads((whole / "settings.json").read_text())["inference"]["masks"] == "ignored"
    assert "masks" not in json.loads((files.run / "settings.json").read_text())["inference"]  # no masks: no key

    assert main(["fuse", str(run), "--quiet", "--no-preview", "--no-report"]) == 0
    assert main(["fuse", str(whole), "--quiet", "--no-preview", "--no-report"]) == 0
    from m3vsnet.runtime.formats.camfile import read_cam

    points = read_ply(run / "points.ply").points.astype(np.float64)
    cam = read_cam(run / "cams" / "00000000_cam.txt")
    pixels, _ = cam.project(points)
    seen = (pixels[:, 0] >= 0) & (pixels[:, 0] < cam.intrinsic[0, 2] * 2)
    assert seen.mean() > 0.5 and (pixels[seen, 0] < cam.intrinsic[0, 2] + 2).mean() > 0.95  # the left half
    assert len(points) < len(read_ply(whole / "points.ply").points)

    caplog.clear()  # a changed choice recomputes the views on --resume
    assert main(["infer", str(scene), "--out", str(run), "--model", MODEL, "--quiet", "--resume", "--no-masks"]) == 0
    assert "masks used -> ignored" in caplog.text
    assert read_pfm(run / "depth" / "00000000.pfm")[:, -4:].any()


def test_a_mask_of_another_size_than_its_image_is_named(files, tmp_path, capsys):
    scene = _masked_copy(files.scene, tmp_path / "masked")
    cv2.imwrite(str(scene / "masks" / "00000003.png"), np.zeros((10, 10), np.uint8))
    assert main(["infer", str(scene), "--out", str(tmp_path / "run"), "--model", MODEL, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "masks/00000003.png: the mask of view 3 is 10x10, its image 160x128" in err, err


def test_a_changed_mask_recomputes_its_view_on_resume(files, tmp_path, caplog):
    scene = _masked_copy(files.scene, tmp_path / "masked")
    run = tmp_path / "run"
    assert main(["infer", str(scene), "--out", str(run), "--model", MODEL, "--quiet"]) == 0
    cv2.imwrite(str(scene / "masks" / "00000002.png"), np.full((SIZE[1], SIZE[0]), 255, np.uint8))
    caplog.clear()
    assert main(["infer", str(scene), "--out", str(run), "--model", MODEL, "--quiet", "--resume"]) == 0
    assert "1 view computed again: view 2 (input changed: masks/00000002.png)" in caplog.text, caplog.text
    assert read_pfm(run / "depth" / "00000002.pfm")[:, -4:].any()
