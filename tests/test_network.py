"""training/network.py: architecture, shapes, confidence, normal-depth consistency on analytic surfaces."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from m3vsnet.training import network
from m3vsnet.training.geometry import network_inputs, normalise_images
from m3vsnet.training.network import M3VSNet

K_SMALL = torch.tensor([[60.0, 0.0, 31.7], [0.0, 58.0, 23.2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def small_rig(views: int, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-resolution (128x96) intrinsics and extrinsics of ``views`` cameras on a line."""
    k = K_SMALL.clone()
    k[:2] *= 4
    intr = k.expand(batch, views, 3, 3).clone().float()
    extr = torch.eye(4).expand(batch, views, 4, 4).clone()
    for view in range(views):
        extr[:, view, 0, 3] = -40.0 * view
        angle = math.radians(2.0 * view)
        extr[:, view, 0, 0] = extr[:, view, 2, 2] = math.cos(angle)
        extr[:, view, 0, 2], extr[:, view, 2, 0] = math.sin(angle), -math.sin(angle)
    return intr, extr


def run_model(model: M3VSNet, views: int, depth_num: int = 8, batch: int = 1) -> dict:
    intr, extr = small_rig(views, batch)
    proj, inv_k = network_inputs(intr, extr)
    images = normalise_images(torch.rand(batch, views, 3, 96, 128))
    depth_values = torch.linspace(500.0, 800.0, depth_num).expand(batch, depth_num)
    return model(images, proj, depth_values, inv_k)


@pytest.mark.parametrize("feature", ["pyramid", "plain"])
@pytest.mark.parametrize("normal_depth", [True, False])
def test_output_shapes_for_any_number_of_views(feature, normal_depth):
    torch.manual_seed(0)
    model = M3VSNet(feature=feature, normal_depth=normal_depth).eval()
    for views in (2, 3, 4):
        with torch.no_grad():
            out = run_model(model, views, batch=2 if views == 3 else 1)
        batch = 2 if views == 3 else 1
        assert set(out) == {"depth", "depth_initial", "confidence"}
        for value in out.values():
            assert value.shape == (batch, 24, 32) and torch.isfinite(value).all()
        assert torch.all((out["depth_initial"] >= 500.0 - 1e-3) & (out["depth_initial"] <= 800.0 + 1e-3))
        assert torch.all((out["confidence"] > 0) & (out["confidence"] <= 1.0 + 1e-5))
        if not normal_depth:
            assert torch.equal(out["depth"], out["depth_initial"])
    assert model.config == {"feature": feature, "normal_depth": normal_depth, "alpha1": 0.1}
    assert M3VSNet(**model.config).config == model.config


def test_backward_reaches_every_parameter():
    torch.manual_seed(0)
    model = M3VSNet().train()
    out = run_model(model, 3)
    out["depth"].mean().backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


def test_pyramid_has_eleven_conv_bn_relu_layers_with_strides_at_3_6_9():
    feature = M3VSNet(feature="pyramid").feature
    layers = list(feature.bottom_up)
    assert len(layers) == 11
    for index, layer in enumerate(layers, start=1):
        conv, bn, relu = layer
        assert isinstance(conv, torch.nn.Conv2d) and isinstance(bn, torch.nn.BatchNorm2d) \
            and isinstance(relu, torch.nn.ReLU)
        assert conv.stride == ((2, 2) if index in (3, 6, 9) else (1, 1)), index
    # scales 1, 1/2, 1/4, 1/8 and a 32-channel 1/4 output
    x = torch.rand(1, 3, 64, 96)
    sizes = []
    with torch.no_grad():
        for layer in layers:
            x = layer.eval()(x)
            sizes.append(tuple(x.shape[-2:]))
        out = feature.eval()(torch.rand(1, 3, 64, 96))
    assert sizes[1] == (64, 96) and sizes[4] == (32, 48) and sizes[7] == (16, 24) and sizes[10] == (8, 12)
    assert out.shape == (1, 32, 16, 24)


