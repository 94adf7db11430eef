"""Self-training on pseudo-labels: the label maker (``m3vsnet pseudo-label``, torch-free) on scenes with exact
depth; the loss term and training with labels (torch) are in tests/test_pseudo_label_training.py.

The scenes are the project's synthetic ones (``m3vsnet synth``): exact depth at the depth maps'
cameras, so "exact depth in, exact labels out" can be checked pixel by pixel.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.cli import main
from m3vsnet.fusion.consistency import filter_depth_map
from m3vsnet.pseudo_labels import LabelOptions, labels_from_run
from m3vsnet.runtime.formats.camfile import read_cam, write_cam
from m3vsnet.runtime.formats.pairfile import read_pairs, select_sources, write_pairs
from m3vsnet.runtime.formats.pfm import read_pfm, write_pfm
from m3vsnet.runtime.geometry.cameras import depth_map_camera
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.runs.fingerprint import file_sha256
from m3vsnet.runtime.synthetic import make_synthetic_scene

REPO = Path(__file__).resolve().parents[1]
DEMO_MODEL = REPO / "runtime" / "models" / "m3vsnet_d48.onnx"
NOISE_VIEW = 2
#: Relative depth within which the independent visibility check calls a nearest-pixel lookup "the same surface".
TOLERANCE = 0.02


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A relief scene (seed 1: few occlusions), 6 views of 192x160, exact depth at the 48x40 depth grid."""
    return make_synthetic_scene(tmp_path_factory.mktemp("labels") / "relief", seed=1, width=192, height=160,
                                num_views=6)


def exact_run(scene: Path, out: Path, noise_view: int | None = None) -> Path:
    """An inference run folder of the scene's exact depth (depth/, cams/, pair.txt), one view replaced by noise
    (every pixel too far by a random 3-20 %: a noise value near the truth would rightly be consistent)."""
    loaded = load_scene(scene)
    rng = np.random.default_rng(0)
    for view_id, view in loaded.views.items():
        depth = read_pfm(scene / "gt" / "depth_4" / f"{view_id:08d}.pfm")
        if view_id == noise_view:  # every depth too far by a random 3 to 20 %
            depth = (depth * (1 + rng.uniform(0.03, 0.2, depth.shape))).astype(np.float32)
        write_pfm(out / "depth" / f"{view_id:08d}.pfm", depth)
        write_cam(out / "cams" / f"{view_id:08d}_cam.txt", depth_map_camera(view.cam))
    write_pairs(out / "pair.txt", loaded.pairs)
    return out


def visible_count(scene: Path, ref: int, sources: list[int]) -> np.ndarray:
    """Independently of fusion: per reference pixel with ground truth, how many sources see its 3-D point
    (projects inside the source's depth grid and the source's exact depth there, nearest pixel, agrees within
    :data:`TOLERANCE`)."""
    loaded = load_scene(scene)
    ref_cam = depth_map_camera(loaded.views[ref].cam)
    ref_depth = read_pfm(scene / "gt" / "depth_4" / f"{ref:08d}.pfm")
    height, width = ref_depth.shape
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    points = ref_cam.unproject(np.stack([u, v], -1).reshape(-1, 2), ref_depth.reshape(-1))
    count = np.zeros(height * width, int)
    for src in sources:
        cam = depth_map_camera(loaded.views[src].cam)
        depth = read_pfm(scene / "gt" / "depth_4" / f"{src:08d}.pfm")
        pixel, z = cam.project(points)
        col, row = np.round(pixel[:, 0]).astype(int), np.round(pixel[:, 1]).astype(int)
        inside = (z > 0) & (col >= 0) & (col < depth.shape[1]) & (row >= 0) & (row < depth.shape[0])
        seen = np.zeros_like(inside)
        seen[inside] = np.abs(depth[row[inside], col[inside]] - z[inside]) < TOLERANCE * z[inside]
        count += seen
    return count.reshape(height, width) * (ref_depth > 0)


