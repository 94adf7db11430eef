"""The runtime's head in its fast form (export/fast_head.py) is the network's head, layer by layer.

Trained-looking BatchNorm statistics (not the identity of a fresh model) so that the folding is
really exercised; odd sizes so that borders and the transposed convolutions' last rows count.
"""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
import torch.nn as nn  # noqa: E402

from m3vsnet.export.fast_head import FastHead, PlaneConv3d, RefineStage, SubPixelDeconv3d, fold_batchnorm  # noqa: E402
from m3vsnet.training.network import ConvBnReLU3D, DeconvBnReLU3D, M3VSNet  # noqa: E402


def trained_looking(module: nn.Module, seed: int = 0) -> nn.Module:
    """``module`` in eval mode with random BatchNorm statistics and affine parameters."""
    generator = torch.Generator().manual_seed(seed)
    for layer in module.modules():
        if isinstance(layer, nn.modules.batchnorm._BatchNorm):
            n = layer.num_features
            layer.running_mean.copy_(torch.rand(n, generator=generator) * 0.4 - 0.2)
            layer.running_var.copy_(torch.rand(n, generator=generator) * 1.5 + 0.5)
            layer.weight.data.copy_(torch.rand(n, generator=generator) + 0.5)
            layer.bias.data.copy_(torch.rand(n, generator=generator) * 0.4 - 0.2)
    return module.eval()


@pytest.mark.parametrize("valid", [False, True])
def test_plane_convolution_is_the_3d_convolution(valid):
    torch.manual_seed(1)
    layer = trained_looking(ConvBnReLU3D(6, 8))
    volume = torch.randn(1, 6, 9, 7, 11)
    planes = volume[0].permute(1, 0, 2, 3)                            # (D, C, h, w)
    if valid:  # the padding planes come with the input
        planes = torch.cat([torch.zeros_like(planes[:1]), planes, torch.zeros_like(planes[:1])])
    with torch.inference_mode():
        expected = layer(volume)[0].permute(1, 0, 2, 3)
        actual = PlaneConv3d(*fold_batchnorm(layer), relu=True, valid=valid)(planes)
    assert actual.shape == expected.shape
    assert torch.allclose(actual, expected, atol=1e-5)


@pytest.mark.parametrize("depth_major", [False, True])
def test_sub_pixel_deconvolution_is_the_transposed_convolution(depth_major):
    torch.manual_seed(2)
    layer = trained_looking(DeconvBnReLU3D(16, 8))
    x = torch.randn(1, 16, 5, 3, 4)
    with torch.inference_mode():
        expected = layer(x)                                           # (1, 8, 10, 6, 8)
        actual = SubPixelDeconv3d(layer, depth_major=depth_major)(x)
    if depth_major:
        expected = expected[0].permute(1, 0, 2, 3)
    assert actual.shape == expected.shape
    assert torch.allclose(actual, expected, atol=1e-5)
    assert (expected > 0).float().mean() > 0.2                        # not a ReLU-silenced comparison


def test_fast_head_equals_the_network_head():
    torch.manual_seed(3)
    model = trained_looking(M3VSNet(), seed=3)
    model.cost_regularization.prob.weight.data *= 50.0  # peaked probabilities, as a trained model's
    depth_num, height, width = 16, 24, 40
    variance = torch.rand(1, 32, depth_num, height, width) * 0.5
    depth_values = torch.linspace(500.0, 800.0, depth_num)[None]
    k = torch.tensor([[40.0, 0.0, 19.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
    guide = torch.rand(1, 3, height, width)
    with torch.inference_mode():
        expected = model.depth_from_variance(variance, depth_values, torch.linalg.inv(k)[None], guide)
        planes = torch.zeros(depth_num + 2, height, width, 32)       # depth-major, zero end planes
        planes[1:-1] = variance[0].permute(1, 2, 3, 0)
        depth_initial, confidence = FastHead(model).eval()(planes, depth_values)
        depth = RefineStage(model).eval()(depth_initial, torch.linalg.inv(k)[None], guide)
    for name, value in zip(("depth", "depth_initial", "confidence"), (depth, depth_initial, confidence)):
        assert value.shape == (1, height, width)
        assert torch.allclose(value, expected[name], rtol=1e-5, atol=1e-5), name
    assert not torch.allclose(depth, depth_initial)                  # the refinement stage does something
    # the depths spread over the hypotheses (a flat softmax would hide errors in the logits)
    assert expected["depth_initial"].std() > 5.0


def test_in_place_inference_volume_equals_the_differentiable_one():
    """The eval path accumulates the volume in place (as the published code does) without changing it."""
    torch.manual_seed(4)
    model = trained_looking(M3VSNet(), seed=4)
    images = torch.randn(1, 4, 3, 64, 96)
    proj = torch.eye(4).repeat(1, 3, 1, 1)
    proj[0, :, 0, 3] = torch.tensor([-3.0, 2.0, 4.0])
    depth_values = torch.linspace(20.0, 60.0, 8)[None]
    inv_k = torch.linalg.inv(torch.tensor([[30.0, 0.0, 12.0], [0.0, 30.0, 8.0], [0.0, 0.0, 1.0]]))[None]
    with torch.no_grad():
        differentiable = model(images, proj, depth_values, inv_k)
    with torch.inference_mode():
        in_place = model(images, proj, depth_values, inv_k)
    for name in ("depth", "depth_initial", "confidence"):
        assert torch.allclose(in_place[name], differentiable[name], rtol=1e-5, atol=1e-5), name
