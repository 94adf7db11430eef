"""``m3vsnet reconstruct``: batches, bad scenes, resume, shards, image folders through SfM, the demo.

Runs the bundled model (the D=48 export, small images) so that every stage is the real one.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.cli import main
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.synthetic import make_synthetic_scene

SIZE = (160, 128)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return make_synthetic_scene(tmp_path_factory.mktemp("scenes") / "good", seed=2001, kind="heightfield",
                                width=SIZE[0], height=SIZE[1], num_views=6)


def reconstruct(*args: str) -> int:
    return main(["reconstruct", "--model", str(DEMO_MODEL_PATH), "--quiet", "--photometric", "0.3", *args])


def test_a_bad_scene_is_reported_by_name_and_the_batch_finishes(scene_dir, tmp_path, capsys):
    batch = tmp_path / "batch"
    shutil.copytree(scene_dir, batch / "a_good")
    shutil.copytree(scene_dir, batch / "b_corrupt_image")
    (batch / "b_corrupt_image" / "images" / "00000002.png").write_bytes(b"\x89PNG not really")
    shutil.copytree(scene_dir, batch / "c_missing_cam")
    (batch / "c_missing_cam" / "cams" / "00000003_cam.txt").unlink()

    status = reconstruct(str(batch), "--out", str(tmp_path / "out"))
    captured = capsys.readouterr()
    assert status == 2  # bad input: the README's exit status
    table = captured.out  # the summary table names each failure's file and fault
    assert "00000002.png: image file is unreadable or corrupt" in table
    assert "00000003_cam.txt: cam file is missing" in table
    assert "2 of 3 scenes failed" in captured.err
    report = json.loads((tmp_path / "out" / "a_good" / "report.json").read_text())
    assert report["complete"] and report["views"] == 6 and report["points"] > 0
    assert len(read_ply(tmp_path / "out" / "a_good" / "points.ply")) == report["points"]
    # The good scene's report (its cloud, the depth and confidence previews of its 6 views), and the
    # batch's index linking to it and naming the failures.
    page = (tmp_path / "out" / "a_good" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 1 + 2 * 6 and f'"count":{report["points"]}' in page
    index = (tmp_path / "out" / "index.html").read_text()
    assert 'href="a_good/report.html"' in index and "cam file is missing" in index
    assert not (tmp_path / "out" / "b_corrupt_image" / "points.ply").exists()


def test_an_interrupted_run_resumes_without_redoing_complete_work(scene_dir, tmp_path):
    out = tmp_path / "out"
    assert reconstruct(str(scene_dir), "--out", str(out)) == 0
    run = out / scene_dir.name
    first_points = read_ply(run / "points.ply").points
    stamps = {p: p.stat().st_mtime_ns for p in (run / "depth").glob("*.pfm")}

    # As if killed while view 4 was being written: its depth map and the fused outputs are missing.
    (run / "depth" / "00000004.pfm").unlink()
    (run / "points.ply").unlink()
    (run / "report.json").unlink()
    assert reconstruct(str(scene_dir), "--out", str(out), "--resume") == 0

    report = json.loads((run / "report.json").read_text())
    assert report["inference"]["views_done"] == [4]
    assert len(report["inference"]["views_skipped"]) == 5
    for path, stamp in stamps.items():
        if path.name != "00000004.pfm":
            assert path.stat().st_mtime_ns == stamp, f"{path.name} was recomputed"
    np.testing.assert_allclose(np.sort(read_ply(run / "points.ply").points, axis=0), np.sort(first_points, axis=0),
                               rtol=1e-5)

    # A complete scene is skipped whole.
    stamp = (run / "points.ply").stat().st_mtime_ns
    assert reconstruct(str(scene_dir), "--out", str(out), "--resume") == 0
    assert (run / "points.ply").stat().st_mtime_ns == stamp


def test_shards_split_a_batch(scene_dir, tmp_path):
    batch = tmp_path / "batch"
    for name in ("s0", "s1", "s2"):
        shutil.copytree(scene_dir, batch / name)
    assert reconstruct(str(batch), "--out", str(tmp_path / "out"), "--shard", "1/2") == 0
    done = sorted(p.name for p in (tmp_path / "out").iterdir() if (p / "report.json").is_file())
    assert done == ["s1"]


def test_bad_shard_is_a_clean_error(scene_dir, capsys):
    assert reconstruct(str(scene_dir), "--shard", "2/2") == 2
    assert "0 <= I < N" in capsys.readouterr().err


def test_the_demo_reconstructs_and_prints_its_accuracy(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("M3VSNET_CACHE", str(tmp_path / "cache"))
    assert main(["reconstruct", "--quiet", "--out", str(tmp_path / "demo"), "--photometric", "0.3",
                 "--mesh", "--mesh-depth", "7"]) == 0
    out = capsys.readouterr().out
    assert "accuracy" in out and "completeness" in out
    report = json.loads((tmp_path / "demo" / "demo" / "report.json").read_text())
    cloud = report["metrics"]["cloud"]
    assert report["points"] > 0 and np.isfinite(cloud["accuracy"]) and np.isfinite(cloud["completeness"])
    # The model's depth maps are far closer to the truth than the middle of the depth range.
    assert report["metrics"]["depth"]["mean_abs_error"] < 40.0
    assert (tmp_path / "demo" / "demo" / "preview" / "points.png").is_file()
    # --mesh: the surface, scored like the cloud, in the report.
    mesh = report["metrics"]["mesh"]
    assert (tmp_path / "demo" / "demo" / "mesh.ply").is_file() and report["mesh"]["triangles"] > 1000
    assert mesh["accuracy"] < 3 * cloud["accuracy"] and mesh["completeness"] < 3 * cloud["completeness"]
    assert "mesh:" in out and '"mesh":{"count":' in (tmp_path / "demo" / "demo" / "report.html").read_text()


@pytest.mark.slow
def test_a_plain_image_folder_goes_through_sfm_to_a_point_cloud(tmp_path):
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.sources.sfm import similarity_align

    scene = make_synthetic_scene(tmp_path / "truth", seed=2002, kind="relief", width=320, height=256, num_views=10)
    photos = tmp_path / "photos"
    shutil.copytree(scene / "images", photos)  # cameras withheld
    assert reconstruct(str(photos), "--out", str(tmp_path / "out")) == 0
    run = tmp_path / "out" / "photos"
    names = (run / "scene" / "image_names.txt").read_text().split()
    # image_names.txt maps the converted view ids to the photos' names (id name pairs).
    mapping = dict(zip(names[0::2], names[1::2]))
    sfm_centres, true_centres = [], []
    for view_id, name in mapping.items():
        sfm_centres.append(read_cam(run / "scene" / "cams" / f"{int(view_id):08d}_cam.txt").center)
        true_centres.append(read_cam(scene / "cams" / f"{Path(name).stem}_cam.txt").center)
    scale, rotation, translation = similarity_align(np.array(sfm_centres), np.array(true_centres))
    fused = read_ply(run / "points.ply").points
    assert len(fused) > 1000
    aligned = scale * fused @ rotation.T + translation
    truth = read_ply(scene / "gt" / "points.ply").points
    from scipy.spatial import cKDTree

    tree = cKDTree(truth)
    by_cameras = np.median(tree.query(aligned)[0])
    for _ in range(10):  # refine the similarity on the shape itself (ICP with Umeyama steps)
        nearest = truth[tree.query(aligned)[1]]
        step = similarity_align(aligned, nearest)
        aligned = step[0] * aligned @ step[1].T + step[2]
    by_shape = np.median(tree.query(aligned)[0])
    print(f"median distance to the true surface: {by_cameras:.2f} mm aligned by cameras, {by_shape:.2f} by shape")
    # Scale-free reconstruction at a viewing distance of ~650 mm: aligned by the SfM cameras alone it
    # is within ~2 % of the distance (SfM's single shared camera cannot model the views' slightly
    # different intrinsics); aligned on the shape, it matches the true surface to a few millimetres.
    assert by_cameras < 20.0
    assert by_shape < 4.0