def test_exact_depth_in_exact_labels_out_and_a_view_of_noise_gets_none(scene, tmp_path):
    run = exact_run(scene, tmp_path / "run", noise_view=NOISE_VIEW)
    options = LabelOptions(geo_views=3, num_sources=5, geo_depth=0.005, label="reference")
    labels = labels_from_run(run, tmp_path / "labels", options)
    pairs = read_pairs(run / "pair.txt")
    assert sorted(labels) == list(range(6))

    depth, weight, _ = labels[NOISE_VIEW]
    assert not (depth > 0).any() and not (weight > 0).any()       # noise agrees with nothing

    for view_id in sorted(set(labels) - {NOISE_VIEW}):
        depth, weight, camera = labels[view_id]
        gt = read_pfm(scene / "gt" / "depth_4" / f"{view_id:08d}.pfm")
        kept = depth > 0
        assert kept.mean() > 0.5
        # exact depth in: every label is the exact depth, with a weight that counts agreeing sources
        assert (gt[kept] > 0).all()
        np.testing.assert_allclose(depth[kept], gt[kept], rtol=2e-5)
        sources = select_sources(pairs, view_id, 5)
        assert NOISE_VIEW in sources or len(sources) == 5
        assert set(np.unique(weight[kept] * len(sources)).round(3)) <= {3.0, 4.0, 5.0}
        assert not (weight[~kept] > 0).any()
        if NOISE_VIEW in sources:       # the noise view never counts: at most 4 of 5 agree
            assert weight.max() <= 4 / 5 + 1e-6
        # the kept pixels are exactly fusion's consistent ones (the same check, reused) ...
        filtered = filter_depth_map(read_pfm(run / "depth" / f"{view_id:08d}.pfm"), camera,
                                    [(read_pfm(run / "depth" / f"{s:08d}.pfm"),
                                      read_cam(run / "cams" / f"{s:08d}_cam.txt")) for s in sources],
                                    geo_pixel=1.0, geo_depth=0.005, geo_views=3)
        assert np.array_equal(filtered.mask, kept)
        # ... and, checked independently (nearest-pixel visibility of the exact surface), pixels seen by at
        # least 3 of the real sources: no label anywhere else; all of them labelled but for a few at the
        # images' borders, where the bilinear sampling of the source depth runs off the map
        expected = visible_count(scene, view_id, [s for s in sources if s != NOISE_VIEW]) >= 3
        assert not (kept & ~expected).any()
        assert (expected & ~kept).mean() < 0.05


def noisy_run(scene: Path, out: Path, noise: float) -> Path:
    """An inference run folder of the scene's exact depth times ``1 + N(0, noise)``, independently per view
    and pixel (the errors a model makes in one view and not in its neighbours)."""
    loaded = load_scene(scene)
    rng = np.random.default_rng(1)
    for view_id, view in loaded.views.items():
        depth = read_pfm(scene / "gt" / "depth_4" / f"{view_id:08d}.pfm")
        depth = np.where(depth > 0, depth * (1 + rng.normal(0, noise, depth.shape)), 0).astype(np.float32)
        write_pfm(out / "depth" / f"{view_id:08d}.pfm", depth)
        write_cam(out / "cams" / f"{view_id:08d}_cam.txt", depth_map_camera(view.cam))
    write_pairs(out / "pair.txt", loaded.pairs)
    return out


def test_fused_labels_average_down_the_errors_each_view_makes_alone(scene, tmp_path):
    run = noisy_run(scene, tmp_path / "run", noise=0.001)
    common = dict(geo_views=3, num_sources=5, geo_depth=0.005)
    fused = labels_from_run(run, tmp_path / "labels", LabelOptions(**common))
    own = labels_from_run(run, tmp_path / "labels", LabelOptions(**common, label="reference"))
    errors = {"fused": [], "reference": []}
    for view_id in sorted(fused):
        gt = read_pfm(scene / "gt" / "depth_4" / f"{view_id:08d}.pfm")
        kept = fused[view_id][0] > 0
        assert np.array_equal(kept, own[view_id][0] > 0)         # the same pixels, only the value differs
        assert np.array_equal(fused[view_id][1], own[view_id][1])
        for name, labels in (("fused", fused), ("reference", own)):
            errors[name].append(np.abs(labels[view_id][0][kept] / gt[kept] - 1))
    fused_error, own_error = (float(np.median(np.concatenate(errors[k]))) for k in ("fused", "reference"))
    # 3-6 views averaged: the median error falls by more than a third against the view's own depth
    assert fused_error < 0.67 * own_error, (fused_error, own_error)


