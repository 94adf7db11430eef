"""COLMAP reading, undistortion, depth ranges, view selection and conversion, checked against pycolmap."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from m3vsnet.cli import main as cli_main
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.geometry.cameras import look_at
from m3vsnet.runtime.layouts import colmap
from m3vsnet.runtime.layouts.colmap import ColmapCamera
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.sources import convert, undistort, views
from m3vsnet.runtime.sources.undistort import Undistortion

pycolmap = pytest.importorskip("pycolmap")

WIDTH, HEIGHT = 96, 72
#: Mild distortion per model (the pinhole part is prepended by ``camera_params``).
EXTRA_PARAMS = {
    "SIMPLE_PINHOLE": [], "PINHOLE": [], "SIMPLE_RADIAL": [0.05], "RADIAL": [0.05, -0.01],
    "OPENCV": [0.05, -0.01, 0.001, -0.002], "FULL_OPENCV": [0.05, -0.01, 0.001, -0.002, 0.001, 0.01, -0.005, 0.001],
    "OPENCV_FISHEYE": [0.05, -0.01, 0.002, -0.001], "SIMPLE_RADIAL_FISHEYE": [0.05], "RADIAL_FISHEYE": [0.05, -0.01],
    "FOV": [0.6], "SIMPLE_DIVISION": [-0.05], "DIVISION": [-0.05], "SIMPLE_FISHEYE": [], "FISHEYE": [],
}


def camera_params(model: str) -> list[float]:
    single = colmap.MODEL_PARAM_COUNTS[model] - len(EXTRA_PARAMS[model]) == 3
    return ([80.0, 48.3, 35.7] if single else [80.0, 82.0, 48.3, 35.7]) + EXTRA_PARAMS[model]


def build_reconstruction(model: str, num_views: int = 5, num_points: int = 150, seed: int = 0):
    """A pycolmap reconstruction of known cameras on an arc around a cloud of points."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model=model, width=WIDTH, height=HEIGHT, params=camera_params(model), camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    points = rng.uniform([-2.0, -1.4, -1.5], [2.0, 1.4, 1.5], (num_points, 3))
    observations: dict[int, list[tuple[int, int]]] = {}
    for i in range(num_views):
        angle = math.radians(-30 + 60 * i / max(1, num_views - 1))
        center = 5.0 * np.array([math.sin(angle), 0.3 * (i % 2), -math.cos(angle)])
        rot = look_at(center, np.zeros(3), up=(0.0, 1.0, 0.0))[:3, :3]
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rot), -rot @ center)
        pts2d = []
        for j, x in enumerate(points):
            xy = cam.img_from_cam(rot @ x - rot @ center)
            if xy is not None and 1 <= xy[0] < WIDTH - 1 and 1 <= xy[1] < HEIGHT - 1:
                observations.setdefault(j, []).append((i + 1, len(pts2d)))
                pts2d.append(pycolmap.Point2D(np.asarray(xy, dtype=np.float64)))
        image = pycolmap.Image(name=f"img_{i:02d}.png", camera_id=1, image_id=i + 1, points2D=pts2d)
        rec.add_image_with_trivial_frame(image, pose)
    for j, obs in sorted(observations.items()):
        if len(obs) < 2:
            continue
        track = pycolmap.Track()
        for image_id, idx in obs:
            track.add_element(image_id, idx)
        rec.add_point3D(points[j], track, rng.integers(0, 256, 3).astype(np.uint8))
    return rec


