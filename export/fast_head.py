"""The runtime's head stage: the network's 3D U-Net and outputs, rewritten for onnxruntime's fast kernels.

The same function as :meth:`M3VSNet.depth_from_variance <m3vsnet.training.network.M3VSNet.depth_from_variance>`
(the export checks the two against each other; ``tests/test_fast_head.py`` checks each layer), with the
same weights in rewritten forms, because onnxruntime's CPU kernels differ a lot in speed
(docs/benchmarks.md):

* **depth-major volume.** The variance volume comes as ``(D + 2, h, w, C)``: each depth plane is one
  channels-last image, as :mod:`m3vsnet.runtime.engine.costvolume` writes it, with a zero plane at each end
  (the first convolution's depth padding, written once by the runtime instead of the graph copying
  the volume to add it).  The first 3D convolution (32 -> 8 channels, 2/3 of the network's work) runs
  as one 2D convolution per plane, 32 -> 3 x 8 channels (one set of 8 per depth tap), and the taps are
  summed across neighbouring planes; its BatchNorm is folded into the weights.  onnxruntime runs the
  2D convolution with its blocked direct kernels, much faster than its im2col 3D convolution.
* **sub-pixel transposed convolutions.** Each stride-2 3x3x3 transposed convolution (BatchNorm folded)
  is one 2x2x2 convolution at the input's resolution with 8 x C_out channels, one set per output
  parity, then interleaved into the doubled grid by DepthToSpace, several times faster than onnxruntime's
  ConvTranspose.
* **depth-major output layer.** The last convolution (8 -> 1 channel) runs per plane like the first;
  the full-resolution decoder output is interleaved straight into that layout.
* **softmax written out** (max, exp, sum, divide): :func:`softmax_over_depth`.

The middle of the U-Net (``conv1`` .. ``conv6``) is the network's own modules (onnxruntime fuses their
BatchNorm and ReLU itself).
"""

from __future__ import annotations

import itertools

import torch
import torch.nn as nn
import torch.nn.functional as F

from m3vsnet.training.network import depth_confidence, refine_depth

#: Kernel index of a stride-2, padding-1, output-padding-1, size-3 transposed convolution that takes
#: output parity ``p`` (``0``: even output ``2m``, ``1``: odd ``2m + 1``) from input ``m + t``.
#: Even outputs read only ``x[m]`` (kernel 1); odd outputs read ``x[m]`` (kernel 2) and ``x[m + 1]``
#: (kernel 0).
TRANSPOSED_TAPS: dict[tuple[int, int], int | None] = {(0, 0): 1, (0, 1): None, (1, 0): 2, (1, 1): 0}


def fold_batchnorm(layer: nn.Sequential, transposed: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The weight and bias of a (transposed) convolution followed by its eval-mode BatchNorm, as one
    affine layer: ``bn(conv(x)) = conv_w'(x) + b'``."""
    conv, norm = layer[0], layer[1]
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    shape = (1, -1, 1, 1, 1) if transposed else (-1, 1, 1, 1, 1)
    weight = conv.weight * scale.view(shape)
    bias = norm.bias - norm.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    return weight.detach(), bias.detach()


class PlaneConv3d(nn.Module):
    """A 3x3x3 convolution (stride 1) on a depth-major volume ``(D, C, h, w)``, with an optional ReLU:
    one 2D convolution per plane giving each depth tap's outputs, summed across neighbouring planes.

    ``valid``: the input carries the padding, one extra plane at each end, and the output has ``D - 2``
    planes; otherwise planes beyond the ends read zeros.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, relu: bool, valid: bool = False):
        super().__init__()
        out_channels, in_channels = weight.shape[:2]
        self.out_channels, self.relu, self.valid = out_channels, relu, valid
        self.taps = nn.Conv2d(in_channels, 3 * out_channels, 3, padding=1, bias=False)
        self.taps.weight.data = torch.cat([weight[:, :, tap] for tap in range(3)], 0).contiguous()
        self.register_buffer("bias", bias.reshape(1, -1, 1, 1).clone())

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """``(D, C_in, h, w)`` -> ``(D, C_out, h, w)`` (``D - 2`` when ``valid``):
        ``out[d] = tap0(v[d-1]) + tap1(v[d]) + tap2(v[d+1])``."""
        taps = self.taps(volume)
        o = self.out_channels
        if self.valid:
            below, middle, above = taps[:-2, :o], taps[1:-1, o:2 * o], taps[2:, 2 * o:]
        else:
            zero = torch.zeros_like(taps[:1, :o])
            below = torch.cat([zero, taps[:-1, :o]], 0)
            middle = taps[:, o:2 * o]
            above = torch.cat([taps[1:, 2 * o:], zero], 0)
        out = middle + below + above + self.bias
        return F.relu(out) if self.relu else out


