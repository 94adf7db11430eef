"""Structure from motion on a plain folder of images (runtime/sources/sfm.py), checked against ground truth.

Two scenes, SfM seeing only their images (cameras withheld); its result is scale-free, so it is
compared after a similarity alignment of the camera centres:

* one rendered here (a textured ground plane with spheres, a half ring of views sharing one
  pinhole camera with a centred principal point: what one camera taking photos gives), on which
  COLMAP's model fits exactly and the tolerances are tight;
* the project's synthetic scene (runtime/synthetic/), whose views each have their own focal
  length and off-centre principal point (like DTU's rectified images) over a narrow ring: SfM
  cannot recover per-view intrinsics from 10 such photos, so its tolerances are looser.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.cameras import Camera
from m3vsnet.runtime.geometry.cameras import look_at
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.sources.sfm import images_to_scene, run_sfm, similarity_align

needs_pycolmap = pytest.mark.skipif(importlib.util.find_spec("pycolmap") is None,
                                    reason="needs pycolmap (the [sfm] extra)")

WIDTH, HEIGHT, NUM_VIEWS = 320, 256, 10
FOCAL = 0.9 * WIDTH


# --- an analytic scene ------------------------------------------------------------------------
def _noise_texture(rng: np.random.Generator, size: int = 1024) -> np.ndarray:
    """Multi-scale colour noise in [0, 1]: blobs at many scales, which SIFT likes."""
    tex = np.zeros((size, size, 3), np.float32)
    for octave, cells in enumerate((8, 16, 32, 64, 128, 256)):
        layer = rng.random((cells, cells, 3)).astype(np.float32)
        tex += cv2.resize(layer, (size, size), interpolation=cv2.INTER_CUBIC) / 1.4 ** octave
    tex -= tex.min()
    return tex / tex.max()


class Scene:
    """Ground plane z = 0 (textured over |x|, |y| < 500) with four spheres resting on it."""

    def __init__(self, seed: int = 0, num_views: int = NUM_VIEWS):
        rng = np.random.default_rng(seed)
        self.ground_tex = _noise_texture(rng)
        self.sphere_tex = _noise_texture(rng)
        self.half = 500.0
        self.spheres = []
        for _ in range(4):
            radius = rng.uniform(40, 80)
            self.spheres.append((np.array([rng.uniform(-120, 120), rng.uniform(-120, 120), 0.5 * radius]), radius))
        intrinsic = np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1]])
        self.cameras = []
        for i in range(num_views):
            angle = np.pi * i / num_views  # a half ring, like a turntable capture
            center = np.array([400 * np.cos(angle), 400 * np.sin(angle), 450 + 30 * np.sin(3 * angle)])
            self.cameras.append(Camera(look_at(center, np.array([0.0, 0.0, 30.0])), intrinsic, 1.0, 1.0))

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Exact distance of world points ``(N, 3)`` to the nearest surface."""
        dist = np.abs(points[:, 2])
        for center, radius in self.spheres:
            dist = np.minimum(dist, np.abs(np.linalg.norm(points - center, axis=1) - radius))
        return dist

    def render(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 image and depth map (camera z) of one view, by exact ray casting."""
        u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
        pixels = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
        dirs = pixels @ np.linalg.inv(cam.intrinsic).T @ cam.rotation  # world rays with camera z = 1
        origin = cam.center
        depth = -origin[2] / dirs[:, 2]
        depth[depth <= 0] = np.inf
        hit = origin + depth[:, None] * dirs
        scale = (self.ground_tex.shape[0] - 1) / (2 * self.half)
        map_x = ((hit[:, 0] + self.half) * scale).astype(np.float32).reshape(HEIGHT, WIDTH)
        map_y = ((hit[:, 1] + self.half) * scale).astype(np.float32).reshape(HEIGHT, WIDTH)
        colour = cv2.remap(self.ground_tex, map_x, map_y, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT).reshape(-1, 3)
        for center, radius in self.spheres:
            offset = origin - center
            a = (dirs * dirs).sum(1)
            b = dirs @ offset
            disc = b * b - a * (offset @ offset - radius * radius)
            t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
            closer = (t > 0) & (t < depth)
            if not closer.any():
                continue
            local = origin + t[:, None] * dirs - center
            size = self.sphere_tex.shape[0] - 1
            lon = ((np.arctan2(local[:, 1], local[:, 0]) + np.pi) / (2 * np.pi) * size).astype(np.float32)
            lat = (np.arccos(np.clip(local[:, 2] / radius, -1, 1)) / np.pi * size).astype(np.float32)
            sphere_colour = cv2.remap(self.sphere_tex, lon.reshape(HEIGHT, WIDTH), lat.reshape(HEIGHT, WIDTH),
                                      cv2.INTER_LINEAR).reshape(-1, 3)
            colour[closer] = sphere_colour[closer]
            depth = np.where(closer, t, depth)
        image = (colour.reshape(HEIGHT, WIDTH, 3) * 255).round().clip(0, 255).astype(np.uint8)
        return image, depth.reshape(HEIGHT, WIDTH)


def _write_views(scene: Scene, folder: Path) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    depths = []
    for view_id, cam in enumerate(scene.cameras):
        image, depth = scene.render(cam)
        cv2.imwrite(str(folder / f"{view_id:08d}.png"), image[..., ::-1])
        depths.append(depth)
    return depths


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """The rendered scene, its image folder (cameras withheld), true depths, and one SfM run on it."""
    pytest.importorskip("pycolmap")
    root = tmp_path_factory.mktemp("sfm")
    scene = Scene(seed=3)
    images = root / "images"
    depths = _write_views(scene, images)
    start = time.perf_counter()
    project = run_sfm(images, root / "work", num_threads=2, progress=False)
    seconds = time.perf_counter() - start
    return {"scene": scene, "images": images, "depths": depths, "work": root / "work", "project": project,
            "seconds": seconds}


def _aligned_reconstruction(synthetic):
    """The SfM reconstruction and the similarity that maps it onto the true world (fit on centres)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(synthetic["project"] / "sparse"))
    by_name = {img.name: img for img in rec.images.values() if img.has_pose}
    ids = [i for i in range(NUM_VIEWS) if f"{i:08d}.png" in by_name]
    estimated = np.array([by_name[f"{i:08d}.png"].projection_center() for i in ids])
    true = np.array([synthetic["scene"].cameras[i].center for i in ids])
    scale, rot, trans = similarity_align(estimated, true)
    return rec, by_name, ids, estimated, true, (scale, rot, trans)


