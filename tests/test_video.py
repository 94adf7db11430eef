"""A video as an input (runtime/sources/video.py, keyframes.py, video_scene.py; reconstruct, info, convert).

The capture is the project's synthetic scene rendered along a smooth camera path
(runtime/synthetic/path.py) and written with OpenCV's VideoWriter (MJPG: intra-only, so a repeated frame
is stored exactly as its original), with a stall (three repeats of one frame) and two blurred frames
inserted.  Its reconstruction is compared with that of the same keyframes under their true cameras, the
SfM frame aligned to the true one by the camera centres (a similarity, Umeyama).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.sources.keyframes import (MIN_KEYFRAMES, FrameStats, SelectionRule, analyse_video,
                                               choose_keyframes, path_positions, select_keyframes)
from m3vsnet.runtime.sources.video import is_video_file, probe_video
from m3vsnet.runtime.synthetic import SyntheticScene
from m3vsnet.runtime.synthetic.path import camera_path, rig_target, write_video

needs_pycolmap = pytest.mark.skipif(importlib.util.find_spec("pycolmap") is None,
                                    reason="needs pycolmap (the [sfm] extra)")

WIDTH, HEIGHT, PATH_FRAMES, FPS = 320, 256, 40, 10.0
#: The share of the rig's azimuths the path sweeps (twice: about 100 degrees round the object).
SWEEP = 1.0
STALL_AT, STALL_REPEATS = 12, 3
BLURRED_AFTER = (20, 30)
#: Keyframes of the reconstruction (--frames): enough for SfM to calibrate, few for a short test.
TEST_KEYFRAMES = 16
#: Mean distance (mm) to the exact surfaces counts points up to this far (DTU's cut-off).
MAX_DISTANCE = 20.0


def _blurred(frame: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(frame, (0, 0), 2.0)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """The video, its frames' sources on the path (``("path" | "repeat" | "blurred", path index)``), the
    scene and the path's true cameras."""
    root = tmp_path_factory.mktemp("video")
    scene = SyntheticScene.from_seed(1, "object", 10, aspect=HEIGHT / WIDTH)
    cams = camera_path(scene, PATH_FRAMES, WIDTH, HEIGHT, sweep=SWEEP)
    frames, labels = [], []
    for index, cam in enumerate(cams):
        rgb = scene.render(cam, WIDTH, HEIGHT).rgb
        frames.append(rgb)
        labels.append(("path", index))
        if index == STALL_AT:
            frames += [rgb] * STALL_REPEATS
            labels += [("repeat", index)] * STALL_REPEATS
        if index in BLURRED_AFTER:
            frames.append(_blurred(rgb))
            labels.append(("blurred", index))
    video = root / "capture.avi"
    assert write_video(video, frames, FPS, "MJPG") == len(frames)
    return {"video": video, "labels": labels, "scene": scene, "cams": cams, "root": root, "frames": frames}


def _inserted(capture, kind: str) -> set[int]:
    return {i for i, (label, _) in enumerate(capture["labels"]) if label == kind}


# --- decoding and keyframes -------------------------------------------------------------------------
def test_probe_and_detection(capture):
    info = probe_video(capture["video"])
    assert (info.width, info.height, info.declared_frames) == (WIDTH, HEIGHT, len(capture["labels"]))
    assert info.fps == pytest.approx(FPS) and info.rotation == 0 and info.codec == "MJPG"
    assert is_video_file(capture["video"]) and not is_video_file(capture["root"])


def test_rotation_metadata_turns_frames_unless_opencv_did():
    from m3vsnet.runtime.sources.video import _shown

    frame = np.zeros((2, 3, 3), np.uint8)
    frame[0, 0] = 255  # top left
    turned = _shown(frame, 90, auto=False)  # a clockwise quarter turn: the top left goes to the top right
    assert turned.shape == (3, 2, 3) and turned[0, 1, 0] == 255
    assert _shown(frame, 180, auto=False)[1, 2, 0] == 255 and _shown(frame, 270, auto=False)[2, 0, 0] == 255
    assert _shown(frame, 90, auto=True) is frame and _shown(frame, 0, auto=False) is frame


