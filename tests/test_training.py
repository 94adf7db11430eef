"""Training: datasets (contract dicts), config, checkpoints, the loop (loss and depth error go down),
exact resume, a 2-process DDP run on gloo, and the clear error for missing VGG16 weights.

The training scene is analytic: a textured slanted plane seen by cameras on an arc, rendered
exactly (ray-plane intersection), with exact ground-truth depth at the 1/4 camera.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.images import write_image
from m3vsnet.runtime.formats.pairfile import write_pairs
from m3vsnet.runtime.formats.pfm import write_pfm
from m3vsnet.runtime.geometry.cameras import Camera, depth_map_camera
import m3vsnet.training as training
from m3vsnet.runtime.geometry.cameras import look_at
from m3vsnet.training.checkpoint import build_model_from_checkpoint, load_checkpoint, save_checkpoint
from m3vsnet.training.config import TrainConfig, add_config_arguments, config_overrides, merge_config
from m3vsnet.training.datasets import DTUTrainingDataset, MVSNetScenesDataset, depth_hypotheses, detect_data_kind
from m3vsnet.training.train import learning_rate, loss_config_from, train

REPO = Path(__file__).resolve().parents[1]
PLANE_DEPTH = 550.0


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# --- an exact synthetic scene -------------------------------------------------------------------


def plane_depth(cam: Camera, width: int, height: int, normal: np.ndarray, offset: float) -> np.ndarray:
    """Camera depth of the plane ``normal . X = offset`` at every pixel centre of ``cam``."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.intrinsic).T @ cam.rotation  # world, z_cam = 1
    return ((offset - normal @ cam.center) / (rays @ normal)).astype(np.float32)