def test_labels_weigh_the_confidence_where_there_is_one(scene, tmp_path):
    run = exact_run(scene, tmp_path / "run")
    confidence = {}
    for view_id in range(6):
        depth = read_pfm(run / "depth" / f"{view_id:08d}.pfm")
        confidence[view_id] = np.linspace(0.2, 1.0, depth.size, dtype=np.float32).reshape(depth.shape)
        write_pfm(run / "confidence" / f"{view_id:08d}.pfm", confidence[view_id])
    common = dict(geo_views=3, num_sources=5, geo_depth=0.005)
    weighted = labels_from_run(run, tmp_path / "labels", LabelOptions(**common))
    plain = labels_from_run(run, tmp_path / "labels", LabelOptions(**common, confidence_weight=False))
    for view_id in range(6):
        kept = weighted[view_id][0] > 0
        np.testing.assert_allclose(weighted[view_id][1][kept], plain[view_id][1][kept] * confidence[view_id][kept],
                                   rtol=1e-6)


def test_pseudo_label_command_writes_labels_summary_and_record_and_resumes(scene, tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    (data / "relief").symlink_to(scene)
    out = tmp_path / "labels"
    args = ["pseudo-label", str(data), "--model", str(DEMO_MODEL), "--out", str(out), "--geo-views", "2",
            "--num-sources", "5", "--no-progress", "--threads", "1"]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    record = json.loads((out / "pseudo_labels.json").read_text())
    assert record["model_sha256"] == file_sha256(DEMO_MODEL) == summary["model_sha256"]
    views = summary["scenes"]["relief"]["views"]
    assert sorted(views, key=int) == [str(v) for v in range(6)]
    for view_id, row in views.items():
        depth = read_pfm(out / "relief" / "depth" / f"{int(view_id):08d}.pfm")
        weight = read_pfm(out / "relief" / "weight" / f"{int(view_id):08d}.pfm")
        cam = read_cam(out / "relief" / "cams" / f"{int(view_id):08d}_cam.txt")
        assert depth.shape == weight.shape == (40, 48) and row["pixels"] == depth.size
        assert row["kept"] == int((depth > 0).sum()) and ((weight > 0) == (depth > 0)).all()
        assert not cam.problems((48, 40))
    assert 0 < summary["fraction"] < 1

    stamp = (out / "relief" / "depth" / "00000000.pfm").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 2                                    # never silently over earlier labels
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--resume" in err and str(out) in err
    assert main(args + ["--resume"]) == 0                     # complete: nothing redone
    assert (out / "relief" / "depth" / "00000000.pfm").stat().st_mtime_ns == stamp
    assert json.loads((out / "summary.json").read_text())["scenes"] == summary["scenes"]
    assert main(args[:-2] + ["--geo-views", "3", "--resume"]) == 2   # other settings: refused


@pytest.mark.parametrize("args,message", [
    (["--geo-views", "0"], "--geo-views"),
    (["--geo-views", "6", "--num-sources", "5"], "cannot exceed"),
    (["--photometric", "1"], "--photometric"),
])
def test_bad_options_fail_in_one_line(scene, tmp_path, capsys, args, message):
    assert main(["pseudo-label", str(scene), "--model", str(DEMO_MODEL), "--out", str(tmp_path / "l")] + args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_bad_data_fails_in_one_line_naming_the_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["pseudo-label", str(tmp_path / "empty"), "--model", str(DEMO_MODEL), "--out",
                 str(tmp_path / "l")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(tmp_path / "empty") in err
