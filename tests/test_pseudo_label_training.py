"""Self-training on pseudo-labels with torch: the loss term, the labels cut with the same windows as the
images (training/datasets.py), training and adaptation with labels.  The label maker itself, torch-free,
is tested in tests/test_pseudo_labels.py; the scenes are the same synthetic ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from test_pseudo_labels import scene  # noqa: F401 - the module's scene fixture, shared
from m3vsnet.runtime.formats.camfile import write_cam
from m3vsnet.runtime.formats.pfm import read_pfm, write_pfm
from m3vsnet.runtime.geometry.cameras import depth_map_camera
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.runs.fingerprint import file_sha256
from m3vsnet.runtime.synthetic import make_synthetic_scene

torch = pytest.importorskip("torch")


def test_loss_term_is_zero_at_the_labels_and_its_gradient_points_toward_them():
    from m3vsnet.training.loss import pseudo_label_term

    rng = np.random.default_rng(0)
    labels = torch.from_numpy(rng.uniform(500, 700, (2, 8, 10)).astype(np.float32))
    labels[:, :3] = 0                                                   # unlabelled rows
    weight = torch.from_numpy(rng.uniform(0.2, 1.0, (2, 8, 10)).astype(np.float32)) * (labels > 0)
    values = torch.linspace(425, 935, 192).repeat(2, 1)
    at_labels = torch.where(labels > 0, labels, torch.full_like(labels, 800.0)).requires_grad_()
    term = pseudo_label_term(at_labels, labels, weight, values)
    term.backward()
    assert float(term.detach()) == 0.0 and float(at_labels.grad.abs().max()) == 0.0

    offset = torch.from_numpy(rng.uniform(-20, 20, (2, 8, 10)).astype(np.float32))
    depth = (at_labels.detach() + offset).requires_grad_()
    term = pseudo_label_term(depth, labels, weight, values)
    term.backward()
    labelled = labels > 0
    term = term.detach()
    assert float(term) > 0
    # descent moves every labelled pixel toward its label and leaves the others alone
    assert (torch.sign(depth.grad[labelled]) == torch.sign(offset[labelled])).all()
    assert float(depth.grad[~labelled].abs().max()) == 0.0
    stepped = depth.detach() - 1e-3 * depth.grad / depth.grad.abs().max()     # a small descent step
    assert ((stepped - labels).abs()[labelled] < offset.abs()[labelled]).all()
    assert float(pseudo_label_term(stepped, labels, weight, values)) < float(term)
    # in hypothesis spacings: the same scene in metres gives the same term
    metres = pseudo_label_term(depth.detach() / 1000, labels / 1000, weight, values / 1000)
    assert abs(float(metres) - float(term)) < 1e-4 * float(term)


def write_labels(scene: Path, labels: Path, crop: tuple[int, int, int, int]) -> None:
    """Labels of every view = its exact depth, on the depth grid of the window ``(x0, y0, w, h)`` of the image
    (as the labelling network would have seen a cropped input)."""
    from m3vsnet.runtime.geometry.cameras import crop_camera

    x0, y0, width, height = crop
    for view_id, view in load_scene(scene).views.items():
        gt = read_pfm(scene / "gt" / "depth_4" / f"{view_id:08d}.pfm")
        depth = gt[y0 // 4:(y0 + height) // 4, x0 // 4:(x0 + width) // 4]
        write_pfm(labels / scene.name / "depth" / f"{view_id:08d}.pfm", depth)
        write_pfm(labels / scene.name / "weight" / f"{view_id:08d}.pfm", np.full_like(depth, 0.5))
        write_cam(labels / scene.name / "cams" / f"{view_id:08d}_cam.txt",
                  depth_map_camera(crop_camera(view.cam, x0, y0)))


@pytest.mark.parametrize("crop", ["random", None])
def test_labels_are_cut_with_the_same_windows_as_the_images(scene, tmp_path, crop):
    """Labels holding the exact depth come out of the dataset equal to the ground truth cut by the same
    window (native crops at random places, or whole views resized), wherever the labels reach."""
    from m3vsnet.training.datasets import MVSNetScenesDataset

    labels = tmp_path / "labels"
    write_labels(scene, labels, (32, 16, 128, 128))
    (labels / scene.name / "depth" / "00000005.pfm").unlink()   # a view without labels
    dataset = MVSNetScenesDataset(scene, num_views=3, depth_num=48, width=96, height=64, require_gt=True,
                                  labels=labels)
    if crop:
        dataset.set_crop(crop, seed=3)
    seen = 0
    for epoch in range(2):
        dataset.set_epoch(epoch)
        for index in range(len(dataset)):
            sample = dataset[index]
            label, gt = sample["label_depth"].numpy(), sample["depth_gt"].numpy()
            weight = sample["label_weight"].numpy()
            assert label.shape == gt.shape == weight.shape == (16, 24)
            if dataset.samples[index][1] == 5:
                assert not label.any() and not weight.any()
                continue
            both = label > 0
            assert both.any()
            np.testing.assert_array_equal(label[both], gt[both])
            assert (weight[both] == 0.5).all() and not weight[~both].any()
            seen += int(both.sum())
    assert seen > 0


def test_random_crops_put_every_label_on_the_pixel_it_was_made_for(scene, tmp_path):
    """Labels made on a whole view's depth grid (exact depth): every crop's label at its pixel (i, j) is the
    view's exact depth at (y0/4 + i, x0/4 + j): the window starts on the 1/4 grid, nothing shifts; the labels
    it drops are the ones whose point no source window sees."""
    from m3vsnet.runtime.geometry.cameras import Camera
    from m3vsnet.training.datasets import MVSNetScenesDataset

    labels = tmp_path / "labels"
    write_labels(scene, labels, (0, 0, 192, 160))
    dataset = MVSNetScenesDataset(scene, num_views=3, depth_num=48, width=96, height=64, require_gt=True,
                                  labels=labels)
    dataset.set_crop("random", seed=5)
    full_k = {view_id: view.cam.intrinsic for view_id, view in load_scene(scene).views.items()}
    origins = set()
    for epoch in range(3):
        dataset.set_epoch(epoch)
        for index in range(len(dataset)):
            sample = dataset[index]
            ref = dataset.samples[index][1]
            k = sample["intrinsics"][0].numpy().astype(np.float64)
            x0, y0 = (round(full_k[ref][0, 2] - k[0, 2]), round(full_k[ref][1, 2] - k[1, 2]))
            assert x0 % 4 == 0 and y0 % 4 == 0
            origins.add((x0, y0))
            full = read_pfm(scene / "gt" / "depth_4" / f"{ref:08d}.pfm")
            expected = full[y0 // 4:y0 // 4 + 16, x0 // 4:x0 // 4 + 24]
            label = sample["label_depth"].numpy()
            kept = label > 0
            np.testing.assert_array_equal(label[kept], expected[kept])
            dropped = (expected > 0) & ~kept
            if dropped.any():     # no source window sees these points
                cams = [Camera(intrinsic=sample["intrinsics"][i].numpy().astype(np.float64),
                               extrinsic=sample["extrinsics"][i].numpy().astype(np.float64), depth_min=1.0,
                               depth_interval=1.0) for i in range(3)]
                ref_grid = depth_map_camera(cams[0])
                rows, cols = np.nonzero(dropped)
                points = ref_grid.unproject(np.stack([cols, rows], 1).astype(float), expected[rows, cols])
                for cam in cams[1:]:
                    pixel, z = depth_map_camera(cam).project(points)
                    inside = (z > 0) & (pixel[:, 0] > -0.5) & (pixel[:, 0] < 23.5) & (pixel[:, 1] > -0.5) \
                        & (pixel[:, 1] < 15.5)
                    assert not inside.any()
    assert len(origins) > 5     # random places, all on the grid


def test_a_sample_past_the_cap_pulls_no_more():
    from m3vsnet.training.loss import pseudo_label_term

    values = torch.linspace(425, 935, 192).repeat(2, 1)          # spacing about 2.67 mm
    labels = torch.full((2, 4, 5), 600.0)
    weight = torch.ones(2, 4, 5)
    depth = torch.stack([torch.full((4, 5), 602.0), torch.full((4, 5), 900.0)]).requires_grad_()
    term = pseudo_label_term(depth, labels, weight, values, cap=8.0)
    term.backward()
    assert float(depth.grad[1].abs().max()) == 0.0            # 112 spacings away: taken for a wrong label
    assert float(depth.grad[0].abs().min()) > 0.0             # the good sample still pulls
    uncapped = pseudo_label_term(depth.detach(), labels, weight, values)
    assert float(term.detach()) < float(uncapped)


def test_training_with_labels_adds_the_weighted_term_beside_the_unchanged_loss(scene, tmp_path):
    """A few steps with the pseudo-label term: the loss is the multi-metric loss plus W times the logged term,
    and the share of labelled pixels is logged (the depth grid of a window, the labels cut like the images)."""
    from m3vsnet.training.config import TrainConfig
    from m3vsnet.training.train import train

    labels = tmp_path / "labels"
    write_labels(scene, labels, (0, 0, 192, 160))
    config = TrainConfig(data=str(scene), data_kind="synthetic", width=96, height=64, depth_num=16, num_views=3,
                         batch_size=1, workers=0, threads=1, feature_loss=False, epochs=1, validate=False,
                         checkpoint_every=1000, native_crop=True, pseudo_labels=str(labels), pseudo_label_weight=0.3)
    result = train(config, tmp_path / "run", progress=False)
    assert len(result.history) == 6
    for row in result.history:
        assert row["loss_pseudo"] > 0 and 0.5 < row["loss_pseudo_fraction"] <= 1
        assert abs(row["loss"] - (row["loss_pixel"] + 0.3 * row["loss_pseudo"])) < 1e-4 * row["loss"]
    header = (tmp_path / "run" / "train_log.csv").read_text().splitlines()[0].split(",")
    assert {"loss_pseudo", "loss_pseudo_fraction"} <= set(header)


@pytest.fixture(scope="module")
def adapt_scene(tmp_path_factory) -> Path:
    """The adaptation tests' small scene (4 views of 128x96): the 64x64 windows cover most of each view."""
    return make_synthetic_scene(tmp_path_factory.mktemp("adapt") / "scene", seed=11, width=128, height=96,
                                num_views=4)


