"""Synthetic scenes: exact ground truth, photo-consistency, 1/4 depth, determinism, the CLI.

Every check reads the files a scene wrote (cams, PFM depth, PNG images, PLY) the way other tools
read them, and compares them with geometry computed independently where possible (the implicit
equations of the surfaces listed in gt/scene.json, re-implemented here).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from torchless import run_cli_without_torch

from m3vsnet.cli import main
from m3vsnet.runtime.cli import synth as cli_synth
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.geometry.cameras import depth_map_camera
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.synthetic import (DEPTH_MAX, DEPTH_MIN, DEPTH_NUM, KINDS, SyntheticScene,
                                       make_synthetic_scene, to_uint8)

WIDTH, HEIGHT, VIEWS = 160, 128, 10
SEEDS = {"object": 3, "heightfield": 7, "relief": 11}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    """One written scene of each kind, 10 views of 160x128."""
    root = tmp_path_factory.mktemp("synthetic")
    return {kind: make_synthetic_scene(root / kind, SEEDS[kind], kind, WIDTH, HEIGHT, VIEWS) for kind in KINDS}


def analytic(kind: str) -> SyntheticScene:
    return SyntheticScene.from_seed(SEEDS[kind], kind, VIEWS, aspect=HEIGHT / WIDTH)


def gt_depth(root: Path, view: int, folder: str = "depth") -> np.ndarray:
    return read_pfm(root / "gt" / folder / f"{view:08d}.pfm")


def surface_points(cam, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(N, 2)`` with a surface and their world points ``(N, 3)``."""
    v, u = np.nonzero(depth > 0)
    pixels = np.stack([u, v], axis=1).astype(np.float64)
    return pixels, cam.unproject(pixels, depth[v, u].astype(np.float64))


