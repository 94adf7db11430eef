"""report.html: the embedded data round-trips, the page needs no network, fuse writes it, and headless
Chromium draws the cloud (and the mesh) in the page's WebGL view (skipped where no browser exists)."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from browser import find_browser, screenshot
from conftest_fusion import write_analytic_run

from m3vsnet.cli import main
from m3vsnet.fusion.fuse import fuse_and_write
from m3vsnet.fusion.options import FusionOptions
from m3vsnet.fusion.report import viewer_data, write_run_report
from m3vsnet.runtime.formats.ply import read_ply

#: The viewer's background (the page's clear colour, RGB).
BACKGROUND = np.array([27, 29, 34])


def page_data(page: Path) -> dict:
    text = page.read_text()
    return json.loads(text.split('id="m3v-data">')[1].split("</script>")[0].replace("<\\/", "</"))


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    root = write_analytic_run(tmp_path_factory.mktemp("report") / "run", num_views=6, depth_size=(96, 72),
                              num_sources=4, noise_std=0.3, seed=5, gt_points=False).root
    fuse_and_write(root, FusionOptions(geo_views=2), progress=False)
    return root


def test_the_page_embeds_the_cloud_compactly_and_loads_nothing_from_the_network(run):
    page = write_run_report(run, extra={"metrics": {"cloud": {"accuracy": 0.25}}})
    text = page.read_text()
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:)?//", text) and "http://" not in text \
        and "https://" not in text
    data = page_data(page)
    cloud = read_ply(run / "points.ply")
    assert data["cloud"]["count"] == len(cloud) and data["mesh"] is None
    quantised = np.frombuffer(base64.b64decode(data["cloud"]["positions"]), "<u2").reshape(-1, 3)
    lo, span = np.array(data["bounds"]["lo"]), np.array(data["bounds"]["span"])
    np.testing.assert_allclose(lo + quantised / 65535.0 * span, cloud.points, atol=float(span.max()) / 65535)
    colors = np.frombuffer(base64.b64decode(data["cloud"]["colors"]), np.uint8).reshape(-1, 3)
    np.testing.assert_array_equal(colors, cloud.colors)
    assert "accuracy" in text and "0.25" in text
    assert text.count("data:image/png;base64,") == 1  # fusion's rendering (this run has no depth previews)
    # The scene's up (world z here) comes from the cameras.
    assert data["frame"]["up"][2] > 0.95


def test_a_large_cloud_is_thinned_for_the_view_and_the_page_says_so(run):
    cloud = read_ply(run / "points.ply")
    data = viewer_data(cloud, max_points=1000)
    assert data["cloud"]["count"] == 1000
    assert any(f"1,000 of the cloud's {len(cloud):,} points" in note for note in data["notes"])


def test_fuse_writes_the_report_with_its_settings(run, capsys):
    assert main(["fuse", str(run), "--geo-views", "2", "--quiet", "--no-preview"]) == 0
    assert "report ->" in capsys.readouterr().out
    text = (run / "report.html").read_text()
    assert "Fusion settings and counts" in text and "geo_views" in text
    assert page_data(run / "report.html")["cloud"]["count"] == len(read_ply(run / "points.ply"))


def test_the_report_needs_neither_open3d_nor_trimesh(run):
    from torchless import run_cli_without_modules

    (run / "report.html").unlink(missing_ok=True)
    result = run_cli_without_modules(("open3d", "trimesh"), "fuse", str(run), "--geo-views", "2", "--quiet")
    assert result.returncode == 0, result.stderr
    assert page_data(run / "report.html")["cloud"]["count"] > 0


def test_a_large_mesh_is_decimated_for_the_view_and_the_page_says_so(run):
    pytest.importorskip("open3d")
    from m3vsnet.fusion.mesh import MeshOptions, mesh_cloud

    cloud = read_ply(run / "points.ply")
    mesh = mesh_cloud(cloud, MeshOptions(depth=6))
    data = viewer_data(cloud, mesh, max_faces=1000)
    assert data["mesh"]["count"] <= 1000 < len(mesh.faces)
    assert any("decimated" in note for note in data["notes"])


browser = find_browser()
needs_browser = pytest.mark.skipif(browser is None, reason="no Chromium (apt-get install chromium)")


def foreground(image: np.ndarray) -> np.ndarray:
    """Pixels of the view that are not its background."""
    return np.abs(image.astype(int) - BACKGROUND).sum(axis=-1) > 24


@needs_browser
def test_chromium_shows_the_cloud_in_the_report_and_another_angle_differs(run, tmp_path):
    page = write_run_report(run)
    shots = {}
    for name, fragment in (("front", "full&yaw=0&size=3"), ("side", "full&yaw=90&size=3"),
                           ("height", "full&yaw=0&size=3&color=height")):
        path = screenshot(page, tmp_path / f"{name}.png", fragment, size=(480, 360), browser=browser)
        shots[name] = cv2.imread(str(path))[..., ::-1]
    front = shots["front"]
    seen = foreground(front)
    assert 0.05 < seen.mean() < 0.95, seen.mean()  # the cloud covers part of the view, not none, not all
    # The points' own colours: many distinct, saturated colours (the texture), not one flat colour.
    pixels = front[seen]
    assert len(np.unique(pixels // 32, axis=0)) > 40
    assert np.mean(pixels.max(axis=1).astype(int) - pixels.min(axis=1)) > 40
    # The view from 90 degrees around is another picture, with the cloud still in it.
    side = shots["side"]
    assert 0.05 < foreground(side).mean() < 0.95
    union = seen | foreground(side)
    assert np.mean((np.abs(side.astype(int) - front).sum(axis=-1) > 60)[union]) > 0.4
    # Colouring by height changes the colours, not the silhouette.
    height = shots["height"]
    assert np.mean(foreground(height) == seen) > 0.97
    assert np.mean(np.abs(height.astype(int) - front).sum(axis=-1)[seen] > 60) > 0.5


@needs_browser
def test_chromium_shows_the_mesh_shaded(run, tmp_path):
    from m3vsnet.fusion.mesh import MeshOptions, mesh_cloud, run_views

    pytest.importorskip("open3d")
    mesh = mesh_cloud(read_ply(run / "points.ply"), MeshOptions(depth=6), run_views(run))
    page = write_run_report(run, mesh=mesh, extra={"mesh": mesh.stats})
    assert page_data(page)["mesh"]["count"] == len(mesh.faces)
    path = screenshot(page, tmp_path / "mesh.png", "full&show=mesh&color=grey", size=(480, 360), browser=browser)
    image = cv2.imread(str(path))[..., ::-1].astype(int)
    seen = foreground(image)
    assert seen.mean() > 0.1
    surface = image[seen]
    assert np.mean(surface.max(axis=1) - surface.min(axis=1) < 8) > 0.95  # grey
    assert np.std(surface.mean(axis=1)) > 10  # shaded by the surface's orientation, not flat