def test_adapt_with_pseudo_rounds_lowers_the_scene_loss_and_writes_a_verified_model(adapt_scene, tmp_path):
    """Two rounds (labels from the bundled checkpoint, then from round 1's) of four steps each."""
    from m3vsnet.adaptation import adapt
    from m3vsnet.adaptation import BUNDLED_CHECKPOINT
    from m3vsnet.runtime.engine.model import DepthModel
    from m3vsnet.training.vgg import default_vgg16_path

    if not default_vgg16_path().is_file():
        pytest.skip("adaptation uses the full loss: needs the VGG16 weights (m3vsnet fetch-weights vgg16)")
    out = tmp_path / "model.onnx"
    work = out.with_suffix(".adapt")
    result = adapt(adapt_scene, out, steps=8, pseudo_rounds=2, size=(64, 64), depth_num=16, lr=5e-4, threads=1,
                   progress=False, exporter="torchscript")  # a tenth of dynamo's export time
    assert result.steps == 8 and result.pseudo_rounds == 2 and result.loss_after < result.loss_before
    assert len(result.labelled) == 2 and all(0 < share < 1 for share in result.labelled)
    assert result.export_error < 1e-4
    verification = json.loads(DepthModel(out).info.metadata["verification"])
    assert verification["cases"] and all(c["depth_rel_error"] < 1e-4 for c in verification["cases"])
    # round 1 labelled with the starting checkpoint, round 2 with the checkpoint round 1 ended with
    first = json.loads((work / "labels_r1" / "pseudo_labels.json").read_text())
    second = json.loads((work / "labels_r2" / "pseudo_labels.json").read_text())
    assert first["checkpoint_sha256"] == file_sha256(BUNDLED_CHECKPOINT)
    assert second["checkpoint_sha256"] == file_sha256(work / "round_1.pt")
    rows = (work / "train_log.csv").read_text().splitlines()
    assert len(rows) == 1 + 8 and "loss_pseudo" in rows[0].split(",")
    summary = json.loads((work / "adapt.json").read_text())
    assert summary["complete"] and summary["pseudo_rounds"] == 2