def write_project(root: Path, rec, fmt: str = "binary", sub: str = "sparse/0", images: bool = True,
                  blobs: bool = False) -> Path:
    """Write ``rec`` as a COLMAP project; images are texture noise, or blobs at each observation."""
    model_dir = root / sub
    model_dir.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if fmt == "binary" else rec.write_text)(str(model_dir))
    if images:
        (root / "images").mkdir(exist_ok=True)
        rng = np.random.default_rng(1)
        for image in rec.images.values():
            if blobs:
                canvas = np.zeros((HEIGHT * 8, WIDTH * 8), np.uint8)
                for p2d in image.points2D:
                    if p2d.has_point3D():
                        # Pixel centre x (COLMAP, +0.5 convention) lies at 8 x - 0.5 on the 8x canvas.
                        u, v = np.asarray(p2d.xy) * 8 - 0.5
                        cv2.circle(canvas, (int(round(u * 16)), int(round(v * 16))), 16 * 3, 255, -1,
                                   cv2.LINE_AA, shift=4)
                pixels = cv2.resize(canvas, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
            else:
                pixels = rng.integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8)
            cv2.imwrite(str(root / "images" / image.name), np.dstack([pixels] * 3))
    return root


# --- readers ----------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["text", "binary"])
@pytest.mark.parametrize("model", ["PINHOLE", "OPENCV", "OPENCV_FISHEYE"])
def test_reader_matches_pycolmap(tmp_path, fmt, model):
    write_project(tmp_path, build_reconstruction(model), fmt, images=False)
    ours = colmap.read_model(tmp_path)
    theirs = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert ours.format == fmt and ours.path == tmp_path / "sparse" / "0"
    assert set(ours.cameras) == set(theirs.cameras)
    for cid, cam in theirs.cameras.items():
        mine = ours.cameras[cid]
        assert (mine.model, mine.width, mine.height) == (cam.model.name, cam.width, cam.height)
        np.testing.assert_array_equal(mine.params, cam.params)
    assert set(ours.images) == set(theirs.images) and len(ours.images) == 5
    for iid, image in theirs.images.items():
        mine = ours.images[iid]
        pose = image.cam_from_world()
        assert (mine.name, mine.camera_id) == (image.name, image.camera_id)
        np.testing.assert_allclose(mine.rotation, pose.rotation.matrix(), atol=1e-12)
        np.testing.assert_allclose(mine.tvec, pose.translation, atol=1e-12)
        np.testing.assert_allclose(mine.center, image.projection_center(), atol=1e-9)
        np.testing.assert_allclose(mine.xys, [p.xy for p in image.points2D], atol=1e-9)
        expected_ids = [p.point3D_id if p.has_point3D() else -1 for p in image.points2D]
        np.testing.assert_array_equal(mine.point3d_ids, expected_ids)
    assert len(ours.points) == len(theirs.points3D) > 50
    index = ours.point_index()
    for pid, point in theirs.points3D.items():
        row = index[pid]
        np.testing.assert_allclose(ours.points.xyz[row], point.xyz, atol=1e-12)
        np.testing.assert_array_equal(ours.points.rgb[row], point.color)
        track = sorted((e.image_id, e.point2D_idx) for e in point.track.elements)
        assert sorted(map(tuple, ours.points.tracks[row].tolist())) == track


@pytest.mark.parametrize("fmt", ["text", "binary"])
def test_every_camera_model_parameter_count(tmp_path, fmt):
    rec = pycolmap.Reconstruction()
    expected = {}
    for cid, (name, member) in enumerate(
            [(n, m) for n, m in pycolmap.CameraModelId.__members__.items() if n != "INVALID"], start=1):
        cam = pycolmap.Camera.create_from_model_id(cid, member, 100.0, 640, 480)
        cam.camera_id = cid
        rec.add_camera(cam)
        expected[cid] = (name, list(cam.params))
    (rec.write_binary if fmt == "binary" else rec.write_text)(str(tmp_path))
    cameras = colmap.read_model(tmp_path).cameras
    assert {cid: (c.model, c.params.tolist()) for cid, c in cameras.items()} == expected
    assert {name for name, _ in expected.values()} <= set(colmap.MODEL_PARAM_COUNTS)


