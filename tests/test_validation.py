"""Every validation case of a scene: one clear line naming the file, a non-zero exit, no traceback."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.cli import main as cli_main
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import format_cam, parse_cam, write_cam
from m3vsnet.runtime.formats.images import write_image
from m3vsnet.runtime.formats.pairfile import parse_pairs, select_sources, write_pairs
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.layouts.mvsnet import load_scene

WIDTH, HEIGHT = 64, 48
NUM_VIEWS = 4


def make_camera(i: int, width: int = WIDTH, height: int = HEIGHT) -> Camera:
    angle = np.radians(8.0 * i)
    rot = np.array([[np.cos(angle), 0, -np.sin(angle)], [0, 1, 0], [np.sin(angle), 0, np.cos(angle)]])
    ext = np.eye(4)
    ext[:3, :3] = rot
    ext[:3, 3] = [10.0 * i, 0.0, 5.0]
    k = np.array([[1.2 * width, 0, width / 2 - 0.5], [0, 1.2 * width, height / 2 - 0.5], [0, 0, 1]])
    return Camera(ext, k, 425.0, 2.5, 192, 902.5)


def make_scene(root: Path, sizes: dict[int, tuple[int, int]] | None = None) -> Path:
    """A small valid MVSNet-layout scene of ``NUM_VIEWS`` views."""
    rng = np.random.default_rng(0)
    for i in range(NUM_VIEWS):
        width, height = (sizes or {}).get(i, (WIDTH, HEIGHT))
        write_image(root / "images" / f"{i:08d}.png", rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        write_cam(root / "cams" / f"{i:08d}_cam.txt", make_camera(i, width, height))
    write_pairs(root / "pair.txt", {i: [(j, 10.0 - abs(i - j)) for j in range(NUM_VIEWS) if j != i]
                                    for i in range(NUM_VIEWS)})
    return root


def edit_cam(path: Path, row: int, col: int, value: str) -> None:
    """Replace one number of a cam file (rows 0-3 extrinsic, 4-6 intrinsic, 7 the depth line)."""
    lines = path.read_text().splitlines()
    number_lines = [i for i, ln in enumerate(lines) if ln.strip() and ln[0] in "-0123456789"]
    parts = lines[number_lines[row]].split()
    parts[col] = value
    lines[number_lines[row]] = " ".join(parts)
    path.write_text("\n".join(lines) + "\n")


def cam_path(root: Path, i: int) -> Path:
    return root / "cams" / f"{i:08d}_cam.txt"


def break_missing_image(root):
    (root / "images" / "00000002.png").unlink()
    return root / "images", "no image 00000002"


def break_unreadable_image(root):
    (root / "images" / "00000001.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    return root / "images" / "00000001.png", "unreadable or corrupt"


def break_missing_cam(root):
    cam_path(root, 3).unlink()
    return cam_path(root, 3), "cam file is missing"


def break_unreadable_cam(root):
    cam_path(root, 1).write_bytes(b"extrinsic\n\xff\xfe\x00 binary junk")
    return cam_path(root, 1), "cam file is unreadable"


def break_malformed_number(root):
    edit_cam(cam_path(root, 2), 1, 2, "0.0x5")
    return cam_path(root, 2), "extrinsic row 1: not a number"


def break_non_finite(root):
    edit_cam(cam_path(root, 2), 5, 1, "nan")
    return cam_path(root, 2), "intrinsic row 1: non-finite number"


def break_rotation(root):
    edit_cam(cam_path(root, 2), 0, 0, "1.5")
    return cam_path(root, 2), "rotation is not orthonormal"


def break_focal(root):
    edit_cam(cam_path(root, 0), 4, 0, "-76.8")
    return cam_path(root, 0), "focal length is not positive"


def break_depth_range(root):
    edit_cam(cam_path(root, 3), 7, 3, "400")
    return cam_path(root, 3), "DEPTH_MIN 425 >= DEPTH_MAX 400"


def break_pair_entry(root):
    write_pairs(root / "pair.txt", {0: [(1, 2.0)], 1: [(0, 2.0)], 2: [(7, 3.0), (3, 1.0)], 3: [(2, 1.0)]})
    return root / "pair.txt", "names views that do not exist: [7]"


def break_principal_point(root):
    edit_cam(cam_path(root, 1), 4, 2, "500")
    return cam_path(root, 1), "principal point (500.0, 23.5) is far outside the 64x48 image"


def break_truncated_cam(root):
    cam_path(root, 2).write_text("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n")
    return cam_path(root, 2), "truncated"


def break_missing_pair(root):
    (root / "pair.txt").unlink()
    return root / "pair.txt", "pair file is missing"


CASES = [break_missing_image, break_unreadable_image, break_missing_cam, break_unreadable_cam,
         break_malformed_number, break_non_finite, break_rotation, break_focal, break_depth_range,
         break_pair_entry, break_principal_point, break_truncated_cam, break_missing_pair]


def test_valid_scene_loads(tmp_path):
    scene = load_scene(make_scene(tmp_path))
    assert scene.view_ids == list(range(NUM_VIEWS)) and not scene.problems
    assert scene.sources(0, 2) == [1, 2]


@pytest.mark.parametrize("breaker", CASES, ids=[c.__name__[6:] for c in CASES])
def test_each_fault_is_one_line_naming_the_file(tmp_path, capsys, breaker):
    root = make_scene(tmp_path / "scene")
    bad_path, message = breaker(root)
    with pytest.raises(InputError) as err:
        load_scene(root, strict=True)
    assert err.value.path == str(bad_path)
    assert message in err.value.message
    assert "\n" not in str(err.value)
    scene = load_scene(root, strict=False)  # collects it, keeps the rest
    assert [p.path for p in scene.problems] == [str(bad_path)]
    assert len(scene.views) >= NUM_VIEWS - 1
    assert cli_main(["info", str(root)]) == 2
    captured = capsys.readouterr()
    problem_lines = [ln for ln in captured.err.splitlines() if "problem:" in ln]
    assert problem_lines == [f"m3vsnet info: problem: {bad_path}: {err.value.message}"]
    assert "Traceback" not in captured.err + captured.out


def test_all_problems_are_listed_together(tmp_path, capsys):
    root = make_scene(tmp_path / "scene")
    faults = [break_rotation(root), break_unreadable_image(root), break_pair_entry(root)]
    assert len(load_scene(root, strict=False).problems) == 3
    assert cli_main(["info", str(root)]) == 2
    err = capsys.readouterr().err
    for path, message in faults:
        assert any(str(path) in ln and message in ln for ln in err.splitlines())


def test_not_a_scene_exits_2_without_traceback(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    assert cli_main(["info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(tmp_path) in err and "Traceback" not in err
    assert cli_main(["info", str(tmp_path / "nowhere")]) == 2


def test_images_of_different_sizes_are_valid(tmp_path):
    root = make_scene(tmp_path, sizes={1: (96, 72), 3: (40, 30)})
    scene = load_scene(root)
    assert not scene.problems
    assert {v: scene.views[v].size for v in scene.view_ids} == {0: (64, 48), 1: (96, 72), 2: (64, 48), 3: (40, 30)}
    assert scene.views[1].cam.intrinsic[0, 2] == pytest.approx(47.5)  # each camera refers to its own image


def test_pair_line_with_many_sources_and_the_reference_itself(tmp_path):
    entries = [(0, 99.0)] + [(j, 50.0 - j) for j in range(1, 15)]
    text = "2\n0\n" + f"{len(entries)} " + " ".join(f"{s} {c}" for s, c in entries) + "\n1\n2 0 5.0 1 4.0\n"
    pairs = parse_pairs(text)
    assert len(pairs[0]) == 15
    assert select_sources(pairs, 0, 10) == list(range(1, 11))  # ref skipped, best ten in order
    assert select_sources(pairs, 0) == list(range(1, 15))
    assert select_sources(pairs, 1, 10) == [0]
    assert select_sources(pairs, 0, 3, available={0, 2, 5, 9, 11}) == [2, 5, 9]
    root = make_scene(tmp_path / "scene")
    write_pairs(root / "pair.txt", {0: [(0, 9.0), (3, 8.0), (1, 7.0), (2, 1.0)], 1: [(2, 1.0)]})
    scene = load_scene(root)
    assert not scene.problems and scene.sources(0, 2) == [3, 1]


def test_pair_wrong_first_line_warns_and_trusts_entries(caplog):
    with caplog.at_level(logging.WARNING, logger="m3vsnet"):
        pairs = parse_pairs("49\n0\n1 1 3.0\n1\n1 0 3.0\n", "pair.txt")
    assert pairs == {0: [(1, 3.0)], 1: [(0, 3.0)]}
    assert any("first line says 49 views but 2 are listed" in r.getMessage() for r in caplog.records)


def cam_text(depth_line: str) -> str:
    text = format_cam(make_camera(1))
    return "\n".join(text.splitlines()[:-1] + [depth_line]) + "\n"


@pytest.mark.parametrize("line,expected", [
    ("425 2.5", (425.0, 2.5, None, None)),
    ("425 2.5 192", (425.0, 2.5, 192, None)),
    ("425 2.5 192 902.5", (425.0, 2.5, 192, 902.5)),
])
def test_depth_line_with_two_three_four_numbers(line, expected):
    cam = parse_cam(cam_text(line))
    assert (cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max) == expected
    hyps = cam.depth_hypotheses(192)
    assert hyps[0] == pytest.approx(425.0) and hyps[-1] == pytest.approx(902.5)


def test_depth_min_depth_max_line_is_detected_and_said(caplog):
    with caplog.at_level(logging.WARNING, logger="m3vsnet"):
        cam = parse_cam(cam_text("425 935"), "x_cam.txt")
    assert (cam.depth_min, cam.depth_max) == (425.0, 935.0)
    assert any("read as DEPTH_MIN DEPTH_MAX" in r.getMessage() and "x_cam.txt" in r.getMessage()
               for r in caplog.records)
    np.testing.assert_allclose(cam.depth_hypotheses(3), [425, 680, 935])
    forced = parse_cam(cam_text("425 935"), depth_line="interval")  # forced: an (odd) interval
    assert (forced.depth_interval, forced.depth_max) == (935.0, None)
    forced = parse_cam(cam_text("425 935"), depth_line="minmax")
    assert (forced.depth_min, forced.depth_max) == (425.0, 935.0)
    with pytest.raises(InputError, match="DEPTH_MIN 425 >= DEPTH_MAX 2.5"):  # forced, on an interval file
        parse_cam(cam_text("425 2.5"), "y_cam.txt", depth_line="minmax")
    plain = parse_cam(cam_text("425 2.5"))  # a true interval is not mistaken for a maximum
    assert (plain.depth_interval, plain.depth_max) == (2.5, None)


def test_info_reads_the_real_dtu_scan(dtu_scan37_640, capsys):
    assert cli_main(["info", str(dtu_scan37_640)]) == 0
    out = capsys.readouterr().out
    assert "49 valid" in out and "640x512 (49)" in out and "depth range  425 .. 902.5" in out
    assert "49 entries, 10 sources listed per view" in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip().split(" ")[0].isdigit()]
    assert len(rows) == 49 and rows[0][:7] == ["0", "00000000.jpg", "640x512", "425", "902.5", "192", "2.5"]
