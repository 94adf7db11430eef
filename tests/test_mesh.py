"""``m3vsnet mesh`` and fusion/mesh.py on real geometry: the sphere resting on a plane of
tests/conftest_fusion.py (exact depth maps with noise, fused by the project's fusion), and a closed
sphere seen from all around.  Checked against the analytic surfaces."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from conftest_fusion import GROUND_HALF_SIZE, SPHERE_CENTER, SPHERE_RADIUS, write_analytic_run
from torchless import run_cli_without_modules

from m3vsnet.cli import main
from m3vsnet.fusion.fuse import fuse_and_write
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.runtime.formats.ply import PointCloud, read_ply

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("open3d")

from m3vsnet.fusion.mesh import (Mesh, MeshOptions, mesh_cloud, orient_normals, point_spacing,  # noqa: E402
                                 read_mesh, run_views, write_mesh)

DEPTH = 7  # 2^7 cells across the 240 mm plane: about 2 mm, enough here and quick


def true_distance(points: np.ndarray) -> np.ndarray:
    """Distance of points to the true surfaces: the sphere and the square plane z = 0."""
    points = np.asarray(points, dtype=np.float64)
    sphere = np.abs(np.linalg.norm(points - SPHERE_CENTER, axis=1) - SPHERE_RADIUS)
    outside = np.maximum(np.abs(points[:, :2]) - GROUND_HALF_SIZE, 0.0)
    plane = np.sqrt(points[:, 2] ** 2 + (outside ** 2).sum(axis=1))
    return np.minimum(sphere, plane)


def true_normals(points: np.ndarray) -> np.ndarray:
    """Outward normals of the true surface nearest each point."""
    points = np.asarray(points, dtype=np.float64)
    on_sphere = (np.abs(np.linalg.norm(points - SPHERE_CENTER, axis=1) - SPHERE_RADIUS) < np.abs(points[:, 2]))
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    radial = points[on_sphere] - SPHERE_CENTER
    normals[on_sphere] = radial / np.linalg.norm(radial, axis=1, keepdims=True)
    return normals


def boundary_vertices(mesh: Mesh) -> np.ndarray:
    """Vertices on edges that only one triangle uses."""
    faces = mesh.faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() <= 2, "non-manifold edges"
    return mesh.vertices[np.unique(unique[counts == 1])]


def mesh_distance(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """Exact distance of points to a mesh (open3d's raycasting scene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy()


def surface_samples(mesh: Mesh, count: int = 20000) -> np.ndarray:
    return np.asarray(trimesh.sample.sample_surface(mesh.to_trimesh(), count, seed=0)[0])


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    root = write_analytic_run(tmp_path_factory.mktemp("mesh") / "run", num_views=8, num_sources=6,
                              noise_std=0.3, seed=3).root
    fuse_and_write(root, FusionOptions(geo_views=2), progress=False, preview=False)
    return root


@pytest.fixture(scope="module")
def meshes(run):
    cloud, views = read_ply(run / "points.ply"), run_views(run)
    trimmed = mesh_cloud(cloud, MeshOptions(depth=DEPTH), views)
    untrimmed = mesh_cloud(cloud, MeshOptions(depth=DEPTH, trim=0.0, max_gap=0.0), views)
    return cloud, trimmed, untrimmed


def test_the_mesh_lies_on_the_true_surface_and_is_closed_where_the_sphere_was_seen(meshes):
    cloud, mesh, _ = meshes
    distance = true_distance(surface_samples(mesh))
    assert np.mean(distance) < 0.4 and np.quantile(distance, 0.99) < 4.0, (np.mean(distance), np.quantile(distance, 0.99))
    assert mesh.colors is not None and mesh.colors.std() > 20  # the points' colours carried onto the surface
    # Completeness: the mesh passes through the fused points.
    assert np.quantile(mesh_distance(mesh, cloud.points), 0.99) < 1.5
    # No hole where the sphere was seen: every boundary edge is at the plane's rim, in the plane's
    # occluded ring around the sphere's foot, or on the sphere's hidden underside.
    edge = boundary_vertices(mesh)
    on_top = (np.linalg.norm(edge - SPHERE_CENTER, axis=1) < SPHERE_RADIUS + 10) & (edge[:, 2] > SPHERE_CENTER[2] + 15)
    assert not on_top.any(), edge[on_top][:5]


def test_a_closed_object_seen_from_all_sides_gives_a_watertight_mesh():
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(30000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radius = 50.0
    points = radius * directions + rng.normal(0.0, 0.2, directions.shape)
    mesh = mesh_cloud(PointCloud(points, directions, np.full((len(points), 3), 180)), MeshOptions(depth=6))
    surface = mesh.to_trimesh()
    assert surface.is_watertight and surface.is_winding_consistent
    assert abs(surface.volume / (4 / 3 * np.pi * radius ** 3) - 1) < 0.02
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - radius).max() < 1.5


def test_trimming_removes_the_surface_no_point_supports(meshes):
    cloud, trimmed, untrimmed = meshes
    from scipy.spatial import cKDTree

    tree = cKDTree(cloud.points)
    gap = 4 * point_spacing(cloud.points)
    far_before = tree.query(surface_samples(untrimmed))[0] > gap
    far_after = tree.query(surface_samples(trimmed))[0] > gap
    # Poisson closes the open scene with a bubble under the plane and around the unseen parts.
    assert far_before.mean() > 0.05 and np.mean(true_distance(surface_samples(untrimmed)) > 5) > 0.05
    assert far_after.mean() < 0.005 and np.mean(true_distance(surface_samples(trimmed)) > 5) < 0.01
    assert trimmed.stats["trimmed_vertices"] > 0 and untrimmed.stats["trimmed_vertices"] == 0


def test_normals_are_turned_toward_the_cameras_that_saw_each_point(run, meshes):
    cloud = meshes[0]
    views = run_views(run)
    truth = true_normals(cloud.points)
    assert np.mean(np.einsum("ij,ij->i", cloud.normals, truth) > 0) > 0.99  # fusion's own normals face the cameras
    scrambled = cloud.normals.copy()
    flipped = np.random.default_rng(1).random(len(scrambled)) < 0.5
    scrambled[flipped] *= -1
    oriented, counts = orient_normals(cloud.points, scrambled, views)
    assert np.mean(np.einsum("ij,ij->i", oriented, truth) > 0) > 0.99
    assert counts["normals_flipped"] > 0.45 * len(cloud) and counts["points_seen_by_no_view"] < 0.01 * len(cloud)
    # A cloud fused without normals: open3d estimates them, the cameras orient them.
    bare = mesh_cloud(PointCloud(cloud.points, None, cloud.colors), MeshOptions(depth=6), views)
    assert bare.stats["normals"].startswith("estimated")
    assert np.mean(true_distance(surface_samples(bare)) < 2.0) > 0.95


def test_a_cloud_above_the_limit_is_thinned_first_and_says_so(run, caplog):
    cloud = read_ply(run / "points.ply")
    with caplog.at_level(logging.WARNING, logger="m3vsnet"):
        mesh = mesh_cloud(cloud, MeshOptions(depth=6, max_points=10000), run_views(run))
    assert mesh.stats["points"] <= 10000 < len(cloud) and mesh.stats["thinned_voxel"] > 0
    assert "above the meshing limit" in caplog.text
    assert np.mean(true_distance(surface_samples(mesh)) < 2.0) > 0.97


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_files_round_trip_through_trimesh_with_their_colours(meshes, tmp_path, suffix):
    mesh = meshes[1]
    path = tmp_path / f"mesh{suffix}"
    write_mesh(path, mesh)
    loaded = trimesh.load(path, force="mesh", process=False)
    assert len(loaded.faces) == len(mesh.faces)
    # Same triangles (vertex order may change in a format's writer): compare the corner coordinates.
    corners = np.sort(np.asarray(loaded.vertices)[loaded.faces].reshape(-1, 9), axis=0)
    np.testing.assert_allclose(corners, np.sort(mesh.vertices[mesh.faces].reshape(-1, 9), axis=0), atol=1e-3)
    back = read_mesh(path)
    assert back.colors is not None
    order = np.lexsort(back.vertices.T)
    expected = np.lexsort(mesh.vertices.T)
    np.testing.assert_allclose(back.vertices[order], mesh.vertices[expected], atol=1e-3)
    assert np.abs(back.colors[order].astype(int) - mesh.colors[expected].astype(int)).max() <= 1


def test_mesh_command_writes_the_mesh_a_rendering_and_the_report(run, tmp_path, capsys):
    out = tmp_path / "surface.glb"
    assert main(["mesh", str(run), "--depth", "6", "--decimate", "5000", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "report ->" in printed
    surface = read_mesh(out)
    assert 4000 <= len(surface.faces) <= 5000
    assert (run / "preview" / "mesh.png").is_file()
    page = (run / "report.html").read_text()
    data = json.loads(page.split('id="m3v-data">')[1].split("</script>")[0])
    assert data["mesh"]["count"] == len(surface.faces)


def test_evaluate_scores_a_mesh_by_points_sampled_on_its_surface(run, meshes, tmp_path):
    mesh = meshes[1]
    write_mesh(tmp_path / "mesh.ply", mesh)
    assert main(["evaluate", "--cloud", str(tmp_path / "mesh.ply"), "--gt-cloud", str(run / "gt" / "points.ply"),
                 "--spacing", "0", "--sample-spacing", "1", "--threshold", "1", "--json", str(tmp_path / "m.json")]) == 0
    scores = json.loads((tmp_path / "m.json").read_text())
    area = mesh.to_trimesh().area
    assert scores["mesh"]["triangles"] == len(mesh.faces)
    assert scores["mesh"]["samples"] == scores["dtu"]["reconstruction_points"] == pytest.approx(area, rel=0.01)
    assert scores["dtu"]["accuracy"] < 0.5 and scores["dtu"]["completeness"] < 1.0
    assert scores["tanks"]["precision"] > 0.9 and scores["tanks"]["recall"] > 0.85


@pytest.mark.parametrize("args, message", [
    (["--depth", "20"], "argument --depth: must be in 4..14"),
    (["--trim", "1.5"], "argument --trim: must be in [0, 1)"),
    (["--out", "mesh.xyz"], "unknown mesh format '.xyz'"),
])
def test_bad_mesh_options_fail_with_one_line(run, tmp_path, capsys, args, message):
    args = [a if a != "mesh.xyz" else str(tmp_path / a) for a in args]
    assert main(["mesh", str(run), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_folder_without_a_fused_cloud_fails_with_one_line(tmp_path, capsys):
    assert main(["mesh", str(tmp_path)]) == 2
    assert "points.ply: no fused cloud; run m3vsnet fuse first" in capsys.readouterr().err


def test_without_the_mesh_extra_one_line_says_what_to_install(run):
    for args in (("mesh", str(run)), ("reconstruct", str(run), "--mesh")):  # reconstruct: before any work
        result = run_cli_without_modules(("open3d", "trimesh"), *args)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "pip install 'm3vsnet[mesh]'" in lines[0], lines