def test_blurred_and_repeated_frames_are_not_chosen(capture):
    info, stats, selection = select_keyframes(capture["video"], progress=False)
    assert len(stats) == len(capture["labels"])
    blurred, repeats = _inserted(capture, "blurred"), _inserted(capture, "repeat")
    assert set(selection.blurred) == blurred  # the inserted blurred frames, and no frame of the path
    assert not set(selection.frames) & (blurred | repeats)
    assert np.all(stats.motion[sorted(repeats)] < 1e-3)  # a still camera: no motion
    assert len(selection.frames) >= 8
    # Spread along the path: neighbouring keyframes are distinct views, some degrees apart.
    path_index = [capture["labels"][i][1] for i in selection.frames]
    assert len(set(path_index)) == len(path_index) and min(np.diff(path_index)) >= 1


def test_the_cap_and_every_kth_frame(capture):
    _, stats = analyse_video(capture["video"], progress=False)
    capped = choose_keyframes(stats, SelectionRule(max_frames=5)).frames
    position = path_positions(stats.motion)  # the five spread over the whole path, a quarter spacing at most off
    assert len(capped) == 5
    assert np.abs(position[capped] - np.linspace(0, position[-1], 5)).max() <= position[-1] / 16 + 1e-9
    assert choose_keyframes(stats, SelectionRule(every=4)).frames == list(range(0, len(stats), 4))
    every = choose_keyframes(stats, SelectionRule(every=2, max_frames=6)).frames
    assert len(every) == 6 and all(i % 2 == 0 for i in every)


def test_keyframes_keep_the_minimum_motion_apart():
    motion = np.full(101, 0.005)
    motion[0] = 0.0
    stats = FrameStats(np.full(101, 100.0), motion)  # 0.5 % of the diagonal a frame, 50 % in all
    frames = choose_keyframes(stats, SelectionRule(max_frames=1000, min_motion=0.05)).frames
    assert len(frames) == 11 and np.all(np.diff(frames) >= 8)
    assert len(choose_keyframes(stats, SelectionRule(max_frames=4, min_motion=0.05)).frames) == 4


def test_a_still_camera_gives_too_few_usable_frames(capture, tmp_path):
    still = tmp_path / "still.avi"
    write_video(still, [capture["frames"][0]] * 30, FPS, "MJPG")
    with pytest.raises(InputError, match="too few usable frames: the camera barely moves") as err:
        select_keyframes(still, progress=False)
    assert str(still) in str(err.value) and "\n" not in str(err.value)
    short = tmp_path / "short.avi"
    write_video(short, capture["frames"][:2], FPS, "MJPG")
    with pytest.raises(InputError, match="the video has 2, at least 3"):
        select_keyframes(short, progress=False)
    with pytest.raises(InputError, match="every 30-th"):
        choose_keyframes(analyse_video(capture["video"], progress=False)[1], SelectionRule(every=30))