# --- similarity alignment --------------------------------------------------------------------
def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_similarity_align_recovers_a_known_similarity():
    rng = np.random.default_rng(7)
    src = rng.normal(size=(20, 3))
    rot = _random_rotation(rng)
    dst = 3.7 * src @ rot.T + np.array([1.0, -2.0, 5.0])
    scale, r_est, t_est = similarity_align(src, dst)
    assert scale == pytest.approx(3.7, rel=1e-10)
    np.testing.assert_allclose(r_est, rot, atol=1e-10)
    np.testing.assert_allclose(t_est, [1.0, -2.0, 5.0], atol=1e-9)
    # With noise it is the least-squares fit: no other nearby similarity does better.
    noisy = dst + rng.normal(scale=0.05, size=dst.shape)
    s, r, t = similarity_align(src, noisy)
    best = np.sum((s * src @ r.T + t - noisy) ** 2)
    for ds in (0.99, 1.01):
        assert np.sum((ds * s * src @ r.T + t - noisy) ** 2) > best
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_similarity_align_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(10, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])  # no rotation maps src onto its mirror image
    _, rot, _ = similarity_align(src, mirrored)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        similarity_align(src[:2], mirrored[:2])


# --- structure from motion on the synthetic scene --------------------------------------------
def test_sfm_registers_all_views_and_recovers_cameras(synthetic):
    summary = json.loads((synthetic["work"] / "sfm.json").read_text())
    assert summary["registered"] == NUM_VIEWS and summary["unregistered"] == []
    assert summary["mean_reprojection_error_px"] < 1.0
    assert synthetic["seconds"] < 60

    rec, by_name, ids, estimated, true, (scale, rot, trans) = _aligned_reconstruction(synthetic)
    assert len(ids) == NUM_VIEWS
    errors = np.linalg.norm(scale * estimated @ rot.T + trans - true, axis=1)
    baseline = np.linalg.norm(np.diff(true, axis=0), axis=1).mean()
    assert errors.max() < 0.02 * baseline, (errors, baseline)

    for i in ids:
        # Orientation: the estimated camera-from-world rotation, composed with the alignment,
        # is the true one (within half a degree).
        est_rot = by_name[f"{i:08d}.png"].cam_from_world().rotation.matrix()
        relative = est_rot @ rot.T @ synthetic["scene"].cameras[i].rotation.T
        angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
        assert angle < 0.5, (i, angle)

    # Undistortion gave pinhole cameras whose focal length is the true one (one shared camera).
    (camera,) = rec.cameras.values()
    assert camera.model_name == "PINHOLE"
    assert camera.params[0] == pytest.approx(FOCAL, rel=0.01)
    assert camera.params[1] == pytest.approx(FOCAL, rel=0.01)