def test_model_folder_discovery(tmp_path):
    rec = build_reconstruction("PINHOLE", num_views=2, num_points=30)
    write_project(tmp_path / "a", rec, "text", sub="sparse", images=False)
    assert colmap.find_model_dir(tmp_path / "a") == tmp_path / "a" / "sparse"
    write_project(tmp_path / "b", rec, "text", sub="sparse/3", images=False)
    assert colmap.find_model_dir(tmp_path / "b") == tmp_path / "b" / "sparse" / "3"
    write_project(tmp_path / "b", rec, "binary", sub="sparse/4", images=False)
    with pytest.raises(InputError, match="several sparse models"):
        colmap.find_model_dir(tmp_path / "b")
    both = tmp_path / "c" / "sparse"
    write_project(tmp_path / "c", rec, "text", sub="sparse", images=False)
    rec.write_binary(str(both))
    assert colmap.read_model(tmp_path / "c").format == "binary"  # binary preferred, as COLMAP does
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no COLMAP sparse model"):
        colmap.read_model(empty)


def test_bad_model_files_name_the_file(tmp_path):
    rec = build_reconstruction("OPENCV", num_views=2, num_points=30)
    write_project(tmp_path, rec, "text", images=False)
    cameras = tmp_path / "sparse" / "0" / "cameras.txt"
    cameras.write_text("1 OPENCV 96 72 80 82 48 35 0.1\n")
    with pytest.raises(InputError, match="OPENCV camera has 8 parameters, found 5") as err:
        colmap.read_model(tmp_path)
    assert err.value.path == str(cameras)
    cameras.write_text("1 BARREL 96 72 80\n")
    with pytest.raises(InputError, match="unknown camera model"):
        colmap.read_model(tmp_path)
    write_project(tmp_path / "bin", rec, "binary", images=False)
    images_bin = tmp_path / "bin" / "sparse" / "0" / "images.bin"
    images_bin.write_bytes(images_bin.read_bytes()[:-5])
    with pytest.raises(InputError, match="truncated") as err:
        colmap.read_model(tmp_path / "bin")
    assert err.value.path == str(images_bin)


# --- undistortion -----------------------------------------------------------------------------
@pytest.mark.parametrize("model", sorted(undistort.UNDISTORTABLE_MODELS))
def test_undistortion_maps_follow_colmap_projection(model):
    """Each pixel of the undistorted image samples where COLMAP projects its ray (pycolmap)."""
    params = camera_params(model)
    theirs = pycolmap.Camera(model=model, width=WIDTH, height=HEIGHT, params=params, camera_id=1)
    undist = Undistortion(ColmapCamera(1, model, WIDTH, HEIGHT, np.array(params)))
    u, v = np.meshgrid(np.arange(0, WIDTH, 7.0), np.arange(0, HEIGHT, 5.0))
    grid = np.stack([u.ravel(), v.ravel()], axis=1)
    rays = np.c_[grid, np.ones(len(grid))] @ np.linalg.inv(undist.new_intrinsic).T
    expected = np.array([theirs.img_from_cam(r) for r in rays]) - 0.5  # COLMAP centre (0.5, 0.5) -> ours (0, 0)
    map_x, map_y = undist.maps()
    iu, iv = grid.astype(int).T
    np.testing.assert_allclose(np.stack([map_x[iv, iu], map_y[iv, iu]], axis=1), expected, atol=1e-3)
    np.testing.assert_allclose(undist.distort_pixels(grid), expected, atol=1e-9)
    if undist.kind in ("opencv", "fisheye"):  # alpha=0: every output pixel comes from inside the source
        assert map_x.min() >= -0.5 - 1e-3 and map_x.max() <= WIDTH - 0.5 + 1e-3
        assert map_y.min() >= -0.5 - 1e-3 and map_y.max() <= HEIGHT - 0.5 + 1e-3