class SubPixelDeconv3d(nn.Module):
    """A stride-2 3x3x3 transposed convolution + BatchNorm + ReLU (:class:`DeconvBnReLU3D`) as a 2x2x2
    convolution at the input's resolution, one set of output channels per output parity, interleaved.

    One volume (batch 1); ``depth_major`` returns the doubled grid as ``(2D, C_out, 2h, 2w)`` instead of
    ``(1, C_out, 2D, 2h, 2w)``.
    """

    def __init__(self, layer: nn.Sequential, depth_major: bool = False):
        super().__init__()
        weight, bias = fold_batchnorm(layer, transposed=True)        # (C_in, C_out, 3, 3, 3)
        in_channels, out_channels = weight.shape[:2]
        # output channel ((pd * C_out + o) * 2 + py) * 2 + px: the depth parity outermost, the (y, x)
        # parities innermost, as DepthToSpace (pixel_shuffle) takes them
        parities = torch.zeros(2, out_channels, 2, 2, in_channels, 2, 2, 2)
        for pd, py, px, td, ty, tx in itertools.product(range(2), repeat=6):  # output parity, input tap
            kd, ky, kx = TRANSPOSED_TAPS[pd, td], TRANSPOSED_TAPS[py, ty], TRANSPOSED_TAPS[px, tx]
            if None not in (kd, ky, kx):
                parities[pd, :, py, px, :, td, ty, tx] = weight[:, :, kd, ky, kx].T
        self.out_channels, self.depth_major = out_channels, depth_major
        self.parities = nn.Conv3d(in_channels, 8 * out_channels, 2)
        self.parities.weight.data = parities.reshape(8 * out_channels, in_channels, 2, 2, 2)
        self.parities.bias.data = bias.view(1, -1, 1, 1).expand(2, out_channels, 2, 2).reshape(-1).clone()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, _, depth, height, width = x.shape
        if batch != 1:
            raise ValueError(f"SubPixelDeconv3d takes one volume, not a batch of {batch}")
        y = F.relu(self.parities(F.pad(x, (0, 1, 0, 1, 0, 1))))     # x[m + 1] past the end reads 0
        # (y, x) parities into the grid: rows d * h + i of plane parity pd become d * 2h + 2i + py
        y = F.pixel_shuffle(y.view(2, 4 * self.out_channels, depth * height, width), 2)
        y = y.view(2, self.out_channels, depth, 2 * height, 2 * width)            # (pd, c, d, 2h, 2w)
        if self.depth_major:  # planes 2d + pd, each (c, 2h, 2w)
            return y.permute(2, 0, 1, 3, 4).reshape(2 * depth, self.out_channels, 2 * height, 2 * width)
        return y.permute(1, 2, 0, 3, 4).reshape(1, self.out_channels, 2 * depth, 2 * height, 2 * width)


class FastHead(nn.Module):
    """``M3VSNet.depth_from_variance`` up to the refinement on a depth-major, channels-last variance volume
    with one zero plane at each end, ``(D + 2, h, w, C)`` (batch 1; the first convolution's depth padding,
    which the runtime writes once instead of the graph copying the volume to add it), and the depth
    hypotheses ``(1, D)`` -> ``(depth_initial, confidence)``, each ``(1, h, w)``.

    The normal-depth refinement is its own stage (:class:`RefineStage`), so that the runtime can run this
    one in bf16 and the refinement, whose error in bf16 was ten times the U-Net's, in fp32.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        reg = model.cost_regularization
        self.model = model
        self.conv0 = PlaneConv3d(*fold_batchnorm(reg.conv0), relu=True, valid=True)
        self.conv7 = SubPixelDeconv3d(reg.conv7)
        self.conv9 = SubPixelDeconv3d(reg.conv9)
        self.conv11 = SubPixelDeconv3d(reg.conv11, depth_major=True)
        self.prob = PlaneConv3d(reg.prob.weight.detach(), reg.prob.bias.detach(), relu=False)

    def logits(self, variance: torch.Tensor) -> torch.Tensor:
        """``(D + 2, h, w, C)`` -> the U-Net's logits ``(1, D, h, w)``."""
        reg = self.model.cost_regularization  # conv1 .. conv6 are used as they are
        conv0 = self.conv0(variance.permute(0, 3, 1, 2))                 # (D, 8, h, w)
        conv2 = reg.conv2(reg.conv1(conv0.permute(1, 0, 2, 3).unsqueeze(0)))
        conv4 = reg.conv4(reg.conv3(conv2))
        x = reg.conv6(reg.conv5(conv4))
        x = conv4 + self.conv7(x)
        x = conv2 + self.conv9(x)
        x = conv0 + self.conv11(x)                                        # depth-major (D, 8, h, w)
        return self.prob(x).squeeze(1).unsqueeze(0)

    def forward(self, variance, depth_values):
        prob_volume = softmax_over_depth(self.logits(variance))
        depth_initial = (prob_volume * depth_values.view(1, -1, 1, 1)).sum(dim=1)   # soft-argmin
        return depth_initial, depth_confidence(prob_volume)


class RefineStage(nn.Module):
    """The runtime's refinement stage: ``depth_initial`` ``(1, h, w)``, the inverse of the depth map's K
    ``(1, 3, 3)`` and the reference's guide ``(1, 3, h, w)`` -> the refined ``depth`` ``(1, h, w)``:
    the network's own :func:`~m3vsnet.training.network.refine_depth` (a model trained without
    normal-depth consistency has no such stage: its depth is ``depth_initial``)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, depth_initial, inv_intrinsics, guide):
        depth, _ = refine_depth(depth_initial, inv_intrinsics, guide, self.model.alpha1)
        return depth


def softmax_over_depth(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over dim 1 of ``(B, D, h, w)`` written out: onnxruntime's Softmax on a non-last axis
    transposes the volume there and back, which costs more than the softmax itself."""
    exp = torch.exp(logits - logits.amax(dim=1, keepdim=True))
    return exp / exp.sum(dim=1, keepdim=True)
