"""training/loss.py: each term on the real DTU two-view sample with ground-truth depth, and its parts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from m3vsnet.runtime.formats.camfile import read_cam
from m3vsnet.runtime.formats.images import read_image
from m3vsnet.runtime.formats.pfm import read_pfm
from m3vsnet.training.geometry import downsample_to_depth_grid
from m3vsnet.training.loss import (TERM_NAMES, LossConfig, MultiMetricLoss, best_source_terms, smoothness_term,
                                   ssim_map)
from m3vsnet.training.vgg import VGG16Features, default_vgg16_path

PIXEL_ONLY = LossConfig(feature=False)


def load_sample(folder: Path) -> dict:
    """The DTU sample as loss inputs: 640x512 images, full-resolution K (the files hold 1/4 K), GT depth."""
    cams = [read_cam(folder / f"0000000{i}_cam.txt") for i in (0, 1)]
    images = np.stack([read_image(folder / f"rect_00{i + 1}_0_r5000.png") for i in (0, 1)])
    intr = np.stack([c.intrinsic for c in cams]).copy()
    intr[:, :2] *= 4.0
    return {
        "images": torch.from_numpy(images).permute(0, 3, 1, 2).float().div(255.0)[None],
        "intrinsics": torch.from_numpy(intr).float()[None],
        "extrinsics": torch.from_numpy(np.stack([c.extrinsic for c in cams])).float()[None],
        "depth": torch.from_numpy(read_pfm(folder / "depth_map_0000.pfm").copy()).float()[None],
    }


def half_resolution(sample: dict) -> dict:
    """The same views at 320x256 (grid pixel i = input pixel 2 i), depth 80x64 = GT[::2, ::2]."""
    batch, views = sample["images"].shape[:2]
    images = downsample_to_depth_grid(sample["images"].reshape(batch * views, 3, 512, 640), 2)
    intr = sample["intrinsics"].clone()
    intr[..., :2, :] /= 2.0
    return {"images": images.view(batch, views, 3, 256, 320), "intrinsics": intr,
            "extrinsics": sample["extrinsics"], "depth": sample["depth"][:, ::2, ::2].contiguous()}


def perturbations(depth: torch.Tensor) -> dict[str, torch.Tensor]:
    """GT depth perturbed by a few percent: globally (+-3 %) and by a smooth random field (3 % rms)."""
    generator = torch.Generator().manual_seed(0)
    field = torch.nn.functional.interpolate(torch.randn(1, 1, 8, 10, generator=generator), size=depth.shape[-2:],
                                            mode="bilinear", align_corners=False)[:, 0]
    return {"x0.97": depth * 0.97, "x1.03": depth * 1.03, "smooth 3% field": depth * (1.0 + 0.03 * field)}


def terms_at(loss: MultiMetricLoss, sample: dict, depth: torch.Tensor) -> dict[str, float]:
    valid = sample["depth"] > 0                     # GT holes are never used
    with torch.no_grad():
        _, terms = loss(sample["images"], sample["intrinsics"], sample["extrinsics"], depth, mask=valid)
    return {name: float(value) for name, value in terms.items()}


def test_pixel_losses_are_lowest_at_the_ground_truth_depth(dtu_train_sample):
    sample = load_sample(dtu_train_sample)
    loss = MultiMetricLoss(PIXEL_ONLY)
    at_gt = terms_at(loss, sample, sample["depth"])
    assert 0.5 < at_gt["valid_fraction"] < 0.9          # ~69 % of the reference lands in the source
    for name, depth in perturbations(sample["depth"]).items():
        perturbed = terms_at(loss, sample, depth)
        for term in ("photo", "gradient", "ssim"):
            assert at_gt[term] < 0.9 * perturbed[term], (name, term, at_gt[term], perturbed[term])


def test_feature_loss_is_lowest_at_the_ground_truth_depth(dtu_train_sample):
    if not default_vgg16_path().is_file():
        pytest.skip(f"needs VGG16 weights at {default_vgg16_path()} (run `m3vsnet fetch-weights vgg16`)")
    sample = half_resolution(load_sample(dtu_train_sample))
    loss = MultiMetricLoss(LossConfig(photometric=False, gradient=False, ssim=False, smooth=False),
                           VGG16Features.from_file())
    at_gt = terms_at(loss, sample, sample["depth"])
    for name, depth in perturbations(sample["depth"]).items():
        perturbed = terms_at(loss, sample, depth)
        assert at_gt["feature"] < 0.95 * perturbed["feature"], (name, at_gt["feature"], perturbed["feature"])
        for layer in ("feature_8", "feature_15", "feature_22"):
            assert at_gt[layer] < perturbed[layer], (name, layer)
    assert at_gt["photo"] == at_gt["ssim"] == at_gt["smooth"] == 0.0


def test_total_is_the_weighted_sum_of_the_terms_and_reaches_the_depth(dtu_train_sample):
    sample = half_resolution(load_sample(dtu_train_sample))
    config = LossConfig(feature=False, lambda1=0.7, lambda2=0.3, lambda3=0.01, gamma1=2.0)
    depth = sample["depth"].clone().clamp(min=400.0).requires_grad_(True)
    intrinsics_before = sample["intrinsics"].clone()
    total, terms = MultiMetricLoss(config)(sample["images"], sample["intrinsics"], sample["extrinsics"], depth)
    expected = 2.0 * (0.7 * (terms["photo"] + terms["gradient"]) + 0.3 * terms["ssim"] + 0.01 * terms["smooth"])
    torch.testing.assert_close(total.detach(), expected)
    torch.testing.assert_close(terms["total"], expected)
    total.backward()
    assert torch.isfinite(depth.grad).all() and depth.grad.abs().sum() > 0
    assert torch.equal(sample["intrinsics"], intrinsics_before)      # cameras never modified in place


def test_switched_off_terms_are_zero_and_feature_loss_needs_vgg():
    torch.manual_seed(0)
    images = torch.rand(1, 3, 3, 64, 64)
    intr = torch.tensor([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]]).expand(1, 3, 3, 3)
    extr = torch.eye(4).expand(1, 3, 4, 4).clone()
    extr[:, 1, 0, 3], extr[:, 2, 0, 3] = -20.0, 20.0
    depth = torch.full((1, 16, 16), 600.0)
    config = LossConfig(gradient=False, ssim=False, smooth=False, feature=False)
    total, terms = MultiMetricLoss(config)(images, intr, extr, depth)
    assert terms["gradient"] == terms["ssim"] == terms["smooth"] == terms["feature"] == terms["feature_15"] == 0.0
    assert set(terms) == set(TERM_NAMES) | {"pixel", "total", "valid_fraction"}
    assert terms["photo"] > 0
    torch.testing.assert_close(total, 0.8 * terms["photo"])
    with pytest.raises(ValueError, match="fetch-weights"):
        MultiMetricLoss(LossConfig())
    assert LossConfig.from_dict(LossConfig().to_dict()) == LossConfig()
    with pytest.raises(ValueError):
        LossConfig.from_dict({"lambda9": 1.0})


def test_ssim_uses_two_dimensional_windows():
    torch.manual_seed(0)
    image = torch.rand(1, 3, 16, 16)
    torch.testing.assert_close(ssim_map(image, image), torch.ones(1, 3, 16, 16))
    # stripes along rows vs along columns: same pixel values per row-major flattening of a row, but
    # different 2-D structure; the 2-D SSIM tells them apart
    rows = torch.zeros(1, 1, 16, 16)
    rows[..., ::2, :] = 1.0
    assert ssim_map(rows, rows.transpose(-1, -2)).mean() < 0.2
    shifted = torch.roll(image, 1, dims=-2)
    assert ssim_map(image, shifted).mean() < 0.5


def test_smoothness_is_edge_aware_first_and_second_order():
    height, width = 16, 16
    flat_image = torch.zeros(1, 3, height, width)
    constant = torch.full((1, height, width), 500.0)
    ramp = 500.0 + 2.0 * torch.arange(width, dtype=torch.float32).expand(1, height, width)
    assert smoothness_term(constant, flat_image, 0.5, 0.5) == 0.0
    # a ramp: first order only (|dZ/du| = 2 over the x differences, 0 over y), no second order
    torch.testing.assert_close(smoothness_term(ramp, flat_image, 0.5, 0.5), torch.tensor(2.0))
    step = constant.clone()
    step[..., 8:] = 520.0
    edge_image = torch.zeros(1, 3, height, width)
    edge_image[..., 8:] = 1.0
    assert smoothness_term(step, edge_image, 0.5, 0.5) < 0.7 * smoothness_term(step, flat_image, 0.5, 0.5)


def test_pixel_losses_at_input_resolution_are_lowest_at_the_ground_truth_depth(dtu_train_sample):
    sample = load_sample(dtu_train_sample)
    loss = MultiMetricLoss(LossConfig(feature=False, pixel_resolution="input"))
    at_gt = terms_at(loss, sample, sample["depth"])
    on_grid = terms_at(MultiMetricLoss(PIXEL_ONLY), sample, sample["depth"])
    assert abs(at_gt["valid_fraction"] - on_grid["valid_fraction"]) < 0.02   # the same pixels, 16x as many samples
    assert at_gt["smooth"] == on_grid["smooth"]                               # smoothness stays on the depth grid
    for name, depth in perturbations(sample["depth"]).items():
        perturbed = terms_at(loss, sample, depth)
        for term in ("photo", "gradient", "ssim"):
            assert at_gt[term] < 0.9 * perturbed[term], (name, term, at_gt[term], perturbed[term])


def test_one_source_gives_the_same_photometric_and_ssim_terms_summed_or_best():
    sample_images = torch.rand(1, 2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    intr = torch.tensor([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]]).expand(1, 2, 3, 3)
    extr = torch.eye(4).expand(1, 2, 4, 4).clone()
    extr[:, 1, 0, 3] = -20.0
    depth = torch.full((1, 16, 16), 600.0)
    _, summed = MultiMetricLoss(PIXEL_ONLY)(sample_images, intr, extr, depth)
    _, best = MultiMetricLoss(LossConfig(feature=False, source_aggregation="min"))(sample_images, intr, extr, depth)
    for term in ("photo", "ssim", "smooth"):
        torch.testing.assert_close(best[term], summed[term])


def test_best_source_takes_per_pixel_the_lowest_error_among_sources_that_see_it():
    ones = torch.ones(1, 1, 4, 4)
    low_left = torch.where(torch.arange(4) < 2, 0.1, 0.5).expand(1, 1, 4, 4)
    low_right = low_left.flip(-1)
    source_a = {"photo": (low_left, ones), "gradient": (0 * ones, ones), "ssim": (0 * ones, ones)}
    source_b = {"photo": (low_right, ones), "gradient": (0 * ones, ones), "ssim": (0 * ones, ones)}
    terms = best_source_terms([source_a, source_b], {"photo": 0.8, "gradient": 0.8, "ssim": 0.2})
    torch.testing.assert_close(terms["photo"], torch.tensor(2 * 0.1))          # the better source everywhere, x2
    # where source b does not see the pixels (its right half), source a is taken even with its higher error
    half = torch.where(torch.arange(4) < 2, 1.0, 0.0).expand(1, 1, 4, 4)
    source_b["photo"] = (low_right, half)
    terms = best_source_terms([source_a, source_b], {"photo": 0.8, "gradient": 0.8, "ssim": 0.2})
    torch.testing.assert_close(terms["photo"], torch.tensor(2 * (0.5 * 0.5 + 0.5 * 0.1)))


def test_best_source_ignores_a_source_that_does_not_see_the_surface(dtu_train_sample):
    """A third view that shows something else (here: noise) spoils the sum but not the best-source term."""
    sample = half_resolution(load_sample(dtu_train_sample))
    noise = torch.rand(sample["images"][:, :1].shape, generator=torch.Generator().manual_seed(0))
    images = torch.cat([sample["images"], noise], dim=1)
    three = {**sample, "images": images, "intrinsics": sample["intrinsics"][:, [0, 1, 1]],
             "extrinsics": sample["extrinsics"][:, [0, 1, 1]]}
    good = terms_at(MultiMetricLoss(PIXEL_ONLY), sample, sample["depth"])
    summed = terms_at(MultiMetricLoss(PIXEL_ONLY), three, sample["depth"])
    best = terms_at(MultiMetricLoss(LossConfig(feature=False, source_aggregation="min")), three, sample["depth"])
    assert summed["photo"] > 3 * good["photo"]                  # the noise source dominates the sum
    # the min takes the real source (x2 for two sources) except where the noise happens to match better
    assert 1.6 * good["photo"] < best["photo"] < 2 * good["photo"]
    for name, depth in perturbations(sample["depth"]).items():  # and still prefers the true depth
        assert best["photo"] < 0.9 * terms_at(MultiMetricLoss(LossConfig(feature=False, source_aggregation="min")),
                                               three, depth)["photo"], name


def test_unknown_pixel_resolution_or_aggregation_is_an_error():
    with pytest.raises(ValueError, match="pixel_resolution"):
        LossConfig(pixel_resolution="full")
    with pytest.raises(ValueError, match="source_aggregation"):
        LossConfig(source_aggregation="mean")