def test_plain_feature_net_is_mvsnets_eight_layers():
    convs = [m for m in M3VSNet(feature="plain").feature.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 8
    assert [c.stride[0] for c in convs] == [1, 1, 2, 1, 1, 2, 1, 1]


def test_no_matrix_inverse_inside_forward(monkeypatch):
    model = M3VSNet().eval()
    intr, extr = small_rig(3)
    proj, inv_k = network_inputs(intr, extr)      # the inverse happens here, outside the network

    def forbidden(*args, **kwargs):
        raise AssertionError("matrix inverse called inside forward")

    for name in ("inverse", "pinverse"):
        monkeypatch.setattr(torch, name, forbidden)
        monkeypatch.setattr(torch.Tensor, name, forbidden)
    for name in ("inv", "inv_ex", "pinv", "solve", "solve_ex"):
        monkeypatch.setattr(torch.linalg, name, forbidden)
    images = normalise_images(torch.rand(1, 3, 3, 64, 64))
    depth_values = torch.linspace(500.0, 800.0, 8)[None]
    with torch.no_grad():
        out = model(images, proj, depth_values, inv_k)
        traced = torch.jit.trace(model, (images, proj, depth_values, inv_k), strict=False, check_trace=False)
    graph = str(traced.inlined_graph)
    assert "inverse" not in graph and "linalg_inv" not in graph and "linalg_solve" not in graph
    assert torch.isfinite(out["depth"]).all()


def test_confidence_sums_four_hypotheses_around_the_floored_expected_index():
    prob = torch.zeros(1, 8, 1, 3)
    prob[0, :4, 0, 0] = torch.tensor([0.1, 0.2, 0.3, 0.4])       # expected index 2.0 -> hypotheses 1..4
    prob[0, 0, 0, 1] = 1.0                                        # index 0 -> hypotheses -1..2
    prob[0, 5, 0, 2], prob[0, 7, 0, 2] = 0.5, 0.5                # index 6.0 -> 5..8 (clipped)
    torch.testing.assert_close(network.depth_confidence(prob)[0, 0], torch.tensor([0.9, 1.0, 1.0]))
    prob = torch.zeros(1, 8, 1, 1)
    prob[0, 2, 0, 0], prob[0, 7, 0, 0] = 0.7, 0.3                # expected 3.5 -> 2..5 -> 0.7
    torch.testing.assert_close(network.depth_confidence(prob)[0, 0, 0], torch.tensor(0.7))


# --- normal-depth consistency ------------------------------------------------------------------
def plane_depth(normal: np.ndarray, offset: float, height: int, width: int) -> torch.Tensor:
    """Depth of the plane ``normal . X = offset`` (camera frame) seen through K_SMALL."""
    inv_k = np.linalg.inv(K_SMALL.numpy())
    uu, vv = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ inv_k.T
    return torch.from_numpy(offset / (rays @ normal))[None]


def test_normals_of_a_plane_are_exact_everywhere():
    normal = np.array([0.3, -0.2, -1.0])
    normal /= np.linalg.norm(normal)
    depth = plane_depth(normal, -600.0, 24, 32)
    inv_k = torch.linalg.inv(K_SMALL)[None]
    got = network.normals_from_depth(depth, inv_k)
    assert got.shape == (1, 3, 24, 32)
    err = (got[0].permute(1, 2, 0).numpy() - normal).__abs__().max()
    assert err < 1e-6


def test_normals_of_a_sphere_match_the_analytic_normals():
    center, radius = np.array([3.0, -2.0, 60.0]), 25.0
    height, width = 48, 64
    inv_k = np.linalg.inv(K_SMALL.numpy())
    uu, vv = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ inv_k.T                # z = 1
    a = (rays * rays).sum(-1)
    b = -2.0 * rays @ center
    c = center @ center - radius ** 2
    disc = b * b - 4 * a * c
    hit = disc > 0
    depth = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a), 200.0)   # background plane behind
    points = rays * depth[..., None]
    analytic = (points - center) / radius
    got = network.normals_from_depth(torch.from_numpy(depth)[None], torch.from_numpy(inv_k)[None])[0]
    got = got.permute(1, 2, 0).numpy()
    # pixels whose 3x3 neighbourhood is all on the sphere (well inside the silhouette)
    inner = hit.copy()
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            inner &= np.roll(np.roll(hit, dv, 0), du, 1)
    view_cos = -(analytic * rays / np.linalg.norm(rays, axis=-1, keepdims=True)).sum(-1)
    inner &= view_cos > 0.5                       # seen less obliquely than 60 degrees
    assert inner.sum() > 1000
    angle = np.degrees(np.arccos(np.clip((got[inner] * analytic[inner]).sum(-1), -1, 1)))
    assert angle.max() < 1.5 and angle.mean() < 0.15
    # facing the camera: the finite-difference normal converges to the analytic one
    centre = (height // 2, width // 2)
    assert angle_at(got, analytic, centre) < 0.02


def angle_at(a: np.ndarray, b: np.ndarray, pixel: tuple[int, int]) -> float:
    return float(np.degrees(np.arccos(np.clip((a[pixel] * b[pixel]).sum(), -1, 1))))


def test_depth_from_normals_reproduces_a_plane():
    normal = np.array([-0.25, 0.35, -1.0])
    normal /= np.linalg.norm(normal)
    depth = plane_depth(normal, -700.0, 24, 32)
    inv_k = torch.linalg.inv(K_SMALL)[None]
    torch.manual_seed(1)
    image = torch.rand(1, 3, 24, 32, dtype=torch.float64)                   # uneven weights
    refined, normals = network.refine_depth(depth, inv_k, image, alpha=0.1)
    torch.testing.assert_close(refined, depth, rtol=1e-9, atol=1e-9)
    candidates = network.depth_candidates_from_normals(depth, normals, inv_k)
    torch.testing.assert_close(candidates, depth.expand(1, 8, 24, 32).contiguous(), rtol=1e-9, atol=1e-9)


def test_neighbour_weights_are_eight_distinct_maps():
    torch.manual_seed(0)
    image = torch.rand(1, 3, 16, 16)
    weights = network.neighbour_weights(image, alpha=5.0)
    assert weights.shape == (1, 8, 16, 16)
    torch.testing.assert_close(weights.sum(1), torch.ones(1, 16, 16))
    for i in range(8):
        for j in range(i + 1, 8):
            assert not torch.allclose(weights[:, i], weights[:, j]), (i, j)
    # a vertical edge: a pixel just left of it trusts its west neighbour more than its east one
    edge = torch.zeros(1, 3, 8, 8)
    edge[..., 4:] = 1.0
    w = network.neighbour_weights(edge, alpha=5.0)[0, :, 4, 3]
    east, west = network.NEIGHBOUR_OFFSETS.index((1, 0)), network.NEIGHBOUR_OFFSETS.index((-1, 0))
    assert w[west] > 10 * w[east]


def test_weights_respond_to_image_edges_at_the_papers_alpha():
    """alpha1 = 0.1 on 0..255 intensities: a 10 % step (25 grey levels) cuts a neighbour's weight 13-fold."""
    edge = torch.zeros(1, 3, 8, 8)
    edge[..., 4:] = 0.1
    w = network.neighbour_weights(edge, alpha=0.1)[0, :, 4, 3]
    east, west = network.NEIGHBOUR_OFFSETS.index((1, 0)), network.NEIGHBOUR_OFFSETS.index((-1, 0))
    assert w[west] > 10 * w[east]
    assert torch.isfinite(network.neighbour_weights(torch.rand(1, 3, 8, 8), alpha=50.0)).all()  # no underflow


def _two_planes(normal_near, normal_far, height=24, width=32):
    near = plane_depth(np.asarray(normal_near, float) / np.linalg.norm(normal_near), -500.0, height, width)
    far = plane_depth(np.asarray(normal_far, float) / np.linalg.norm(normal_far), -700.0, height, width)
    return torch.cat([near[..., :16], far[..., 16:]], dim=-1)


@pytest.mark.parametrize("image_edge", [True, False], ids=["image-edge", "textureless"])
@pytest.mark.parametrize("alpha", [0.1, 0.0])
@pytest.mark.parametrize("slanted", [False, True], ids=["fronto", "slanted"])
def test_refinement_keeps_a_depth_step_in_every_column(image_edge, alpha, slanted):
    """Two planes (500 and 700 mm) meeting at column 16: every column of the refined map is its plane's
    depth, with the paper's alpha1 = 0.1 or none, with or without an image edge at the step."""
    normals = ([0.2, -0.1, -1.0], [-0.3, 0.2, -1.0]) if slanted else ([0.0, 0.0, -1.0], [0.0, 0.0, -1.0])
    depth = _two_planes(*normals)
    image = torch.zeros(1, 3, *depth.shape[-2:], dtype=torch.float64)
    if image_edge:
        image[..., 16:] = 1.0
    inv_k = torch.linalg.inv(K_SMALL)[None]
    refined, _ = network.refine_depth(depth, inv_k, image, alpha=alpha)
    error_per_column = (refined - depth).abs().amax(dim=(0, 1))
    assert error_per_column.max() < 1e-6, error_per_column


def test_refinement_smooths_noise_within_a_surface():
    """On one plane with noise, the refinement pulls a depth spike toward its neighbours' plane."""
    depth = plane_depth(np.array([0.1, -0.2, -1.0]) / np.linalg.norm([0.1, -0.2, -1.0]), -600.0, 24, 32)
    spiked = depth.clone()
    spiked[0, 12, 12] += 6.0                             # 1 % off: within the surface, not an edge
    inv_k = torch.linalg.inv(K_SMALL)[None]
    refined, _ = network.refine_depth(spiked, inv_k, torch.zeros(1, 3, 24, 32, dtype=torch.float64), alpha=0.1)
    # a quarter of the spike is left (the neighbours' normals see it too); its 8 neighbours stay close
    assert abs(float(refined[0, 12, 12] - depth[0, 12, 12])) < 2.0
    assert float((refined - depth)[0, 11:14, 11:14].abs().max()) < 2.0