def bilinear(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """``image`` sampled at ``pixels`` (align_corners convention: integer = pixel centre)."""
    x, y = pixels[:, 0], pixels[:, 1]
    x0 = np.clip(np.floor(x).astype(int), 0, image.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, image.shape[0] - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    img = image.astype(np.float64)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def inside(pixels: np.ndarray, width: int, height: int) -> np.ndarray:
    return (pixels[:, 0] >= 0) & (pixels[:, 0] <= width - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height - 1)


# --- independent implicit equations of the surfaces in scene.json ----------------------------------
def implicit_distance(surface: dict, points: np.ndarray) -> np.ndarray:
    """Distance of points to one surface of scene.json, written from its stated formula."""
    kind = surface["type"]
    if kind == "disc":
        radial = np.hypot(points[:, 0], points[:, 1])
        return np.where(radial <= surface["radius"] + 1e-6, np.abs(points[:, 2]), np.inf)
    if kind == "sphere":
        return np.abs(np.linalg.norm(points - np.array(surface["center"]), axis=1) - surface["radius"])
    if kind == "box":
        c, s = np.cos(surface["yaw_radians"]), np.sin(surface["yaw_radians"])
        rel = points - np.array(surface["center"])
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
        excess = np.abs(local) - np.array(surface["half_size"])
        on_face = np.abs(excess).min(axis=1)                       # distance to the nearest face plane
        within = np.all(excess <= 1e-6, axis=1)                    # ... and within the box
        return np.where(within, on_face, np.inf)
    if kind == "cylinder":
        rel = points - np.array([*surface["center_xy"], 0.0])
        radial = np.hypot(rel[:, 0], rel[:, 1])
        side = np.where((rel[:, 2] >= -1e-6) & (rel[:, 2] <= surface["height"] + 1e-6),
                        np.abs(radial - surface["radius"]), np.inf)
        cap = np.where(radial <= surface["radius"] + 1e-6,
                       np.minimum(np.abs(rel[:, 2]), np.abs(rel[:, 2] - surface["height"])), np.inf)
        return np.minimum(side, cap)
    if kind == "height":
        local = (points - np.array(surface["origin"])) @ np.array(surface["rotation"]).T
        f = np.zeros(len(points))
        for center, q, amp in zip(surface["bump_centers"], surface["bump_precisions"], surface["bump_heights"]):
            d = local[:, :2] - np.array(center)
            f += amp * np.exp(-0.5 * np.einsum("ni,ij,nj->n", d, np.array(q), d))
        return np.abs(local[:, 2] - f)  # vertical distance: an upper bound of the true distance
    raise AssertionError(f"unknown surface type {kind}")


# --- (1) exactness ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_ground_truth_points_lie_on_the_surfaces_of_scene_json(scenes, kind):
    root = scenes[kind]
    info = json.loads((root / "gt" / "scene.json").read_text())
    scene = load_scene(root)
    for view in (0, 4, 9):
        pixels, points = surface_points(scene.views[view].cam, gt_depth(root, view))
        assert len(points) > 0.5 * WIDTH * HEIGHT
        distance = np.min([implicit_distance(s, points) for s in info["surfaces"]], axis=0)
        # float32 depth at ~700 mm is good to ~5e-5 mm; a pixel is ~3.5 mm wide here
        assert distance.max() < 2e-3, (view, distance.max())
        assert analytic(kind).distance(points).max() < 2e-3


@pytest.mark.parametrize("kind", KINDS)
def test_depth_of_one_view_reprojects_exactly_into_the_others(scenes, kind):
    """Unproject view A's depth, project into B: B's surface along that ray is the same point (up to
    the float32 rounding of the stored depth) or, for objects, a surface in front of it (occlusion);
    height fields and reliefs, single-valued under the slope limit, agree everywhere."""
    root = scenes[kind]
    scene = load_scene(root)
    geometry = analytic(kind)
    occluded_total = 0
    for ref in (0, 7):
        ref_cam = scene.views[ref].cam
        depth_a = gt_depth(root, ref)
        pixels_a, points = surface_points(ref_cam, depth_a)
        normals = geometry.cast(ref_cam, pixels_a).normals
        ray_a = points - ref_cam.center
        ray_a /= np.linalg.norm(ray_a, axis=1, keepdims=True)
        # the stored float32 depth is off by up to half an ulp along A's ray; seen from B that moves the
        # surface point by that much times |cos(incidence in A)| / |cos(incidence in B)|
        rounding = 0.5 * np.spacing(depth_a[depth_a > 0]).astype(np.float64) * np.abs(np.sum(normals * ray_a, axis=1))
        for src in scene.sources(ref, 3):
            cam = scene.views[src].cam
            pixels, depth = cam.project(points)
            seen = inside(pixels, WIDTH, HEIGHT)
            assert seen.mean() > 0.3
            traced = geometry.cast(cam, pixels[seen]).depth
            expected = depth[seen]
            ray_b = points[seen] - cam.center
            ray_b /= np.linalg.norm(ray_b, axis=1, keepdims=True)
            cos_b = np.abs(np.sum(normals[seen] * ray_b, axis=1))
            tolerance = 2 * rounding[seen] / np.maximum(cos_b, 1e-6) + 1e-9 * expected
            same = np.abs(traced - expected) <= tolerance
            occluded = (traced > 0) & (traced < expected - tolerance)
            behind = ~(same | occluded)  # B's ray passed the point without meeting it
            assert same.mean() > 0.85
            assert np.median(np.abs(traced - expected)[same] / expected[same]) < 1e-7
            if kind == "object":
                # rounding can push a point just off a rim of a box or cylinder: a handful at most
                assert behind.sum() <= 1e-3 * behind.size
                occluded_total += int(occluded.sum())
                # what hides a point is real geometry
                hits = geometry.cast(cam, pixels[seen][occluded])
                assert geometry.distance(hits.points).max() < 1e-6
            else:
                assert same.all(), np.sort(np.abs(traced - expected)[~same])[-3:]
    if kind == "object":
        assert occluded_total > 0  # objects do hide parts of the ground from some views


@pytest.mark.parametrize("kind", ["heightfield", "relief"])
def test_stored_depth_maps_agree_across_views_without_the_renderer(scenes, kind):
    """From the files alone: view A's points, projected into B, have the depth that B's stored map
    gives there by bilinear interpolation (only the surface's curvature within a pixel differs);
    half a pixel of misregistration would be an order of magnitude worse."""
    root = scenes[kind]
    scene = load_scene(root)
    cam_a = scene.views[0].cam
    _, points = surface_points(cam_a, gt_depth(root, 0))
    for src in scene.sources(0, 2):
        cam_b = scene.views[src].cam
        pixels, depth = cam_b.project(points)
        seen = inside(pixels, WIDTH, HEIGHT) & (pixels[:, 1] <= HEIGHT - 1.5)  # room for the shifted control
        depth_b = gt_depth(root, src)[..., None]
        relative = np.abs(bilinear(depth_b, pixels[seen])[:, 0] - depth[seen]) / depth[seen]
        assert np.median(relative) < 1e-5 and np.percentile(relative, 99) < 2e-4 and relative.max() < 2e-3
        shifted = np.abs(bilinear(depth_b, pixels[seen] + [0.0, 0.5])[:, 0] - depth[seen]) / depth[seen]
        assert np.median(shifted) > 10 * np.median(relative)


# --- (2) photo-consistency -------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_corresponding_pixels_have_the_same_colour(scenes, kind):
    root = scenes[kind]
    scene = load_scene(root)
    geometry = analytic(kind)
    ref = 0
    cam_a = scene.views[ref].cam
    image_a = read_image(scene.views[ref].image_path)
    depth_a = gt_depth(root, ref)
    pixels_a, points = surface_points(cam_a, depth_a)
    hits_a = geometry.cast(cam_a, pixels_a)
    for src in scene.sources(ref, 2):
        cam_b = scene.views[src].cam
        image_b = read_image(scene.views[src].image_path)
        pixels_b, depth_b = cam_b.project(points)
        ok = inside(pixels_b, WIDTH, HEIGHT)
        traced = geometry.cast(cam_b, pixels_b).depth
        ok &= np.abs(traced - depth_b) < 1e-5 * depth_b  # not occluded in B
        # keep correspondences whose 4 bilinear neighbours in B lie on the same smooth face
        corners = np.floor(pixels_b[ok])
        neighbour_normals = [geometry.cast(cam_b, corners + offset).normals for offset in ((0, 0), (1, 0), (0, 1), (1, 1))]
        smooth = np.all([np.einsum("ij,ij->i", n, hits_a.normals[ok]) > np.cos(np.radians(8)) for n in neighbour_normals],
                        axis=0)
        keep = np.nonzero(ok)[0][smooth]
        assert keep.size > 0.3 * len(points)
        colour_a = image_a[pixels_a[keep, 1].astype(int), pixels_a[keep, 0].astype(int)].astype(np.float64)
        error = np.abs(bilinear(image_b, pixels_b[keep]) - colour_a)
        # 8-bit quantisation plus bilinear interpolation of a texture band-limited to ~3 pixels
        assert error.mean() < 2.0 and np.percentile(error, 99) < 12, (error.mean(), np.percentile(error, 99))
        # the check has power: being off by one pixel is several times worse
        shifted = np.abs(bilinear(image_b, pixels_b[keep] + [1.0, 0.0]) - colour_a)
        assert shifted.mean() > 2.5 * error.mean()


@pytest.mark.parametrize("kind", KINDS)
def test_pixel_colour_is_a_function_of_the_surface_point(scenes, kind):
    """Every image pixel is the scene's colour of its exact 3-D point (from the stored depth), the
    same function for every view: exact photo-consistency up to 8-bit rounding."""
    root = scenes[kind]
    scene = load_scene(root)
    geometry = analytic(kind)
    footprint = geometry.footprint(WIDTH)
    for view in (0, 5):
        cam = scene.views[view].cam
        image = read_image(scene.views[view].image_path)
        pixels, points = surface_points(cam, gt_depth(root, view))
        hits = geometry.cast(cam, pixels)
        expected = to_uint8(geometry.shade(points, hits.normals, hits.surface, footprint)).astype(int)
        stored = image[pixels[:, 1].astype(int), pixels[:, 0].astype(int)].astype(int)
        assert np.abs(stored - expected).max() <= 1
        assert np.mean(stored == expected) > 0.99


# --- (3) depth at 1/4 ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_quarter_depth_is_the_geometry_at_the_quarter_camera(scenes, kind):
    root = scenes[kind]
    scene = load_scene(root)
    for view in (0, 3):
        full, quarter = gt_depth(root, view), gt_depth(root, view, "depth_4")
        assert quarter.shape == (HEIGHT // 4, WIDTH // 4)
        # the 1/4 camera's pixel (u, v) is the full camera's pixel (4u, 4v): the same ray
        np.testing.assert_allclose(quarter, full[::4, ::4], rtol=1e-6, atol=0)
        # and it is not a 4x4 average (which differs on slanted surfaces)
        block_mean = full.reshape(HEIGHT // 4, 4, WIDTH // 4, 4).mean(axis=(1, 3))
        assert np.abs(block_mean - quarter).max() > 1e-2
        # sub-pixel positions of the 1/4 camera hit the same surface as the full camera's (4x, 4y)
        cam = scene.views[view].cam
        rng = np.random.default_rng(view)
        sub = rng.uniform([0, 0], [WIDTH // 4 - 1, HEIGHT // 4 - 1], (200, 2))
        geometry = analytic(kind)
        np.testing.assert_allclose(geometry.cast(depth_map_camera(cam), sub).depth,
                                   geometry.cast(cam, 4 * sub).depth, rtol=1e-9)


# --- (4) layout, ranges, determinism ---------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_scene_layout_cameras_pairs_masks_and_points(scenes, kind):
    root = scenes[kind]
    scene = load_scene(root, strict=True)
    assert scene.view_ids == list(range(VIEWS)) and not scene.problems
    for view in scene.views.values():
        assert view.size == (WIDTH, HEIGHT)
        cam = view.cam
        assert (cam.depth_min, cam.depth_num, cam.depth_max) == (DEPTH_MIN, DEPTH_NUM, DEPTH_MAX)
        assert cam.depth_interval == pytest.approx((DEPTH_MAX - DEPTH_MIN) / (DEPTH_NUM - 1))
        assert 1.1 * WIDTH <= cam.intrinsic[0, 0] <= 1.31 * WIDTH
        depth = gt_depth(root, view.id)
        valid = depth > 0
        assert np.all(depth[valid] >= DEPTH_MIN) and np.all(depth[valid] <= DEPTH_MAX)
        mask = read_image(root / "gt" / "masks" / f"{view.id:08d}.png")[..., 0]
        np.testing.assert_array_equal(mask == 255, valid)
        assert set(np.unique(mask)) <= {0, 255}
    centers = {i: v.cam.center for i, v in scene.views.items()}
    axes = {i: v.cam.rotation[2] for i, v in scene.views.items()}
    for ref in scene.view_ids:
        sources = scene.sources(ref)
        assert len(sources) >= 5 and ref not in sources
        scores = [score for _, score in scene.pairs[ref]]
        assert scores == sorted(scores, reverse=True)
        # the best source is a neighbour on the rig: view directions 5..20 degrees apart
        angle = np.degrees(np.arccos(np.clip(axes[ref] @ axes[sources[0]], -1, 1)))
        assert 4.0 < angle < 20.0, (ref, sources[0], angle)
        assert 50 < np.linalg.norm(centers[ref] - centers[sources[0]]) < 250
    ply = PlyData.read(str(root / "gt" / "points.ply"))
    vertex = ply["vertex"]
    assert not ply.text and ply.byte_order == "<"
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    normals = np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], axis=1)
    assert len(points) > 5000
    assert analytic(kind).distance(points).max() < 1e-3
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    info = json.loads((root / "gt" / "scene.json").read_text())
    assert (info["seed"], info["kind"], info["num_views"]) == (SEEDS[kind], kind, VIEWS)
    assert DEPTH_MIN <= info["depth_seen"][0] < info["depth_seen"][1] <= DEPTH_MAX


def test_object_scene_has_background_and_the_others_fill_the_view(scenes):
    masks = {kind: np.mean([gt_depth(scenes[kind], v) > 0 for v in range(VIEWS)]) for kind in KINDS}
    assert masks["heightfield"] == 1.0 and masks["relief"] == 1.0
    assert 0.3 < masks["object"] < 1.0


def test_depths_stay_in_range_for_many_seeds():
    """Every kind, 24 seeds, all views: visible depths within DTU's 425..935 (rendered at 48x40)."""
    for seed in range(24):
        scene = SyntheticScene.from_seed(seed, None, VIEWS, aspect=40 / 48)
        assert scene.kind == KINDS[seed % 3]
        for cam in scene.cameras(48, 40):
            depth = scene.render(cam, 48, 40, colour=False).depth
            seen = depth[depth > 0]
            assert seen.size > 0.3 * depth.size
            assert seen.min() >= DEPTH_MIN and seen.max() <= DEPTH_MAX, (seed, seen.min(), seen.max())


@pytest.mark.parametrize("num_views", [3, 20, 49])
def test_rigs_of_any_size_stay_in_range_with_close_neighbours(num_views):
    for seed in range(3):
        scene = SyntheticScene.from_seed(seed, None, num_views, aspect=0.75)
        cams = scene.cameras(32, 24)
        assert len(cams) == num_views
        for cam in cams:
            depth = scene.render(cam, 32, 24, colour=False).depth
            assert DEPTH_MIN <= depth[depth > 0].min() and depth.max() <= DEPTH_MAX
        axes = np.array([cam.rotation[2] for cam in cams])
        angles = np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1))) + 180 * np.eye(num_views)
        assert np.all(angles.min(axis=1) < 14.0) and angles.min() > 1.0  # no two cameras coincide


def test_same_seed_same_files_other_seed_other_scene(tmp_path):
    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    first = files(make_synthetic_scene(tmp_path / "a", 5, None, 64, 48, 4))
    again = files(make_synthetic_scene(tmp_path / "b", 5, None, 64, 48, 4))
    other = files(make_synthetic_scene(tmp_path / "c", 6, None, 64, 48, 4))
    assert first == again
    assert len(first) == 4 * 5 + 3  # images, cams, depth, depth_4, masks per view; pair, ply, json
    assert first["images/00000000.png"] != other["images/00000000.png"]
    assert first["cams/00000000_cam.txt"] != other["cams/00000000_cam.txt"]
    # rewriting a synthetic scene replaces it, stale views included
    make_synthetic_scene(tmp_path / "a", 5, None, 64, 48, 3)
    assert sorted(p.name for p in (tmp_path / "a" / "images").iterdir()) == [f"{i:08d}.png" for i in range(3)]


def test_rendering_is_independent_of_the_solver_start():
    """The height-field solver's starting guess (coarse-to-fine in render) changes no depth."""
    scene = SyntheticScene.from_seed(2, "relief", 3)
    cam = scene.camera(1, 96, 80)
    u, v = np.meshgrid(np.arange(96.0), np.arange(80.0))
    plain = scene.cast(cam, np.stack([u.ravel(), v.ravel()], axis=1)).depth.reshape(80, 96)
    np.testing.assert_allclose(scene.render(cam, 96, 80, colour=False).depth, plain, rtol=1e-12)


def test_bad_arguments_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="kind"):
        make_synthetic_scene(tmp_path / "x", 0, "banana")
    with pytest.raises(InputError, match="width"):
        make_synthetic_scene(tmp_path / "x", 0, None, 8, 64)
    with pytest.raises(InputError, match="views"):
        make_synthetic_scene(tmp_path / "x", 0, None, 64, 48, 1)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not empty"):
        make_synthetic_scene(tmp_path / "busy", 0, None, 64, 48, 3)
    assert (tmp_path / "busy" / "notes.txt").read_text() == "mine"