def test_unsupported_model_is_an_input_error():
    with pytest.raises(InputError, match="EUCM model is not supported"):
        Undistortion(ColmapCamera(1, "EUCM", 10, 10, np.array([5, 5, 5, 5, 0.5, 1.0])))


# --- depth ranges and view selection -----------------------------------------------------------
def test_depth_range_percentiles():
    depths = np.concatenate([np.linspace(10, 20, 1001), [-3.0, 0.0, np.nan]])  # invalid ones ignored
    near, far = views.depth_range(depths, margin=0.25)
    assert near == pytest.approx(np.percentile(np.linspace(10, 20, 1001), 1) * 0.75)
    assert far == pytest.approx(np.percentile(np.linspace(10, 20, 1001), 99) * 1.25)
    assert views.depth_range(np.array([-1.0])) is None


def test_view_selection_score_is_the_triangulation_angle_recipe():
    """One point at the origin seen from cameras at 0, 3, 5 and 30 degrees around it."""
    angles = [0.0, 3.0, 5.0, 30.0]
    images = {}
    for i, deg in enumerate(angles):
        center = 4.0 * np.array([math.sin(math.radians(deg)), 0.0, -math.cos(math.radians(deg))])
        rot = look_at(center, np.zeros(3), up=(0.0, 1.0, 0.0))[:3, :3]
        q = pycolmap.Rotation3d(rot).quat  # x y z w
        images[i + 1] = colmap.ColmapImage(i + 1, np.array([q[3], q[0], q[1], q[2]]), -rot @ center, 1, f"{i}",
                                           np.zeros((1, 2)), np.array([7]))
    points = colmap.ColmapPoints(np.array([7]), np.zeros((1, 3)), np.zeros((1, 3), np.uint8), np.zeros(1), [])
    model = colmap.ColmapModel(Path("."), "text", {1: ColmapCamera(1, "PINHOLE", 9, 9, np.ones(4))}, images, points)
    scores = views.view_selection_scores(model, [1, 2, 3, 4])

    def expected(theta):
        sigma = 1.0 if theta <= 5.0 else 10.0
        return math.exp(-((theta - 5.0) ** 2) / (2 * sigma ** 2))

    for a in range(4):
        for b in range(4):
            want = 0.0 if a == b else expected(abs(angles[a] - angles[b]))
            assert scores[a, b] == pytest.approx(want, rel=1e-9, abs=1e-12)
    # view 0: 5 deg (score 1) before 30 deg (exp(-3.125)) before 3 deg (exp(-2) with sigma1... = 0.135)
    order = [s for s, _ in views.plan_views(model)[0].sources]
    assert order == [2, 1, 3]