def test_sfm_points_lie_on_the_true_surfaces(synthetic):
    rec, _, _, _, _, (scale, rot, trans) = _aligned_reconstruction(synthetic)
    points = np.array([p.xyz for p in rec.points3D.values()])
    assert len(points) > 300
    aligned = scale * points @ rot.T + trans
    dist = synthetic["scene"].distance_to_surface(aligned)
    camera_distance = np.linalg.norm(synthetic["scene"].cameras[0].center - [0, 0, 30])
    # Scene size ~640 units: most points within a unit or two of a true surface.
    assert np.median(dist) < 0.004 * camera_distance, np.median(dist)
    assert np.quantile(dist, 0.9) < 0.01 * camera_distance, np.quantile(dist, 0.9)


def test_sfm_resume_reuses_a_finished_run(synthetic):
    marker = synthetic["work"] / "sfm.json"
    before = marker.stat().st_mtime_ns
    start = time.perf_counter()
    project = run_sfm(synthetic["images"], synthetic["work"], resume=True, progress=False)
    assert project == synthetic["project"]
    assert marker.stat().st_mtime_ns == before
    assert time.perf_counter() - start < 1.0


def test_sfm_reports_views_it_could_not_register(synthetic, tmp_path, caplog):
    images = tmp_path / "images"
    images.mkdir()
    for path in sorted(synthetic["images"].iterdir())[:6]:
        (images / path.name).write_bytes(path.read_bytes())
    # A featureless photo (a lens cap) and one that is not an image at all.
    cv2.imwrite(str(images / "zz_blank.png"), np.full((HEIGHT, WIDTH, 3), 90, np.uint8))
    (images / "zz_broken.jpg").write_bytes(b"not a jpeg")
    run_sfm(images, tmp_path / "work", num_threads=2, progress=False)
    summary = json.loads((tmp_path / "work" / "sfm.json").read_text())
    assert summary["images_found"] == 8 and summary["images_readable"] == 7
    assert list(summary["unreadable"]) == ["zz_broken.jpg"]
    assert summary["registered"] == 6
    assert summary["unregistered"] == ["zz_blank.png"]
    assert "not registered: zz_blank.png" in caplog.text and "zz_broken.jpg" in caplog.text


def test_sequential_matching_and_a_smaller_image_size(synthetic, tmp_path):
    # The views are in capture order around the half ring, as the sequential matcher assumes.
    project = run_sfm(synthetic["images"], tmp_path / "work", matcher="sequential", max_image_size=200,
                      num_threads=2, progress=False)
    summary = json.loads((tmp_path / "work" / "sfm.json").read_text())
    assert summary["registered"] == NUM_VIEWS and summary["options"]["matcher"] == "sequential"
    sizes = {cv2.imread(str(path)).shape[:2] for path in (project / "images").iterdir()}
    assert sizes and all(max(size) <= 200 for size in sizes)