# --- (5) command line --------------------------------------------------------------------------------
def test_cli_writes_a_scene(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(["synth", str(out), "--seed", "4", "--kind", "relief", "--width", "96", "--height", "80",
                 "--views", "3"]) == 0
    assert "relief scene, seed 4, 3 views of 96x80" in capsys.readouterr().out
    scene = load_scene(out)
    assert scene.view_ids == [0, 1, 2] and scene.views[0].size == (96, 80)
    assert gt_depth(out, 2, "depth_4").shape == (20, 24)
    assert cli_synth.KINDS == KINDS


@pytest.mark.parametrize("argv, message", [
    (["--width", "5"], "width must be"),
    (["--views", "0"], "number of views"),
])
def test_cli_bad_values_give_one_line_errors(tmp_path, capsys, argv, message):
    assert main(["synth", str(tmp_path / "s"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_cli_rejects_a_file_as_output_and_unknown_kinds(tmp_path, capsys):
    target = tmp_path / "file.txt"
    target.write_text("x")
    assert main(["synth", str(target), "--width", "64", "--height", "48", "--views", "3"]) == 2
    assert str(target) in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "s"), "--kind", "banana"]) == 2
    assert "invalid choice" in capsys.readouterr().err


def test_cli_runs_as_a_torch_free_process(tmp_path):
    """``python -m m3vsnet synth`` in a process where importing torch fails (the base install)."""
    out = tmp_path / "scene"
    result = run_cli_without_torch("synth", out, "--seed", "2", "--width", "64", "--height", "48", "--views", "3")
    assert result.returncode == 0, result.stderr
    assert "relief scene, seed 2" in result.stdout  # KINDS[2 % 3]
    assert load_scene(out).view_ids == [0, 1, 2]
    bad = run_cli_without_torch("synth", out, "--height", "-3")
    assert bad.returncode == 2 and "height must be" in bad.stderr and "Traceback" not in bad.stderr