# --- conversion ---------------------------------------------------------------------------------
@pytest.mark.parametrize("model,fmt", [("PINHOLE", "text"), ("OPENCV", "binary"), ("OPENCV_FISHEYE", "text")])
def test_converted_cams_project_points_like_colmap(tmp_path, model, fmt):
    """The converted pinhole cams put every sparse point where COLMAP puts it, after undistortion,
    both geometrically and in the undistorted pixels (blob centroids)."""
    rec = build_reconstruction(model, num_views=4, num_points=16)
    project = write_project(tmp_path / "project", rec, fmt, blobs=True)
    out = convert.convert_colmap(project, tmp_path / "scene", max_sources=2, depth_num=64, image_format="png",
                                progress=False)
    scene = load_scene(out)
    names = dict(line.split() for line in (out / "image_names.txt").read_text().splitlines())
    by_name = {im.name: im for im in rec.images.values()}
    undist = Undistortion(ColmapCamera(1, model, WIDTH, HEIGHT, np.array(camera_params(model))))
    assert sorted(names.values()) == sorted(by_name)
    checked = 0
    for view_id, view in scene.views.items():
        image = by_name[names[f"{view_id:08d}"]]
        assert view.size == (WIDTH, HEIGHT)
        np.testing.assert_allclose(view.cam.extrinsic[:3, :4], image.cam_from_world().matrix(), atol=1e-6)
        pixels = read_image(view.image_path)[..., 0].astype(np.float64)
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        xyz = np.array([rec.points3D[i].xyz for i in ids])
        ours, depth = view.cam.project(xyz)
        colmap_px = np.array([rec.cameras[1].img_from_cam(image.cam_from_world() * x) for x in xyz]) - 0.5
        np.testing.assert_allclose(undist.distort_pixels(ours), colmap_px, atol=1e-4)
        if model == "PINHOLE":
            np.testing.assert_allclose(ours, colmap_px, atol=1e-5)
        # Depth range: 1st/99th percentile of the view's point depths, 25 % margin.
        assert view.cam.depth_min == pytest.approx(np.percentile(depth, 1) * 0.75, rel=1e-6)
        assert view.cam.depth_max == pytest.approx(np.percentile(depth, 99) * 1.25, rel=1e-6)
        assert view.cam.depth_num == 64
        # Blobs: centroid of each isolated blob in the undistorted image is at our projection.
        for (u, v), _ in zip(ours, ids):
            others = np.linalg.norm(ours - [u, v], axis=1)
            if np.sort(others)[1] < 9 or not (5 <= u < WIDTH - 5 and 5 <= v < HEIGHT - 5):
                continue
            iu, iv = int(round(u)), int(round(v))
            patch = pixels[iv - 4:iv + 5, iu - 4:iu + 5]
            gy, gx = np.mgrid[iv - 4:iv + 5, iu - 4:iu + 5]
            centroid = np.array([(patch * gx).sum(), (patch * gy).sum()]) / patch.sum()
            np.testing.assert_allclose(centroid, [u, v], atol=0.2)
            checked += 1
        assert len(scene.sources(view_id, 10)) == 2
    assert checked >= 8


def test_convert_and_info_commands(tmp_path, capsys):
    rec = build_reconstruction("SIMPLE_RADIAL", num_views=4, num_points=80)
    project = write_project(tmp_path / "project", rec, "binary")
    assert cli_main(["info", str(project)]) == 0
    text = capsys.readouterr().out
    assert "COLMAP, binary model" in text and "SIMPLE_RADIAL" in text and "img_03.png" in text
    assert cli_main(["convert", str(project), str(tmp_path / "scene"), "--max-sources", "3",
                     "--depth-num", "48"]) == 0
    assert "views        4" in capsys.readouterr().out
    assert cli_main(["info", str(tmp_path / "scene")]) == 0
    text = capsys.readouterr().out
    assert "4 valid" in text and " 48 " in text
    (project / "images" / "img_02.png").unlink()
    assert cli_main(["info", str(project)]) == 2
    assert "img_02.png: image file named by the COLMAP model is missing" in capsys.readouterr().err
    assert cli_main(["convert", str(project), str(tmp_path / "scene2")]) == 2
    err = capsys.readouterr().err
    assert "img_02.png: image file named by the COLMAP model is missing" in err and "Traceback" not in err
    assert not (tmp_path / "scene2").exists()  # checked before anything is written


def test_a_camera_of_another_size_than_its_image_is_found_before_writing(tmp_path, capsys):
    rec = build_reconstruction("PINHOLE", num_views=4, num_points=80)
    project = write_project(tmp_path / "project", rec, "text")
    image_path = project / "images" / "img_01.png"
    image = cv2.imread(str(image_path))
    cv2.imwrite(str(image_path), cv2.resize(image, (WIDTH // 2, HEIGHT // 2)))
    assert cli_main(["info", str(project)]) == 2
    err = capsys.readouterr().err
    assert f"img_01.png: the image is {WIDTH // 2}x{HEIGHT // 2} but its COLMAP camera" in err
    assert cli_main(["convert", str(project), str(tmp_path / "scene")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "img_01.png" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["project"]  # no scene, no half-built scene