def make_plane_scene(root: Path, width: int = 128, height: int = 96, views: int = 3, seed: int = 0) -> Path:
    """MVSNet-layout scene + ``gt/depth_4``: a slanted plane with a smooth colour texture (periods of
    tens of units, i.e. several depth-map pixels), cameras on an arc 550 units away, range 425..775."""
    rng = np.random.default_rng(seed)
    waves = rng.uniform(-0.1, 0.1, (3, 6, 2)), rng.uniform(0, 2 * np.pi, (3, 6)), rng.uniform(0.05, 0.2, (3, 6))
    normal = np.array([0.12, 0.06, -1.0])
    normal /= np.linalg.norm(normal)
    target = np.array([0.0, 0.0, PLANE_DEPTH])
    offset = float(normal @ target)
    focal = 1.1 * width
    k = np.array([[focal, 0, width / 2 - 0.5], [0, focal, height / 2 - 0.5], [0, 0, 1]])
    for view in range(views):
        angle = (view - (views - 1) / 2) * 0.25
        center = np.array([550 * np.sin(angle), 30.0 * (view % 2), 550 - 550 * np.cos(angle)])
        cam = Camera(look_at(center, target, up=(0.0, -1.0, 0.0)), k, 425.0, 350.0 / 191, 192, 775.0)
        depth = plane_depth(cam, width, height, normal, offset)
        u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        points = cam.unproject(np.stack([u, v], -1), depth)
        phase = np.einsum("hwk,cjk->hwcj", points[..., :2], waves[0])  # (H, W, colour, wave)
        colour = 0.5 + (waves[2] * np.sin(phase + waves[1])).sum(-1)
        write_image(root / "images" / f"{view:08d}.png", (np.clip(colour, 0, 1) * 255).round().astype(np.uint8))
        write_cam(root / "cams" / f"{view:08d}_cam.txt", cam)
        small = depth_map_camera(cam)
        write_pfm(root / "gt" / "depth_4" / f"{view:08d}.pfm", plane_depth(small, width // 4, height // 4, normal, offset))
    order = {v: sorted((s for s in range(views) if s != v), key=lambda s: abs(s - v)) for v in range(views)}
    write_pairs(root / "pair.txt", {v: [(s, 1.0 / abs(s - v)) for s in order[v]] for v in range(views)})
    return root


@pytest.fixture(scope="module")
def plane_scene(tmp_path_factory) -> Path:
    return make_plane_scene(tmp_path_factory.mktemp("scenes") / "plane")


def small_config(scene: Path, **overrides) -> TrainConfig:
    values = dict(data=str(scene), data_kind="synthetic", width=128, height=96, depth_num=16, num_views=3,
                  batch_size=1, workers=0, threads=1, feature_loss=False, epochs=2, validate=False,
                  checkpoint_every=1000)
    values.update(overrides)
    return TrainConfig(**values)


def _vgg_available() -> bool:
    from m3vsnet.training.vgg import default_vgg16_path

    return default_vgg16_path().is_file()


# --- datasets -----------------------------------------------------------------------------------
def test_scene_dataset_yields_contract_dicts_with_consistent_cameras(plane_scene):
    from m3vsnet.training.loss import LossConfig, MultiMetricLoss

    assert detect_data_kind(plane_scene) == "synthetic"
    loss = MultiMetricLoss(LossConfig(feature=False, smooth=False))
    for width, height in ((128, 96), (96, 64)):  # 96x64 = scale 0.75 to cover, then a centre crop
        dataset = MVSNetScenesDataset(plane_scene, num_views=3, depth_num=16, width=width, height=height)
        assert len(dataset) == 3
        sample = dataset[1]
        assert sample["images"].shape == (3, 3, height, width) and sample["images"].dtype == torch.float32
        assert 0.0 <= float(sample["images"].min()) and float(sample["images"].max()) <= 1.0
        assert sample["intrinsics"].shape == (3, 3, 3) and sample["extrinsics"].shape == (3, 4, 4)
        assert sample["depth_values"].shape == (16,)
        np.testing.assert_allclose(sample["depth_values"][[0, -1]].numpy(), [425.0, 775.0], rtol=1e-6)
        assert sample["depth_gt"].shape == (height // 4, width // 4)
        # the resampled ground truth is the plane's depth at the adjusted 1/4 camera
        ref = Camera(sample["extrinsics"][0].double().numpy(), sample["intrinsics"][0].double().numpy(), 425, 1)
        normal = np.array([0.12, 0.06, -1.0]) / np.linalg.norm([0.12, 0.06, -1.0])
        exact = plane_depth(depth_map_camera(ref), width // 4, height // 4, normal, float(normal @ [0, 0, PLANE_DEPTH]))
        assert np.abs(sample["depth_gt"].numpy() - exact).max() < 6.0  # nearest pixel of the old grid
        # the photometric loss, which sees only images and cameras, prefers that depth
        batch = {k: v[None] for k, v in sample.items()}
        at_gt, _ = loss(batch["images"], batch["intrinsics"], batch["extrinsics"], torch.from_numpy(exact)[None])
        off, _ = loss(batch["images"], batch["intrinsics"], batch["extrinsics"], torch.from_numpy(exact)[None] * 1.04)
        assert float(at_gt) < 0.7 * float(off)


def test_two_number_depth_line_spreads_its_range_over_any_d():
    cam = Camera(np.eye(4), np.eye(3), 425.0, 2.5)  # DTU training cams: DEPTH_MIN DEPTH_INTERVAL
    np.testing.assert_allclose(depth_hypotheses(cam, 192), 425.0 + 2.5 * np.arange(192), rtol=1e-6)
    np.testing.assert_allclose(depth_hypotheses(cam, 16)[[0, -1]], [425.0, 902.5], rtol=1e-6)
    np.testing.assert_allclose(depth_hypotheses(cam, 8, 425.0, 935.0)[[0, -1]], [425.0, 935.0], rtol=1e-6)


@pytest.mark.parametrize("line,far", [((425.0, 2.5), 902.5), ((425.0, 2.5, 128), 742.5),
                                      ((425.0, 2.5, 192, 935.0), 935.0)])
@pytest.mark.parametrize("depth_num", [48, 192])
def test_training_and_inference_share_one_depth_range_rule(line, far, depth_num):
    """DEPTH_MAX, else DEPTH_MIN + interval * (DEPTH_NUM or 192 - 1), spread over the model's D, in both."""
    cam = Camera(np.eye(4), np.eye(3), *line)
    inference = cam.depth_hypotheses(depth_num)
    training = depth_hypotheses(cam, depth_num)
    np.testing.assert_array_equal(training, inference)
    assert len(inference) == depth_num
    np.testing.assert_allclose(inference[[0, -1]], [425.0, far], rtol=1e-6)
    np.testing.assert_allclose(np.diff(inference), (far - 425.0) / (depth_num - 1), rtol=1e-4)


def test_dtu_dataset_uses_all_seven_lightings(tmp_path):
    from test_dtu_layout import make_layout

    make_layout(tmp_path, scans=(3, 8), views=3)
    dataset = DTUTrainingDataset(tmp_path, num_views=3, depth_num=8, width=640, height=512)
    assert len(dataset) == 2 * 3 * 7
    lights = {dataset.samples[i][2] for i in range(len(dataset))}
    assert lights == set(range(7))
    index = next(i for i, (scan, ref, light, _) in enumerate(dataset.samples) if (scan, ref, light) == (8, 1, 4))
    sample = dataset[index]
    assert dataset.samples[index][3] == [0, 2]  # best sources from pair.txt
    # reference then sources, all under light 4: the test layout's pixels are (scan, view, 10 * light)
    np.testing.assert_allclose(sample["images"][:, :, 0, 0].numpy() * 255, [[8, 1, 40], [8, 0, 40], [8, 2, 40]], atol=1e-3)
    np.testing.assert_allclose(sample["depth_values"][[0, -1]].numpy(), [425.0, 935.0])  # the paper's range
    assert sample["intrinsics"][0, 0, 0] == pytest.approx(361.5 * 4)
    assert sample["depth_gt"].shape == (128, 160)
    small = DTUTrainingDataset(tmp_path, num_views=2, depth_num=8, width=320, height=256, lightings=[0, 6])
    assert len(small) == 2 * 3 * 2 and small[0]["images"].shape == (2, 3, 256, 320)
    assert small[0]["depth_gt"].shape == (64, 80)


def test_project_synthetic_scene_loads(tmp_path):
    from m3vsnet.runtime import synthetic
    scene = synthetic.make_synthetic_scene(tmp_path / "s", seed=1, width=128, height=96, num_views=3)
    dataset = MVSNetScenesDataset(scene, num_views=3, depth_num=16, width=128, height=96, require_gt=True)
    sample = dataset[0]
    assert sample["images"].shape == (3, 3, 96, 128) and sample["depth_gt"].shape == (24, 32)
    assert float((sample["depth_gt"] > 0).float().mean()) > 0.1


def test_native_crops_keep_the_scale_and_follow_the_reference_window(tmp_path):
    from m3vsnet.runtime.formats.images import read_image
    from m3vsnet.runtime.formats.pfm import read_pfm
    from m3vsnet.runtime.layouts.mvsnet import load_scene
    from m3vsnet.runtime.synthetic import make_synthetic_scene
    from m3vsnet.training.datasets import build_dataset

    root = make_synthetic_scene(tmp_path / "s", seed=4, width=320, height=256, num_views=5)
    config = TrainConfig(width=96, height=64, depth_num=16, num_views=3, native_crop=True)
    dataset = build_dataset(root, "synthetic", config)
    assert dataset.crop == "random"
    scene = load_scene(root)
    index = 2
    _, ref, sources = dataset.samples[index]
    sample = dataset[index]
    k = sample["intrinsics"].double().numpy()
    full_k = scene.views[ref].cam.intrinsic
    # the reference window is the image's own pixels: focal kept, principal point shifted by the offset
    assert k[0, 0, 0] == pytest.approx(full_k[0, 0]) and sample["images"].shape == (3, 3, 64, 96)
    x0, y0 = round(full_k[0, 2] - k[0, 0, 2]), round(full_k[1, 2] - k[0, 1, 2])
    image = read_image(scene.views[ref].image_path)
    np.testing.assert_allclose(sample["images"][0].permute(1, 2, 0).numpy() * 255, image[y0:y0 + 64, x0:x0 + 96],
                               atol=1e-3)
    # the ground truth is the same crop of the 1/4 map (offsets on the 4-pixel grid: exact pixels)
    if x0 % 4 == 0 and y0 % 4 == 0:
        truth = read_pfm(root / "gt" / "depth_4" / f"{ref:08d}.pfm")
        np.testing.assert_allclose(sample["depth_gt"].numpy(), truth[y0 // 4:y0 // 4 + 16, x0 // 4:x0 // 4 + 24])
    # each source's window sees the reference window's centre (its true surface point)
    ref_cam = Camera(sample["extrinsics"][0].double().numpy(), k[0], 425, 1)
    gt = sample["depth_gt"].numpy()
    centre = np.array([47.5, 31.5])
    depth = float(gt[8, 12]) if gt[8, 12] > 0 else float(sample["depth_values"][8])
    point = ref_cam.unproject(centre, np.asarray(depth))
    for view in (1, 2):
        cam = Camera(sample["extrinsics"][view].double().numpy(), k[view], 425, 1)
        pixel, z = cam.project(point)
        assert z > 0 and 0 <= pixel[0] < 96 and 0 <= pixel[1] < 64
    # the window of (epoch, sample) is fixed (workers, resume), and moves with the epoch
    again = dataset[index]
    np.testing.assert_array_equal(again["intrinsics"].numpy(), sample["intrinsics"].numpy())
    offsets = set()
    for epoch in range(6):
        dataset.set_epoch(epoch)
        offsets.add(tuple(dataset[index]["intrinsics"][0, :2, 2].tolist()))
    assert len(offsets) > 3
    # validation windows are centred and do not move
    val = build_dataset(root, "synthetic", config, validation=True)
    assert val.crop == "centre"
    first = val[index]["intrinsics"][0, :2, 2]
    val.set_epoch(3)
    np.testing.assert_array_equal(val[index]["intrinsics"][0, :2, 2].numpy(), first.numpy())
    np.testing.assert_allclose(first.numpy(), full_k[:2, 2] - [(320 - 96) // 2, (256 - 64) // 2], atol=1e-4)


# --- config -------------------------------------------------------------------------------------
def test_config_defaults_json_and_cli_overrides(tmp_path):
    import argparse

    config = TrainConfig()
    assert (config.lr, config.lr_decay, config.lr_decay_epochs, config.epochs) == (1e-3, 0.5, 2, 10)
    assert (config.width, config.height, config.depth_num, config.num_views, config.batch_size) == (640, 512, 192, 3, 4)
    config.save(tmp_path / "c.json")
    assert TrainConfig.load(tmp_path / "c.json") == config
    (tmp_path / "bad.json").write_text('{"deph_num": 8}')
    with pytest.raises(InputError, match="deph_num"):
        TrainConfig.load(tmp_path / "bad.json")
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--resolution", "128x96", "--depth-num", "16", "--no-feature-loss",
                              "--lightings", "0,3", "--lr", "2e-4", "--feature", "plain",
                              "--loss-weights", '{"lambda3": 0.01}'])
    merged = merge_config(config, config_overrides(args))
    assert (merged.width, merged.height, merged.depth_num, merged.feature_loss) == (128, 96, 16, False)
    assert merged.lightings == [0, 3] and merged.lr == 2e-4 and merged.feature == "plain"
    assert merged.loss_weights == {"lambda3": 0.01} and merged.epochs == 10
    with pytest.raises(InputError, match="multiples of 32"):
        merge_config(config, {"width": 100}).validate_values()
    assert (loss_config_from(config).pixel_resolution, config.source_aggregation) == ("input", "sum")  # defaults
    args = parser.parse_args(["--pixel-loss-resolution", "depth", "--source-aggregation", "min"])
    merged = merge_config(config, config_overrides(args))
    loss_config = loss_config_from(merged)
    assert (loss_config.pixel_resolution, loss_config.source_aggregation) == ("depth", "min")
    for stage in ("default_model", "default_model_crops", "default_model_mixed"):  # the recipe's earlier stages
        recipe = TrainConfig.load(Path(training.__file__).parent / "configs" / f"{stage}.json")
        assert recipe.pixel_loss_resolution == "depth"
    for bad in ({"pixel_loss_resolution": "full"}, {"source_aggregation": "mean"}):
        with pytest.raises(InputError, match=next(iter(bad))):
            merge_config(config, bad).validate_values()


# --- checkpoints --------------------------------------------------------------------------------
def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    from m3vsnet.training.network import M3VSNet

    torch.manual_seed(0)
    model = M3VSNet(feature="plain", normal_depth=False)
    optimizer = torch.optim.Adam(model.parameters())
    path = save_checkpoint(tmp_path / "a.pt", model, optimizer, None, 7, 1, TrainConfig(feature="plain"))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
    state = load_checkpoint(path)
    assert state["format"] == "m3vsnet-checkpoint" and state["version"] == 1 and state["step"] == 7
    assert state["model_config"] == {"feature": "plain", "normal_depth": False, "alpha1": 0.1}
    rebuilt = build_model_from_checkpoint(path)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), rebuilt.state_dict().values()))

    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not an m3vsnet checkpoint") as err:
        build_model_from_checkpoint(tmp_path / "other.pt")
    assert "other.pt" in str(err.value)
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated") as err:
        build_model_from_checkpoint(tmp_path / "cut.pt")
    assert "cut.pt" in str(err.value)
    state["model_config"]["feature"] = "pyramid"  # plain weights claimed as a pyramid network
    torch.save(state, tmp_path / "arch.pt")
    with pytest.raises(InputError, match="different architecture"):
        build_model_from_checkpoint(tmp_path / "arch.pt")
    with pytest.raises(InputError, match="missing"):
        build_model_from_checkpoint(tmp_path / "none.pt")


# --- the loop -----------------------------------------------------------------------------------
def test_missing_vgg_weights_with_feature_loss_is_a_clear_error(plane_scene, tmp_path, monkeypatch):
    from m3vsnet.cli import main

    monkeypatch.setenv("M3VSNET_CACHE", str(tmp_path / "empty-cache"))
    with pytest.raises(InputError, match="m3vsnet fetch-weights vgg16") as err:
        train(small_config(plane_scene, feature_loss=True), tmp_path / "run")
    assert "vgg16.pth" in str(err.value)
    assert main(["train", "--data", str(plane_scene), "--out", str(tmp_path / "run2"), "--resolution", "128x96",
                 "--depth-num", "16", "--workers", "0", "--no-progress"]) == 2


def test_short_training_lowers_loss_and_depth_error(plane_scene, tmp_path):
    """Overfit the plane scene: the total loss falls and the depth error against ground truth falls,
    in training batches and in the (eval-mode) validation.  The feature loss is on when VGG16
    weights are installed.  Smoothness is off: from a random start its mm-scale depth gradients
    dominate a 30-step run (it flattens the map before the photometric terms can place it)."""
    config = small_config(plane_scene, epochs=10, smooth_loss=False, feature_loss=_vgg_available(),
                          validate=True, val_max_samples=3, val_every_epochs=5,
                          lr_decay=1.0)
    result = train(config, tmp_path / "run", progress=False)
    assert result.step == 30 and len(result.history) == 30
    losses = [row["loss"] for row in result.history]
    errors = [row["depth_mae"] for row in result.history]
    assert np.mean(losses[-6:]) < 0.7 * np.mean(losses[:3])
    assert np.mean(errors[-6:]) < 0.5 * np.mean(errors[:3])
    first, last = result.validations[0], result.validations[-1]
    assert first["step"] == 0 and last["step"] == 30
    assert last["mae"] < 0.85 * first["mae"] and last["loss"] < first["loss"]
    run = tmp_path / "run"
    assert (run / "last.pt").is_file() and (run / "epoch_010.pt").is_file() and (run / "config.json").is_file()
    header = (run / "train_log.csv").read_text().splitlines()[0].split(",")
    assert {"step", "lr", "loss", "loss_photo", "loss_gradient", "loss_ssim", "loss_smooth", "loss_feature"} <= set(header)
    assert len((run / "train_log.csv").read_text().splitlines()) == 31
    assert "within_2" in (run / "validation.csv").read_text().splitlines()[0]
    assert {row["lr"] for row in result.history} == {1e-3}  # lr_decay 1: a constant rate


def test_learning_rate_follows_the_papers_schedule(plane_scene, tmp_path):
    """1e-3 for the first epoch, then halved, then halved every two epochs (section 4.1.1)."""
    config = TrainConfig()
    assert [learning_rate(config, e) for e in range(7)] == [1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4, 1.25e-4, 1.25e-4]
    assert [learning_rate(TrainConfig(lr_decay_epochs=1), e) for e in range(3)] == [1e-3, 5e-4, 2.5e-4]
    # the rate the optimiser really used, step by step (one step per epoch), and no epoch files when asked
    run = train(small_config(plane_scene, width=64, height=64, depth_num=8, epochs=5, steps_per_epoch=1,
                             epoch_checkpoints=False), tmp_path / "run", progress=False)
    assert [row["lr"] for row in run.history] == [1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4]
    assert not list((tmp_path / "run").glob("epoch_*.pt")) and (tmp_path / "run" / "last.pt").is_file()


def test_init_from_starts_fresh_from_a_checkpoints_weights(plane_scene, tmp_path):
    common = dict(width=64, height=64, depth_num=8, epochs=1, steps_per_epoch=2)
    first = train(small_config(plane_scene, **common), tmp_path / "a", progress=False)
    weights = load_checkpoint(first.checkpoint)["model_state"]
    second = train(small_config(plane_scene, init_from=str(first.checkpoint), max_steps=1, lr=1e-12, **common),
                   tmp_path / "b", progress=False)
    state = load_checkpoint(second.checkpoint)
    assert state["step"] == 1 and second.history[0]["lr"] == 1e-12  # a new run: step, schedule and optimiser fresh
    for key, value in weights.items():  # at lr 1e-12 the weights are still the first run's (BN statistics move)
        if "running_" not in key and value.is_floating_point():
            torch.testing.assert_close(state["model_state"][key], value, rtol=1e-5, atol=1e-6)
    with pytest.raises(InputError, match="missing"):
        train(small_config(plane_scene, init_from=str(tmp_path / "none.pt"), **common), tmp_path / "c", progress=False)


def test_time_limit_stops_with_a_checkpoint(plane_scene, tmp_path):
    run = train(small_config(plane_scene, width=64, height=64, depth_num=8, epochs=50, max_minutes=1e-9),
                tmp_path / "run", progress=False)
    assert run.step == 1 and load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 1


def test_resume_continues_at_the_same_step_with_the_same_losses(plane_scene, tmp_path):
    common = dict(width=64, height=64, depth_num=8, epochs=3, checkpoint_every=1)
    full = train(small_config(plane_scene, **common), tmp_path / "full", progress=False)
    assert full.step == 9
    part = train(small_config(plane_scene, max_steps=4, **common), tmp_path / "part", progress=False)
    assert part.step == 4 and load_checkpoint(tmp_path / "part" / "last.pt")["step"] == 4
    resumed = train(small_config(plane_scene, **common), tmp_path / "part", resume=True, progress=False)
    assert resumed.step == 9 and [row["step"] for row in resumed.history] == [5, 6, 7, 8, 9]
    for a, b in zip(full.history[4:], resumed.history):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5, abs=1e-7)
        assert a["lr"] == b["lr"]
    final_full = load_checkpoint(tmp_path / "full" / "last.pt")["model_state"]
    final_resumed = load_checkpoint(tmp_path / "part" / "last.pt")["model_state"]
    for key in final_full:
        torch.testing.assert_close(final_full[key], final_resumed[key], rtol=1e-4, atol=1e-6)
    rows = (tmp_path / "part" / "train_log.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == list(range(1, 10))


def test_two_process_ddp_run_on_gloo(plane_scene, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "m3vsnet", "train", "--data", str(plane_scene), "--data-kind", "synthetic", "--out", str(out),
               "--resolution", "64x64", "--depth-num", "8", "--batch-size", "2", "--epochs", "1",
               "--workers", "0", "--threads", "1", "--no-feature-loss", "--no-validate", "--no-progress"]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in out.glob("*.pt")) == ["epoch_001.pt", "last.pt"]
    state = load_checkpoint(out / "last.pt")
    assert state["step"] == 1 and state["epoch"] == 1  # 3 samples, 2 ranks x 1 each: one step per epoch
    assert len((out / "train_log.csv").read_text().splitlines()) == 2  # rank 0 alone logs


@pytest.mark.parametrize("has_units", [False, True])
def test_bf16_is_turned_off_on_a_cpu_without_bf16_units(monkeypatch, caplog, has_units):
    """Emulated bfloat16 is several times slower than float32: a CPU without AMX/AVX512-BF16 trains in float32."""
    from m3vsnet.runtime.engine import backends
    from m3vsnet.training.distributed import Distributed
    from m3vsnet.training.train import check_bf16

    monkeypatch.setattr(backends, "cpu_has_bf16", lambda flags=None: has_units)
    config = TrainConfig(bf16=True)
    with caplog.at_level("WARNING", logger="m3vsnet"):
        check_bf16(config, Distributed())
    assert config.bf16 is has_units
    assert ("no bf16 units" in caplog.text) is not has_units