def test_unreadable_and_truncated_videos(capture, tmp_path):
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="not a readable video"):
        probe_video(garbage)
    data = capture["video"].read_bytes()
    truncated = tmp_path / "truncated.avi"
    truncated.write_bytes(data[:len(data) // 2])
    with pytest.raises(InputError, match=r"truncated or damaged video: only \d+ of its 45 frames decode"):
        analyse_video(truncated, progress=False)


def test_info_describes_a_video_and_its_problems(capture, tmp_path, capsys):
    from m3vsnet.cli import main

    assert main(["info", str(capture["video"])]) == 0
    out = capsys.readouterr().out
    assert f"{len(capture['labels'])} decode, {len(capture['labels'])} declared" in out
    assert "2 frames below 0.6" in out and "keyframes" in out
    data = capture["video"].read_bytes()
    truncated = tmp_path / "truncated.avi"
    truncated.write_bytes(data[:len(data) // 2])
    assert main(["info", str(truncated)]) == 2
    captured = capsys.readouterr()
    assert f"problem: {truncated}: truncated" in captured.err and len(captured.err.splitlines()) == 1


# --- through structure from motion -------------------------------------------------------------------
def _true_camera_scene(run_scene: Path, capture, out: Path) -> Path:
    """The keyframes the video run wrote (decoded frames), with their true cameras and view selection."""
    from m3vsnet.runtime.formats.camfile import write_cam
    from m3vsnet.runtime.formats.pairfile import write_pairs
    from m3vsnet.runtime.geometry.cameras import depth_map_camera
    from m3vsnet.runtime.sources.video import frame_name
    from m3vsnet.runtime.sources.video_scene import keyframe_names
    from m3vsnet.runtime.synthetic.writing import view_selection

    frames = sorted(keyframe_names(run_scene).values())
    cams = [capture["cams"][capture["labels"][i][1]] for i in frames]
    (out / "images").mkdir(parents=True)
    points = []  # the surface the keyframes see, from their exact depth at 1/4
    for cam in (depth_map_camera(cam) for cam in cams):
        depth = capture["scene"].render(cam, WIDTH // 4, HEIGHT // 4, colour=False).depth
        v, u = np.nonzero(depth > 0)
        points.append(cam.unproject(np.stack([u, v], axis=1).astype(np.float64), depth[v, u]))
    for view, (frame, cam) in enumerate(zip(frames, cams)):
        shutil.copy(run_scene / "frames" / frame_name(frame), out / "images" / f"{view:08d}.png")
        write_cam(out / "cams" / f"{view:08d}_cam.txt", cam)
    write_pairs(out / "pair.txt", view_selection(cams, (WIDTH, HEIGHT), np.concatenate(points)))
    return out


def _aligned_accuracy(run_dir: Path, capture, alignment=None) -> tuple[float, int]:
    """Mean distance (mm, up to MAX_DISTANCE) of the run's fused points to the exact surfaces, and their number,
    after the similarity ``alignment`` (None: the cloud is in the true frame already)."""
    from m3vsnet.runtime.formats.ply import read_ply

    points = read_ply(run_dir / "points.ply").points.astype(np.float64)
    if alignment is not None:
        scale, rot, trans = alignment
        points = scale * points @ rot.T + trans
    distance = capture["scene"].distance(points)
    return float(np.minimum(distance, MAX_DISTANCE).mean()), len(points)


def _centre_alignment(scene_dir: Path, capture):
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.sources.sfm import similarity_align
    from m3vsnet.runtime.sources.video_scene import keyframe_names

    names = keyframe_names(scene_dir)
    estimated = np.array([read_cam(scene_dir / "cams" / f"{view:08d}_cam.txt").center for view in names])
    true = np.array([capture["cams"][capture["labels"][frame][1]].center for frame in names.values()])
    scale, rot, trans = similarity_align(estimated, true)
    error = np.linalg.norm(scale * estimated @ rot.T + trans - true, axis=1)
    return (scale, rot, trans), error, true


@needs_pycolmap
def test_reconstruct_a_video_within_twice_the_true_cameras_error(capture, tmp_path):
    from m3vsnet.cli import main
    from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH

    options = ["--model", str(DEMO_MODEL_PATH), "--quiet"]
    out = tmp_path / "out"
    video_options = [str(capture["video"]), "--out", str(out), "--frames", str(TEST_KEYFRAMES), *options]
    assert main(["reconstruct", *video_options]) == 0
    run_dir = out / "capture"
    report = json.loads((run_dir / "report.json").read_text())
    assert report["kind"] == "video" and {"decode", "keyframes", "sfm", "infer", "fuse"} <= set(report["seconds"])
    source = json.loads((run_dir / "settings.json").read_text())["source"]
    frames = source["frames"]
    assert source["fingerprint"]["size"] == capture["video"].stat().st_size
    assert source["selection"]["rule"] == "sharpness+motion" and source["registered"] == frames
    assert not set(frames) & (_inserted(capture, "blurred") | _inserted(capture, "repeat"))
    assert report["views"] == len(frames) == TEST_KEYFRAMES and (run_dir / "preview" / "keyframes.jpg").is_file()
    assert "Keyframes chosen from the video" in (run_dir / "report.html").read_text()

    alignment, error, true = _centre_alignment(run_dir / "scene", capture)
    assert error.max() < 0.02 * np.linalg.norm(true[-1] - true[0]), error
    video_accuracy, video_points = _aligned_accuracy(run_dir, capture, alignment)
    truth = _true_camera_scene(run_dir / "scene", capture, tmp_path / "truth")
    assert main(["reconstruct", str(truth), "--out", str(tmp_path / "true_out"), *options]) == 0
    true_accuracy, true_points = _aligned_accuracy(tmp_path / "true_out" / "truth", capture)
    assert video_accuracy <= 2.0 * true_accuracy, (video_accuracy, true_accuracy)
    assert video_points >= 0.5 * true_points, (video_points, true_points)

    # --resume with the video unchanged: nothing is decoded, matched or computed again.
    stamps = {p: p.stat().st_mtime_ns for p in [run_dir / "scene" / "video.json", run_dir / "scene" / "sfm" / "sfm.json",
                                                *sorted((run_dir / "depth").glob("*.pfm")), run_dir / "points.ply"]}
    assert main(["reconstruct", *video_options, "--resume"]) == 0
    batch = json.loads((out / "batch.json").read_text())
    assert batch["scenes"][0]["status"] == "skipped"
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert json.loads((run_dir / "settings.json").read_text())["source"] == source


def _panning_video(capture, path: Path) -> None:
    """A camera turning on the spot: the features move (keyframes are chosen) but nothing triangulates."""
    from m3vsnet.runtime.geometry.cameras import Camera, look_at

    first, target = capture["cams"][0], rig_target(capture["scene"])
    side = np.cross(target - first.center, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    cams = [Camera(look_at(first.center, target + shift * side), first.intrinsic, 425.0, 1.0, 192)
            for shift in np.linspace(-120.0, 120.0, 16)]
    write_video(path, [capture["scene"].render(cam, WIDTH, HEIGHT).rgb for cam in cams], FPS, "MJPG")


@needs_pycolmap
def test_bad_videos_fail_alone_in_a_batch(capture, tmp_path, capsys):
    from m3vsnet.cli import main
    from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    batch = tmp_path / "batch"
    batch.mkdir()
    (batch / "garbage.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(4000))
    data = capture["video"].read_bytes()
    (batch / "truncated.avi").write_bytes(data[:len(data) // 2])
    write_video(batch / "still.avi", [capture["frames"][0]] * 20, FPS, "MJPG")
    _panning_video(capture, batch / "turning.avi")
    make_synthetic_scene(batch / "good", seed=3, kind="object", width=WIDTH, height=HEIGHT, num_views=3)
    out = tmp_path / "out"
    assert main(["reconstruct", str(batch), "--out", str(out), "--model", str(DEMO_MODEL_PATH), "--quiet",
                 "--photometric", "0.3"]) == 2
    scenes = {s["name"]: s for s in json.loads((out / "batch.json").read_text())["scenes"]}
    assert scenes["good"]["status"] == "done"
    expected = {"garbage": "not a readable video", "truncated": "truncated or damaged video",
                "still": "too few usable frames: the camera barely moves",
                "turning": "structure from motion cannot register the"}
    for name, message in expected.items():
        assert scenes[name]["status"] == "failed" and message in scenes[name]["error"], scenes[name]
        assert scenes[name]["error"].startswith(str(batch / name)) and "\n" not in scenes[name]["error"]
    assert "4 of 5 scenes failed" in capsys.readouterr().err


@needs_pycolmap
def test_convert_a_video_to_a_scene(capture, tmp_path, capsys):
    from m3vsnet.cli import main
    from m3vsnet.runtime.layouts.mvsnet import load_scene

    out = tmp_path / "scene"
    assert main(["convert", str(capture["video"]), str(out), "--frames", "6"]) == 0
    scene = load_scene(out)
    assert len(scene.views) == 6 and (out / "keyframes.jpg").is_file()
    record = json.loads((out / "video.json").read_text())
    assert record["complete"] and len(record["frames"]) == 6 and record["selection"]["max_frames"] == 6
    _, error, true = _centre_alignment(out, capture)
    assert error.max() < 0.02 * np.linalg.norm(true[-1] - true[0])
    assert "6 keyframes" in capsys.readouterr().out
    still = tmp_path / "still.avi"
    write_video(still, [capture["frames"][0]] * 20, FPS, "MJPG")
    assert main(["convert", str(still), str(tmp_path / "none")]) == 2
    assert not (tmp_path / "none").exists() and not list(tmp_path.glob(".none*"))