# --- photos to an MVSNet-layout scene -----------------------------------------------------------
def test_images_to_scene_gives_cameras_and_depth_ranges_of_the_true_scene(synthetic, tmp_path):
    scene_dir = images_to_scene(synthetic["images"], tmp_path / "scene", work_dir=synthetic["work"],
                                depth_num=64, resume=True, progress=False)
    scene = load_scene(scene_dir)
    names = dict(line.split() for line in (scene_dir / "image_names.txt").read_text().splitlines())
    truth = {view_id: int(Path(names[f"{view_id:08d}"]).stem) for view_id in scene.views}
    assert sorted(truth.values()) == list(range(NUM_VIEWS))
    ids = sorted(scene.views)
    estimated = np.array([scene.views[i].cam.center for i in ids])
    true_cams = [synthetic["scene"].cameras[truth[i]] for i in ids]
    scale, rot, trans = similarity_align(estimated, np.array([cam.center for cam in true_cams]))

    u, v = np.meshgrid(np.arange(8, WIDTH, 16), np.arange(8, HEIGHT, 16))
    grid = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)
    for view_id, true_cam in zip(ids, true_cams):
        cam = scene.views[view_id].cam
        true_depth = synthetic["depths"][truth[view_id]]
        # The depth range, brought to true units, brackets every true depth of the view, and is not
        # vacuously wide.
        near, far = scale * cam.depth_min, scale * cam.resolved_depth_max()
        assert cam.depth_num == 64
        assert near < true_depth.min() and far > true_depth.max(), (view_id, near, far)
        assert far - near < 2.5 * (true_depth.max() - true_depth.min())
        # True surface points seen by this view project, through the converted camera, where the true
        # camera puts them, up to the crop of the undistortion (the principal point stays centred).
        points = true_cam.unproject(grid, true_depth[grid[:, 1].astype(int), grid[:, 0].astype(int)])
        in_sfm_frame = (points - trans) @ rot / scale
        pixels, depth = cam.project(in_sfm_frame)
        width, height = scene.views[view_id].size
        crop = np.array([(WIDTH - width) / 2, (HEIGHT - height) / 2])
        error = np.linalg.norm(pixels - (grid - crop), axis=1)
        assert np.median(error) < 1.0 and np.quantile(error, 0.95) < 2.0, (view_id, np.median(error))
        np.testing.assert_allclose(scale * depth, true_cam.project(points)[1], rtol=0.01)
    # Every view has sources, best first.
    for view_id in ids:
        scores = [score for _, score in scene.pairs[view_id]]
        assert scores and scores == sorted(scores, reverse=True)

    # A finished conversion is reused on resume, not redone.
    stamp = (scene_dir / "pair.txt").stat().st_mtime_ns
    assert images_to_scene(synthetic["images"], scene_dir, work_dir=synthetic["work"], resume=True,
                           progress=False) == scene_dir
    assert (scene_dir / "pair.txt").stat().st_mtime_ns == stamp


# --- bad input --------------------------------------------------------------------------------
def _write_noise_images(folder: Path, count: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for i in range(count):  # independent noise: features, but nothing in common between the images
        cv2.imwrite(str(folder / f"{i}.png"), (rng.random((128, 160, 3)) * 255).astype(np.uint8))


def test_too_few_images_is_an_input_error(tmp_path):
    _write_noise_images(tmp_path, 2)
    (tmp_path / ".00000003.png").write_bytes((tmp_path / "0.png").read_bytes())  # a hidden temp file
    with pytest.raises(InputError, match="at least 3 images, found 2") as err:
        run_sfm(tmp_path, tmp_path / "work", progress=False)
    assert err.value.path == str(tmp_path)
    assert not (tmp_path / "work").exists()


def test_unreadable_images_are_an_input_error(tmp_path):
    for name in ("a.jpg", "b.png", "c.png"):
        (tmp_path / name).write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="none of the 3 image files could be read"):
        run_sfm(tmp_path, tmp_path / "work", progress=False)
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="only 1 of 4 could be read"):
        run_sfm(tmp_path, tmp_path / "work", progress=False)


