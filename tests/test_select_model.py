"""Model selection (bench/select_model.py): the mask scores on known geometry, the shipping rule, and the
command end to end on a small synthetic scene standing in for the BK building (its exact object masks)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.synthetic import make_synthetic_scene

REPO = Path(__file__).resolve().parents[1]
DEMO_MODEL = REPO / "runtime" / "models" / "m3vsnet_d48.onnx"


def load_select_model():
    spec = importlib.util.spec_from_file_location("select_model", REPO / "bench" / "select_model.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


select_model = load_select_model()


def test_mask_scores_count_the_points_inside_the_dilated_masks_and_the_mask_they_cover():
    # one camera looking down +z from the origin, f = 100 px, a 100 x 80 image; the mask: its left half
    cam = Camera(extrinsic=np.eye(4), intrinsic=np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]),
                 depth_min=1.0, depth_interval=1.0)
    mask = np.zeros((80, 100), bool)
    mask[:, :50] = True
    v, u = np.mgrid[0:80:2, 0:100:2]
    pixels = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1)
    points = cam.unproject(pixels, np.full(len(pixels), 3.0))
    behind = np.array([[0.0, 0.0, -3.0]])                     # projects nowhere: not counted
    scores = select_model.mask_scores(np.concatenate([points, behind]), {0: cam}, {0: mask}, dilation=0)
    assert scores["projections"] == len(points)
    assert scores["points_inside_mask_percent"] == pytest.approx(50.0)
    assert scores["mask_coverage_percent"] == pytest.approx(100.0)
    # dilated by 10 px, the mask takes 10 more columns of points (5 of the 50 point columns)
    dilated = select_model.mask_scores(points, {0: cam}, {0: mask}, dilation=10)
    assert dilated["points_inside_mask_percent"] == pytest.approx(60.0)
    # points on the left quarter only: all inside, half the mask covered
    left = points[pixels[:, 0] < 25]
    quarter = select_model.mask_scores(left, {0: cam}, {0: mask}, dilation=0)
    assert quarter["points_inside_mask_percent"] == pytest.approx(100.0)
    assert quarter["mask_coverage_percent"] == pytest.approx(54.0, abs=1.0)   # 25 columns + the 2 px closing


def result(dtu: tuple[float, float, float], bk: float | None = None, overall: float = 2.0) -> dict:
    block = {"dtu": {"within_percent": dict(zip("248", dtu))}, "synthetic": {"cloud_overall": overall}}
    if bk is not None:
        block["bk"] = {"points_inside_mask_percent": bk}
    return block


def test_the_rule_ships_the_best_candidate_level_with_the_plane_sweep_and_inside_the_masks():
    results = {select_model.BASELINE: result((21.2, 33.6, 45.0)),
               "bundled": result((16.9, 29.4, 43.6), bk=90.0),
               "sharp": result((20.0, 45.0, 60.0), bk=95.0),          # below the sweep within 2 mm
               "spilling": result((25.0, 44.0, 60.0), bk=85.0),       # over the background
               "good": result((23.0, 39.0, 55.0), bk=89.0),
               "good, cleaner cloud": result((23.0, 39.1, 55.0), bk=91.0, overall=1.5)}
    chosen, reasons = select_model.choose(results, "bundled")
    assert chosen == "good, cleaner cloud"          # no block counts: a tie within 0.2 points, the lower overall
    assert any("sharp" in r and "plane sweep" in r for r in reasons)
    assert any("spilling" in r and "masks" in r for r in reasons)
    del results["good"], results["good, cleaner cloud"]
    assert select_model.choose(results, "bundled")[0] == "bundled"


def blocks(within_4: list[int], valid: int = 1000) -> dict:
    return {"block": 16, "valid": [valid] * len(within_4), "within": {"2": within_4, "4": within_4, "8": within_4}}


def test_a_gap_within_the_standard_error_of_the_dtu_blocks_is_a_tie_and_a_consistent_one_is_not():
    results = {select_model.BASELINE: result((21.2, 33.6, 45.0)),
               "leader": result((30.0, 50.0, 60.0), overall=2.0),
               "close, cleaner cloud": result((30.0, 49.6, 60.0), overall=1.5)}
    results["leader"]["dtu"]["blocks"] = blocks([500] * 10)
    # 0.4 points below, the gap spread unevenly over the blocks (one scene's noise): a tie, the cleaner cloud ships
    results["close, cleaner cloud"]["dtu"]["blocks"] = blocks([296, 696] * 5)
    error = select_model.paired_standard_error(results["leader"]["dtu"], results["close, cleaner cloud"]["dtu"])
    assert error > 1.0
    chosen, reasons = select_model.choose(results, "leader")
    assert chosen == "close, cleaner cloud"
    assert any("tied" in reason for reason in reasons)
    # the same 0.4 points, lost in every block alike: a real difference (no spread), the leader ships
    results["close, cleaner cloud"]["dtu"]["blocks"] = blocks([496] * 10)
    assert select_model.paired_standard_error(results["leader"]["dtu"],
                                              results["close, cleaner cloud"]["dtu"]) == pytest.approx(0.0)
    assert select_model.choose(results, "leader")[0] == "leader"


def test_dtu_block_counts_count_each_block_of_each_view(tmp_path):
    from m3vsnet.runtime.formats.pfm import write_pfm

    truth = np.full((32, 48), 500.0, np.float32)              # 2 x 3 blocks of 16 x 16 depth pixels
    truth[:16, :16] = 0.0                                     # block 0 has no ground truth
    depth = truth + 1.0
    depth[:16, 16:32] += 5.0                                  # block 1: 6 mm off (within 8 only)
    depth[16:, 32:] = 0.0                                     # block 5: no depth (a miss)
    write_pfm(tmp_path / "truth.pfm", truth)
    (tmp_path / "run" / "depth").mkdir(parents=True)
    write_pfm(tmp_path / "run" / "depth" / "00000000.pfm", depth)
    counts = select_model.dtu_block_counts(tmp_path / "run", {0: tmp_path / "truth.pfm"})
    assert counts["valid"] == [0, 256, 256, 256, 256, 256]
    assert counts["within"]["2"] == [0, 0, 256, 256, 256, 0]
    assert counts["within"]["8"] == [0, 256, 256, 256, 256, 0]
    # a view whose depth map is missing counts as misses, its ground truth still counted
    both = select_model.dtu_block_counts(tmp_path / "run", {0: tmp_path / "truth.pfm", 1: tmp_path / "truth.pfm"})
    assert both["valid"] == counts["valid"] * 2 and both["within"]["8"][6:] == [0] * 6
    assert np.isnan(select_model.paired_standard_error({"within_percent": {}}, {"blocks": counts}))


def test_the_command_scores_every_method_and_writes_its_table(tmp_path):
    scene = make_synthetic_scene(tmp_path / "object", seed=2, width=160, height=128, num_views=5)
    out = tmp_path / "select"
    argv = [str(DEMO_MODEL), "--out", str(out), "--depth-num", "48", "--seeds", "--dtu", str(tmp_path / "no-dtu"),
            "--bk", str(scene), "--bk-masks", str(scene / "gt" / "masks"), "--bk-max-side", "160", "--threads", "1"]
    code = select_model.main(argv)
    assert code == 0
    report = json.loads((out / "select_model.json").read_text())
    assert set(report["results"]) == {select_model.BASELINE, "bundled", "m3vsnet_d48"}
    for name, scores in report["results"].items():
        bk = scores["bk"]
        assert bk["points"] > 1000 and bk["projections"] > bk["points"]
        # the object scene's masks hold most of each image; a fused cloud of its surfaces lies inside them
        assert 80 <= bk["points_inside_mask_percent"] <= 100, name
        assert 0 < bk["mask_coverage_percent"] <= 100
    assert report["chosen"] == "bundled"                         # no DTU scores: nothing passes, the reference stays
    table = (out / "select_model.md").read_text()
    assert table.count("\n| ") == 3 and "m3vsnet_d48" in table      # a row per method below the header

    # --resume: the depth maps are reused (not written again), the scores the same
    depth_maps = sorted((out / "runs").glob("*/bk_building/depth/*.pfm"))
    assert depth_maps
    written = {path: path.stat().st_mtime_ns for path in depth_maps}
    assert select_model.main(argv + ["--resume"]) == 0
    assert {path: path.stat().st_mtime_ns for path in depth_maps} == written
    again = json.loads((out / "select_model.json").read_text())
    assert again["results"]["m3vsnet_d48"]["bk"] == report["results"]["m3vsnet_d48"]["bk"]


def test_the_bk_check_sees_a_cloud_spill_past_masks_the_scene_itself_carries(tmp_path):
    # the scene's own masks/ (left halves) are also the judge: were depth cut to them, every point would lie
    # inside and the check could not fail; the selection ignores them, so the right halves' points count
    scene = make_synthetic_scene(tmp_path / "object", seed=2, width=160, height=128, num_views=5)
    (scene / "masks").mkdir()
    for image in sorted((scene / "images").glob("*.png")):
        mask = np.zeros((128, 160), np.uint8)
        mask[:, :80] = 255
        cv2.imwrite(str(scene / "masks" / image.name), mask)
    out = tmp_path / "select"
    assert select_model.main([str(DEMO_MODEL), "--out", str(out), "--depth-num", "48", "--seeds", "--no-bundled",
                              "--dtu", str(tmp_path / "no-dtu"), "--bk", str(scene), "--bk-masks", str(scene / "masks"),
                              "--bk-max-side", "160", "--mask-dilation", "0", "--threads", "1"]) == 0
    for name, scores in json.loads((out / "select_model.json").read_text())["results"].items():
        assert 20 < scores["bk"]["points_inside_mask_percent"] < 90, name
