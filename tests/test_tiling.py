"""The runtime's staged path: the cost volume against grid_sample, tiles against the whole map.

* :func:`variance_volume` equals a plain float64 reference and the network's own ``grid_sample`` warp, including
  taps off the map and planes behind a source camera; its fused Numba kernel and its NumPy path (sparse bilinear
  products, per-plane accumulation) give the same volume bit for bit;
* tiles partition the depth map and their windows keep the U-Net's grid; in their snake order each window's
  volume, the shared strip moved from the last one and only the rest computed, equals a fresh one bit for bit;
* the bundled model in tiles equals the bundled model untiled (synthetic scene and a crop of the real
  full-resolution DTU scan at its own scale), and the tile follows ``--max-memory``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from torchless import run_cli_without_torch

from m3vsnet.runtime.engine import tiling
from m3vsnet.runtime.engine.costvolume import MIN_CAMERA_DEPTH, SourceFeatures, Window, variance_volume
from m3vsnet.runtime.engine.estimator import DepthEstimator
from m3vsnet.runtime.engine.inputs import network_inputs
from m3vsnet.runtime.engine.memory import GIB, MAX_DEFAULT_WORK, choose_tile, default_tile, estimate_view_memory, tile_work
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH, DepthModel
from m3vsnet.runtime.engine.tiling import (DEFAULT_MARGIN, order_tiles, plan_tiles, tile_volumes, volume_work,
                                           window_size, window_step)
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.runtime.geometry.cameras import crop_camera
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.synthetic import make_synthetic_scene

#: The exact path (fp32 onnxruntime) for the parity checks: ``auto`` may pick bf16 on this CPU.
EXACT = {"backend": "onnxruntime", "precision": "fp32"}
EXACT_FLAGS = ("--backend", "onnxruntime", "--precision", "fp32")


def reference_volume(ref_features: np.ndarray, src_features: list[np.ndarray], proj_matrices: np.ndarray,
                     depth_values: np.ndarray) -> np.ndarray:
    """The variance volume ``(1, C, D, h, w)`` computed the plain way (float64, every plane of every
    source warped for the whole map first, explicit bounds tests per tap)."""
    channels, height, width = ref_features.shape
    depth_values = np.asarray(depth_values, np.float64).reshape(-1)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    warped_all = []
    for features, proj in zip(src_features, np.asarray(proj_matrices, np.float64).reshape(-1, 4, 4)):
        features = np.asarray(features, np.float64)
        planes = []
        for depth in depth_values:
            points = proj[:3, :3] @ pixels * depth + proj[:3, 3:4]
            z = points[2]
            ok = z > MIN_CAMERA_DEPTH
            x = np.where(ok, points[0] / np.where(ok, z, 1), -10)
            y = np.where(ok, points[1] / np.where(ok, z, 1), -10)
            x0, y0 = np.floor(x), np.floor(y)
            sample = np.zeros((channels, x.size))
            for dx in (0, 1):
                for dy in (0, 1):
                    xi, yi = x0 + dx, y0 + dy
                    weight = (1 - np.abs(x - xi)) * (1 - np.abs(y - yi))
                    inside = (xi >= 0) & (xi <= width - 1) & (yi >= 0) & (yi <= height - 1)
                    xi_c = np.clip(xi, 0, width - 1).astype(int)
                    yi_c = np.clip(yi, 0, height - 1).astype(int)
                    sample += features[:, yi_c, xi_c] * np.where(inside, weight, 0)
            planes.append(sample.reshape(channels, height, width))
        warped_all.append(np.stack(planes, axis=1))
    ref = np.asarray(ref_features, np.float64)[:, None]
    stack = [np.broadcast_to(ref, warped_all[0].shape)] + warped_all
    mean = sum(stack) / len(stack)
    mean_sq = sum(f * f for f in stack) / len(stack)
    return (mean_sq - mean * mean)[None].astype(np.float32)


def rig_inputs(width=160, height=128, depth_num=24, seed=2):
    """Real cameras of a synthetic scene (reference + 2 sources) and random 32-channel feature maps."""
    from m3vsnet.export.onnx_export import synthetic_views

    images, cams = synthetic_views(width, height, 3, seed=seed)
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(depth_num), (0.5,) * 3, (0.25,) * 3)
    rng = np.random.default_rng(seed)
    features = rng.standard_normal((3, 32, height // 4, width // 4)).astype(np.float32)
    return features, feeds["proj_matrices"][0], feeds["depth_values"][0]


def test_variance_volume_matches_the_reference_and_grid_sample():
    torch = pytest.importorskip("torch")
    from m3vsnet.training.geometry import homography_warp

    features, proj, depth_values = rig_inputs()
    # a third source whose camera sits between the planes: the nearer planes lie behind it
    behind = proj[0].copy()
    behind[2, 3] -= float(depth_values[len(depth_values) // 2]) * behind[2, 2]
    proj3 = np.concatenate([proj, behind[None]])
    feats3 = np.concatenate([features, features[1:2] * 0.5])
    fast = variance_volume(feats3[0], list(feats3[1:]), proj3, depth_values)
    assert fast.shape == (len(depth_values), 32, 40, 32)            # depth-major, channels last
    fast = fast.transpose(3, 0, 1, 2)[None]
    reference = reference_volume(feats3[0], list(feats3[1:]), proj3, depth_values)
    assert np.max(np.abs(fast - reference)) < 1e-4 * np.max(np.abs(reference))

    f = torch.from_numpy(feats3)
    d = len(depth_values)
    warped = homography_warp(f[1:], torch.from_numpy(proj3), torch.from_numpy(depth_values)[None].expand(3, d))
    stack = torch.cat([f[:1, :, None].expand(1, 32, d, 32, 40), warped])
    expected = ((stack * stack).mean(0) - stack.mean(0) ** 2).numpy()
    assert np.max(np.abs(fast[0] - expected)) < 1e-4 * np.max(np.abs(expected))
    # the scene really has off-map taps and planes behind the third camera
    assert np.mean(warped[2].numpy() == 0) > 0.2 and np.mean(warped[0].numpy() == 0) > 0.01


def test_windows_and_threads_give_the_same_volume():
    features, proj, depth_values = rig_inputs()
    sources = [SourceFeatures(f) for f in features[1:]]
    whole = variance_volume(features[0], sources, proj, depth_values)
    window = Window(8, 16, 24, 8)
    part = variance_volume(features[0], sources, proj, depth_values, window, threads=2)
    rows, cols = window.slices
    np.testing.assert_array_equal(part, whole[:, rows, cols])
    with pytest.raises(ValueError, match="source feature maps"):
        variance_volume(features[0], sources, proj[:1], depth_values)


def test_the_direct_csr_kernel_gives_the_public_products_volume_bit_for_bit(monkeypatch):
    """The NumPy path's volume built by SciPy's CSR kernel called directly into a reused buffer equals the
    one built by ``csr_array @ rows`` (the path before, and the fallback), bit for bit: the same depth."""
    from m3vsnet.runtime.engine import costvolume

    assert costvolume._csr_matvecs() is not None                   # this SciPy has the kernel
    features, proj, depth_values = rig_inputs()
    sources = [SourceFeatures(f) for f in features[1:]]
    direct = variance_volume(features[0], sources, proj, depth_values, threads=2, method="numpy")
    x = np.linspace(-2, 41, 500, dtype=np.float32)
    y = np.linspace(-3, 33, 500, dtype=np.float32)
    public = (sources[0].bilinear(x, y, 0.5) @ sources[0].rows)
    np.testing.assert_array_equal(sources[0].sample(x, y, 0.5, out=np.full_like(public, 7.0)), public)
    monkeypatch.setattr(costvolume, "_csr_matvecs", lambda: None)
    np.testing.assert_array_equal(variance_volume(features[0], sources, proj, depth_values, threads=2,
                                                  method="numpy"), direct)


def test_the_fused_kernel_gives_the_numpy_volume_bit_for_bit():
    """The fused Numba kernel (what ``auto`` runs where Numba is installed) does the NumPy path's float32
    arithmetic in the same order: the same volume bit for bit, on the whole map, on a window written
    into a strided strip of a larger volume, with planes behind a source camera and taps off the map,
    on one thread and on several."""
    from m3vsnet.runtime.engine import warpkernel

    if not warpkernel.available():
        pytest.skip("Numba is not installed (the NumPy path runs)")
    features, proj, depth_values = rig_inputs(depth_num=40)
    behind = proj[0].copy()
    behind[2, 3] -= float(depth_values[len(depth_values) // 2]) * behind[2, 2]
    proj3 = np.concatenate([proj, behind[None]])
    sources = [SourceFeatures(f) for f in np.concatenate([features[1:], features[1:2] * 0.5])]
    numpy_volume = variance_volume(features[0], sources, proj3, depth_values, method="numpy")
    for threads in (1, 3):
        np.testing.assert_array_equal(
            variance_volume(features[0], sources, proj3, depth_values, threads=threads, method="kernel"), numpy_volume)
    window = Window(5, 3, 27, 22)
    larger = np.full((len(depth_values), 30, 35, 32), np.nan, np.float32)
    strip = larger[:, 4:26, 6:33]                                   # not contiguous: rows of 35 pixels
    variance_volume(features[0], sources, proj3, depth_values, window, threads=2, out=strip, method="kernel")
    rows, cols = window.slices
    np.testing.assert_array_equal(strip, numpy_volume[:, rows, cols])
    assert np.isnan(larger[:, :4]).all() and np.isnan(larger[:, :, 33:]).all()   # nothing written outside


def test_the_cost_volume_implementation_can_be_chosen(monkeypatch):
    """``M3VSNET_COST_VOLUME=numpy`` makes ``auto`` take the NumPy path (and the run's network line say so);
    asking for the kernel where it cannot run is one clear error; an unknown method is refused."""
    from m3vsnet.runtime.engine import warpkernel

    features, proj, depth_values = rig_inputs(depth_num=8)
    calls = []
    monkeypatch.setattr(warpkernel, "variance_planes", lambda *args: calls.append(args))
    monkeypatch.setenv(warpkernel.IMPLEMENTATION_VARIABLE, "numpy")
    assert not warpkernel.available()
    variance_volume(features[0], list(features[1:]), proj, depth_values)
    assert calls == []
    with pytest.raises(RuntimeError, match="M3VSNET_COST_VOLUME"):
        variance_volume(features[0], list(features[1:]), proj, depth_values, method="kernel")
    with pytest.raises(ValueError, match="auto, kernel or numpy"):
        variance_volume(features[0], list(features[1:]), proj, depth_values, method="fast")
    model = DepthModel(DEMO_MODEL_PATH, threads=1, **EXACT)
    assert "cost volume float32 NumPy" in model.describe_run()
    monkeypatch.delenv(warpkernel.IMPLEMENTATION_VARIABLE)
    if warpkernel.available():
        variance_volume(features[0], list(features[1:]), proj, depth_values)
        assert len(calls) == 1
        assert "cost volume float32 fused kernel (Numba)" in model.describe_run()


@pytest.mark.parametrize("size", [(40, 32), (100, 74), (8, 8)])
@pytest.mark.parametrize("tile", [8, 16, 50, (24, 16)])
def test_tiles_partition_the_map_and_windows_keep_the_grid(size, tile):
    if size[0] % 8 or size[1] % 8:
        with pytest.raises(ValueError, match="multiple of 8"):
            plan_tiles(*size, tile)
        return
    width, height = size
    covered = np.zeros((height, width), int)
    pieces = plan_tiles(width, height, tile)
    for piece in pieces:
        core, window = piece.core, piece.window
        covered[core.slices] += 1
        assert window.x0 % 8 == 0 and window.y0 % 8 == 0 and window.width % 8 == 0 and window.height % 8 == 0
        assert 0 <= window.x0 and window.x0 + window.width <= width and 0 <= window.y0
        assert window.y0 + window.height <= height
        # at least the margin of context around the core wherever the map has it
        assert core.x0 - window.x0 >= min(DEFAULT_MARGIN, core.x0)
        assert core.y0 - window.y0 >= min(DEFAULT_MARGIN, core.y0)
        assert (window.x0 + window.width) - (core.x0 + core.width) >= min(DEFAULT_MARGIN, width - core.x0 - core.width)
        assert (window.y0 + window.height) - (core.y0 + core.height) >= min(DEFAULT_MARGIN,
                                                                             height - core.y0 - core.height)
    # one window size for all tiles (one window's memory serves them all)
    assert len({(p.window.width, p.window.height) for p in pieces}) == 1
    np.testing.assert_array_equal(covered, 1)
    assert len(plan_tiles(width, height, None)) == 1


@pytest.mark.parametrize("tile, along", [((24, 16), "rows"), ((16, 40), "columns"), ((24, 56), "columns"), (None, "rows")])
def test_moved_volumes_equal_fresh_ones_and_only_strips_are_computed(tile, along, monkeypatch):
    """The snake visits every tile once, each window next to the last; the volume each tile gets (the shared
    strip moved in the buffer, the rest computed) equals the window's fresh volume exactly, and what was
    computed is the first window and then only the fresh strips (volume_work)."""
    features, proj, depth_values = rig_inputs(320, 256, depth_num=6)       # an 80x64 depth map
    sources = [SourceFeatures(f) for f in features[1:]]
    tiles = plan_tiles(80, 64, tile, margin=8)
    order = order_tiles(tiles)
    assert sorted(order, key=lambda t: (t.core.y0, t.core.x0)) == tiles
    assert all(window_step(a.window, b.window) is not None for a, b in zip(order, order[1:]))
    if along == "columns":   # tall windows: down one column, then up the next
        assert order[1].core.x0 == order[0].core.x0 and order[1].core.y0 > order[0].core.y0
    elif len(order) > 1:
        assert order[1].core.y0 == order[0].core.y0 and order[1].core.x0 > order[0].core.x0
    computed = []
    fresh = tiling.variance_volume

    def counting(*args, **kwargs):
        window = args[4]
        computed.append(window.width * window.height)
        return fresh(*args, **kwargs)

    monkeypatch.setattr(tiling, "variance_volume", counting)
    w, h = order[0].window.width, order[0].window.height
    volume = np.full((len(depth_values), h, w, 32), np.nan, np.float32)
    seen = []
    for piece in tile_volumes(features[0], sources, proj, depth_values, order, volume, threads=2):
        np.testing.assert_array_equal(volume, fresh(features[0], sources, proj, depth_values, piece.window))
        seen.append(piece)
    assert seen == order
    assert sum(computed) == round(volume_work(tiles) * 80 * 64)
    if tile is None:
        assert volume_work(tiles) == 1.0
    else:
        windows = len(tiles) * w * h / (80 * 64)
        assert 1.0 <= volume_work(tiles) < windows


def test_the_snake_saves_most_of_the_margins_at_2400x1568():
    """2400x1568 (a 600x392 map) in 2 x 2 and 3 x 2 windows: the head works on 1.33 and 1.56 times the map,
    the cost volume is built for 1.05 and 1.10 times."""
    for tile, head, volume in (((300, 196), 1.33, 1.05), ((200, 196), 1.56, 1.10)):
        tiles = plan_tiles(600, 392, tile)
        assert tile_work(2400, 1568, (tiles[0].core.width, tiles[0].core.height), DEFAULT_MARGIN) == \
            pytest.approx(head, abs=0.01)
        assert volume_work(tiles) == pytest.approx(volume, abs=0.01)


def test_the_tile_follows_the_memory_budget():
    untiled = estimate_view_memory(1600, 1184, 192, 3, staged=True)
    assert choose_tile(1600, 1184, 192, 3, untiled.bytes, DEFAULT_MARGIN) is None
    previous = 0
    for gib in (6.0, 4.0, 3.0, 2.0):
        tile = choose_tile(1600, 1184, 192, 3, int(gib * GIB), DEFAULT_MARGIN)
        assert tile[0] % 8 == 0 and tile[1] % 8 == 0
        window = window_size(400, 296, tile)
        assert estimate_view_memory(1600, 1184, 192, 3, window=window, staged=True).bytes <= gib * GIB
        # a smaller budget never means fewer tiles (less work)
        count = len(plan_tiles(400, 296, tile))
        assert count >= previous
        previous = count
    # the 5 GB target of a full DTU view is met with a few big tiles, far above the smallest
    assert len(plan_tiles(400, 296, choose_tile(1600, 1184, 192, 3, 5 * 10 ** 9, DEFAULT_MARGIN))) <= 8
    with pytest.raises(InputError, match="even in the smallest tiles"):
        choose_tile(1600, 1184, 192, 3, int(0.5 * GIB), DEFAULT_MARGIN)


def test_max_work_takes_the_least_memory_within_it():
    """Of the plans within the work limit the lightest; the least work when none is within it."""
    budget = 12 * GIB
    fastest = choose_tile(2400, 1568, 192, 3, budget, DEFAULT_MARGIN)
    for limit in (1.4, 1.6, 2.0):
        tile = choose_tile(2400, 1568, 192, 3, budget, DEFAULT_MARGIN, max_work=limit)
        work = tile_work(2400, 1568, tile, DEFAULT_MARGIN)
        assert work <= limit
        need = estimate_view_memory(2400, 1568, 192, 3, window=window_size(600, 392, tile), staged=True).bytes
        fastest_need = estimate_view_memory(2400, 1568, 192, 3, window=window_size(600, 392, fastest),
                                            staged=True).bytes
        assert need <= fastest_need
    # no plan within 1.01 in 12 GiB: the least work, as without the limit
    assert choose_tile(2400, 1568, 192, 3, budget, DEFAULT_MARGIN, max_work=1.01) == fastest
    # a view that fits whole stays whole
    assert choose_tile(640, 512, 192, 3, budget, DEFAULT_MARGIN, max_work=MAX_DEFAULT_WORK) is None


def test_the_default_budget_grows_only_against_small_tiles(monkeypatch):
    """Without --max-memory: 4 GiB (half of what is available at most) unless its tiles cost more than
    MAX_DEFAULT_WORK times the untiled work; then more, never past half of what is available."""
    from m3vsnet.runtime.engine import memory
    monkeypatch.setattr(memory, "available_memory", lambda: 32 * GIB)
    assert default_tile(640, 512, 192, 3, DEFAULT_MARGIN) == (None, 4 * GIB)
    tile, budget = default_tile(1600, 1184, 192, 3, DEFAULT_MARGIN)
    assert tile_work(1600, 1184, choose_tile(1600, 1184, 192, 3, 4 * GIB, DEFAULT_MARGIN), DEFAULT_MARGIN) > 2
    assert tile_work(1600, 1184, tile, DEFAULT_MARGIN) <= MAX_DEFAULT_WORK
    assert 4 * GIB < budget <= 16 * GIB
    assert estimate_view_memory(1600, 1184, 192, 3, window=window_size(400, 296, tile), staged=True).bytes <= budget
    monkeypatch.setattr(memory, "available_memory", lambda: 6 * GIB)   # half of it is the cap: tiles as before
    assert default_tile(1600, 1184, 192, 3, DEFAULT_MARGIN) == (
        choose_tile(1600, 1184, 192, 3, 3 * GIB, DEFAULT_MARGIN), 3 * GIB)


@pytest.fixture(scope="module")
def bundled() -> DepthModel:
    model = DepthModel(DEMO_MODEL_PATH, threads=1, **EXACT)
    assert model.has_stages, "the bundled model carries the runtime's stages"
    return model


def max_relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a.astype(np.float64) - b) / np.abs(b)))


def test_tiled_equals_untiled_and_the_whole_graph(bundled, tmp_path):
    scene = load_scene(make_synthetic_scene(tmp_path / "s", seed=21, width=320, height=256, num_views=3))
    ids = [0] + scene.sources(0, 2)
    feeds = network_inputs([read_image(scene.views[i].image_path) for i in ids], [scene.views[i].cam for i in ids],
                           scene.views[0].cam.depth_hypotheses(bundled.info.depth_num), bundled.info.image_mean,
                           bundled.info.image_std)
    whole = bundled.run(**feeds, whole=True)
    untiled = bundled.run(**feeds)
    assert max_relative(untiled["depth"], whole["depth"]) < 1e-4
    for tile in (16, 24, 40):
        tiled = bundled.run(**feeds, tile=tile)
        assert max_relative(tiled["depth"], untiled["depth"]) < 1e-4, tile
        assert np.max(np.abs(tiled["confidence"] - untiled["confidence"])) < 1e-3
    # without the margin the tiles would show: the margin is what makes them exact
    seams = bundled.run(**feeds, tile=16, margin=0)
    assert max_relative(seams["depth"], untiled["depth"]) > 1e-3


def test_tiled_equals_untiled_on_the_full_resolution_dtu_scan(bundled):
    from conftest import shared_path

    scan = load_scene(shared_path("dtu", "scan37_full"))
    ref = scan.view_ids[0]
    ids = [ref] + scan.sources(ref, 2)
    # a 512x384 window of the 1600x1200 images at their own scale (the test's time), cameras cropped
    images, cams = [], []
    for i in ids:
        image = read_image(scan.views[i].image_path)
        images.append(np.ascontiguousarray(image[400:784, 544:1056]))
        cams.append(crop_camera(scan.views[i].cam, 544, 400))
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(bundled.info.depth_num),
                           bundled.info.image_mean, bundled.info.image_std)
    untiled = bundled.run(**feeds)
    tiled = bundled.run(**feeds, tile=48)
    assert max_relative(tiled["depth"], untiled["depth"]) < 1e-3


def test_infer_with_a_small_memory_budget_runs_in_tiles_without_torch(tmp_path):
    scene = make_synthetic_scene(tmp_path / "s", seed=22, width=640, height=512, num_views=3)
    budget = round(estimate_view_memory(640, 512, 48, 3, window=(128, 128), staged=True).bytes / GIB, 4)
    small = run_cli_without_torch("infer", scene, "--model", DEMO_MODEL_PATH, "--out", tmp_path / "tiled",
                                  "--max-memory", str(budget), "--no-progress", "--only", "0", *EXACT_FLAGS)
    assert small.returncode == 0, small.stderr[-2000:]
    summary = json.loads(small.stdout)
    assert summary["tile"] is not None
    assert max(window_size(160, 128, tuple(summary["tile"]))) <= 128
    est = DepthEstimator(DEMO_MODEL_PATH, threads=1, max_memory=budget)
    assert list(est.plan_tile(640, 512, 3)) == summary["tile"]
    whole = run_cli_without_torch("infer", scene, "--model", DEMO_MODEL_PATH, "--out", tmp_path / "whole",
                                  "--no-progress", "--only", "0", *EXACT_FLAGS)
    assert whole.returncode == 0 and json.loads(whole.stdout)["tile"] is None
    depth_tiled = read_pfm(tmp_path / "tiled" / "depth" / "00000000.pfm")
    depth_whole = read_pfm(tmp_path / "whole" / "depth" / "00000000.pfm")
    assert max_relative(depth_tiled, depth_whole) < 1e-4


def test_a_damaged_stage_is_a_clear_error(tmp_path):
    onnx = pytest.importorskip("onnx")
    proto = onnx.load(str(DEMO_MODEL_PATH))
    for entry in proto.metadata_props:
        if entry.key == "stage_head":
            entry.value = entry.value[: len(entry.value) // 2]
    damaged = tmp_path / "damaged.onnx"
    onnx.save(proto, str(damaged))
    with pytest.raises(InputError, match="head stage cannot be loaded") as error:
        DepthModel(damaged)
    assert str(damaged) in str(error.value)


def test_a_head_of_an_earlier_layout_runs_the_whole_graph(tmp_path, caplog):
    """A model whose head stage takes the earlier (1, 32, D, h, w) volume is not fed the new layout: it
    runs as one graph (same depth as the staged path) and says that a new export would tile."""
    onnx = pytest.importorskip("onnx")
    import base64

    from onnx import TensorProto, helper

    from m3vsnet.export.onnx_export import synthetic_views

    proto = onnx.load(str(DEMO_MODEL_PATH))
    dims = ["d", "h", "w"]
    old_head = helper.make_model(helper.make_graph(
        [helper.make_node("ReduceMean", ["variance"], [name], keepdims=0) for name in ("depth", "depth_initial",
                                                                                      "confidence")],
        "old_head",
        [helper.make_tensor_value_info("variance", TensorProto.FLOAT, [1, 32, *dims]),
         helper.make_tensor_value_info("depth_values", TensorProto.FLOAT, [1, "d"])],
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, None) for name in ("depth", "depth_initial",
                                                                                  "confidence")]),
        opset_imports=[helper.make_opsetid("", 13)])
    for entry in proto.metadata_props:
        if entry.key == "stage_head":
            entry.value = base64.b64encode(old_head.SerializeToString()).decode("ascii")
    earlier = tmp_path / "earlier.onnx"
    onnx.save(proto, str(earlier))
    with caplog.at_level("WARNING", logger="m3vsnet"):
        model = DepthModel(earlier, threads=1, **EXACT)
    assert not model.has_stages
    assert "export it again" in caplog.text
    images, cams = synthetic_views(160, 128, 3, seed=4)
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(48), model.info.image_mean, model.info.image_std)
    staged = DepthModel(DEMO_MODEL_PATH, threads=1, **EXACT).run(**feeds)["depth"]
    np.testing.assert_allclose(model.run(**feeds)["depth"], staged, rtol=1e-4)


def test_a_kernel_that_cannot_be_built_leaves_the_numpy_path(monkeypatch, caplog):
    """Numba installed but the kernel not buildable (a broken install): ``auto`` warns once and builds the
    NumPy path's volume; asking for the kernel is an error; the run's network line says NumPy."""
    from m3vsnet.runtime.engine import warpkernel

    features, proj, depth_values = rig_inputs(depth_num=8)
    expected = variance_volume(features[0], list(features[1:]), proj, depth_values, method="numpy")
    monkeypatch.setattr(warpkernel, "_numba_installed", lambda: True)
    monkeypatch.setattr(warpkernel, "_KERNEL", [])
    monkeypatch.setattr(warpkernel, "_variance_planes", "not a function")   # numba.njit refuses it
    with caplog.at_level("WARNING", logger="m3vsnet"):
        volume = variance_volume(features[0], list(features[1:]), proj, depth_values)
    np.testing.assert_array_equal(volume, expected)
    assert sum("fused kernel is not available" in r.getMessage() for r in caplog.records) == 1
    assert not warpkernel.available()
    with pytest.raises(RuntimeError, match="Numba"):
        variance_volume(features[0], list(features[1:]), proj, depth_values, method="kernel")
    assert "cost volume float32 NumPy" in DepthModel(DEMO_MODEL_PATH, threads=1, **EXACT).describe_run()