def test_missing_folder_and_unknown_options_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="missing"):
        run_sfm(tmp_path / "nowhere", tmp_path / "work", progress=False)
    with pytest.raises(InputError, match="unknown matcher"):
        run_sfm(tmp_path, tmp_path / "work", matcher="vocabtree", progress=False)
    with pytest.raises(InputError, match="unknown camera model"):
        run_sfm(tmp_path, tmp_path / "work", camera_model="FISHEYE", progress=False)
    with pytest.raises(InputError, match="max_image_size must be at least 64"):
        run_sfm(tmp_path, tmp_path / "work", max_image_size=10, progress=False)


def test_missing_pycolmap_says_which_extra_to_install(tmp_path, monkeypatch):
    _write_noise_images(tmp_path, 3)
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap now raises ImportError
    with pytest.raises(InputError, match=r"pip install 'm3vsnet\[sfm\]'"):
        run_sfm(tmp_path, tmp_path / "work", progress=False)


@needs_pycolmap
def test_unrelated_images_register_too_few(tmp_path):
    _write_noise_images(tmp_path, 4)
    with pytest.raises(InputError, match="registered 0 of 4 images"):
        run_sfm(tmp_path, tmp_path / "work", num_threads=2, progress=False)


# --- the project's synthetic scene ------------------------------------------------------------
@needs_pycolmap
def test_sfm_on_the_project_synthetic_scene(tmp_path):
    from m3vsnet.runtime import synthetic as synthetic_module
    from m3vsnet.runtime.formats.camfile import read_cam
    from m3vsnet.runtime.formats.pfm import read_pfm
    from m3vsnet.runtime.layouts.colmap import read_model
    from plyfile import PlyData
    from scipy.spatial import cKDTree

    truth = synthetic_module.make_synthetic_scene(tmp_path / "truth", seed=1, kind="object", width=320,
                                                  height=256, num_views=NUM_VIEWS)
    photos = tmp_path / "photos"
    shutil.copytree(truth / "images", photos)  # the images alone: cameras withheld
    scene_dir = images_to_scene(photos, tmp_path / "scene", num_threads=2, depth_num=48, progress=False)
    summary = json.loads((scene_dir / "sfm" / "sfm.json").read_text())
    assert summary["registered"] == NUM_VIEWS

    scene = load_scene(scene_dir)
    names = dict(line.split() for line in (scene_dir / "image_names.txt").read_text().splitlines())
    ids = sorted(scene.views)
    stems = [Path(names[f"{i:08d}"]).stem for i in ids]
    true_cams = [read_cam(truth / "cams" / f"{stem}_cam.txt") for stem in stems]
    estimated = np.array([scene.views[i].cam.center for i in ids])
    true_centres = np.array([cam.center for cam in true_cams])
    scale, rot, trans = similarity_align(estimated, true_centres)
    baseline = np.linalg.norm(np.diff(true_centres, axis=0), axis=1).mean()
    assert np.linalg.norm(scale * estimated @ rot.T + trans - true_centres, axis=1).max() < 0.1 * baseline

    # Shape: the sparse cloud, aligned, lies on the ground-truth surface samples (1 mm apart) to a
    # few percent of the viewing distance (~700 mm).
    vertex = PlyData.read(str(truth / "gt" / "points.ply"))["vertex"]
    gt_points = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1).astype(np.float64)
    sparse = read_model(scene_dir / "sfm" / "dense").points.xyz
    distance, _ = cKDTree(gt_points).query(scale * sparse @ rot.T + trans)
    assert len(sparse) > 500 and np.median(distance) < 35.0, np.median(distance)

    for view_id, stem in zip(ids, stems):
        true_depth = read_pfm(truth / "gt" / "depth" / f"{stem}.pfm")
        seen = true_depth[true_depth > 0]
        cam = scene.views[view_id].cam
        assert scale * cam.depth_min < seen.min() and scale * cam.resolved_depth_max() > seen.max(), view_id
