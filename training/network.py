"""The M3VSNet network (paper section 3.1 and 3.2).

Pyramid feature aggregation -> variance cost volume by homography warping -> MVSNet's 3D U-Net
-> softmax -> soft-argmin depth and confidence -> normal-depth consistency refinement.

The forward pass takes the relative projections and the reference's inverse intrinsics as
inputs (:func:`m3vsnet.training.geometry.network_inputs`), so it contains no matrix inverse and
exports to ONNX; it has no data-dependent Python control flow and works for any number of views
N >= 2 (source views are folded into the batch).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from m3vsnet.training.geometry import DEPTH_SCALE, denormalise_images, downsample_to_depth_grid, homography_warp

FEATURE_KINDS = ("pyramid", "plain")
#: The 8 neighbours (du, dv) in ring order.  Consecutive pairs (a, b) give a x b pointing towards
#: the camera (image u right, v down, camera z forward).
NEIGHBOUR_OFFSETS: tuple[tuple[int, int], ...] = ((1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1))
#: |N . ray| below this makes a neighbour's plane useless for a pixel (grazing): keep the initial depth.
MIN_PLANE_DENOMINATOR = 1e-3
#: A neighbour whose depth (or whose plane's prediction) differs from the pixel's by more than this
#: fraction of it lies across a depth edge: it is left out of the pixel's normal and refined depth.
DEPTH_EDGE_RATIO = 0.05
#: The image range alpha1 is meant for: ``exp(-alpha1 |grad I|)`` with I on 0..255 (on [0, 1] images
#: alpha1 = 0.1 would give weights between 0.905 and 1, which do not see edges).
IMAGE_RANGE = 255.0
#: Logit of a neighbour left out of the refinement's softmax (finite: no NaN when all are out).
_LEFT_OUT = -1e4
#: Floor of the length a normal is divided by.  A pixel none of whose kept neighbour pairs spans a
#: plane (a border pixel beside a depth edge: its replicated neighbours give zero vectors) sums to a
#: zero vector and gets the zero normal, which no pixel's plane prediction uses (its ``N . r`` is 0).
#: A floor (``max(|n|, eps)``, :func:`torch.nn.functional.normalize`) and not ``|n| + eps``: the
#: exporter's graph optimiser takes an added constant within 1e-8 of zero for ``x + 0`` and drops
#: it, which left ``0 / 0`` (NaN) normals in the ONNX graph.
MIN_NORMAL_LENGTH = 1e-12


class ConvBnReLU(nn.Sequential):
    """2-D convolution (no bias) + BatchNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__(nn.Conv2d(in_channels, out_channels, kernel_size, stride, kernel_size // 2, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))
        self.stride = stride


class ConvBnReLU3D(nn.Sequential):
    """3-D convolution (no bias) + BatchNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__(nn.Conv3d(in_channels, out_channels, 3, stride, 1, bias=False),
                         nn.BatchNorm3d(out_channels), nn.ReLU(inplace=True))


class DeconvBnReLU3D(nn.Sequential):
    """3-D transposed convolution doubling the size + BatchNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1,
                                            bias=False),
                         nn.BatchNorm3d(out_channels), nn.ReLU(inplace=True))


class PyramidFeatureNet(nn.Module):
    """Pyramid feature aggregation of section 3.1.1: 32 channels at 1/4 of the input.

    Bottom-up: 11 Conv-BN-ReLU layers, stride 2 at layers 3, 6 and 9, so that layers 1-2, 3-5,
    6-8 and 9-11 are at scales 1, 1/2, 1/4 and 1/8 (8, 16, 32, 64 channels).  Top-down: the 1/8
    level is upsampled and concatenated with the 1/4 feature, a 1x1 convolution reduces it (32);
    that is upsampled and concatenated with the 1/2 feature, 1x1-reduced (16); the 1/2 level is
    downsampled (3x3 stride-2 Conv-BN-ReLU, which keeps pixel ``i`` at ``2 i``) and concatenated
    with the 1/4 level; a last 1x1 convolution (linear, like MVSNet's output layer) gives 32
    channels.  Upsampling is nearest-neighbour (exact on the stride-2 grid's even pixels).
    """

    def __init__(self) -> None:
        super().__init__()
        channels = [8, 8, 16, 16, 16, 32, 32, 32, 64, 64, 64]
        layers = []
        previous = 3
        for index, out in enumerate(channels, start=1):
            stride = 2 if index in (3, 6, 9) else 1
            layers.append(ConvBnReLU(previous, out, kernel_size=5 if stride == 2 else 3, stride=stride))
            previous = out
        self.bottom_up = nn.ModuleList(layers)
        self.reduce_quarter = ConvBnReLU(64 + 32, 32, kernel_size=1)
        self.reduce_half = ConvBnReLU(32 + 16, 16, kernel_size=1)
        self.down_half = ConvBnReLU(16, 16, kernel_size=3, stride=2)
        self.output = nn.Conv2d(32 + 16, 32, kernel_size=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` -> ``(B, 32, H/4, W/4)``."""
        x = images
        levels = []
        for index, layer in enumerate(self.bottom_up, start=1):
            x = layer(x)
            if index in (5, 8, 11):          # last layer of the 1/2, 1/4 and 1/8 levels
                levels.append(x)
        half, quarter, eighth = levels
        up = F.interpolate(eighth, scale_factor=2.0, mode="nearest")
        quarter_fused = self.reduce_quarter(torch.cat([up, quarter], dim=1))
        up = F.interpolate(quarter_fused, scale_factor=2.0, mode="nearest")
        half_fused = self.reduce_half(torch.cat([up, half], dim=1))
        return self.output(torch.cat([quarter_fused, self.down_half(half_fused)], dim=1))


class PlainFeatureNet(nn.Module):
    """MVSNet's 8-layer feature extractor (the ablation of table 2): 32 channels at 1/4."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            ConvBnReLU(3, 8), ConvBnReLU(8, 8),
            ConvBnReLU(8, 16, kernel_size=5, stride=2), ConvBnReLU(16, 16), ConvBnReLU(16, 16),
            ConvBnReLU(16, 32, kernel_size=5, stride=2), ConvBnReLU(32, 32),
            nn.Conv2d(32, 32, 3, 1, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` -> ``(B, 32, H/4, W/4)``."""
        return self.layers(images)


class CostRegularization(nn.Module):
    """MVSNet's 3D U-Net: 32-channel variance volume -> one logit per depth hypothesis."""

    def __init__(self) -> None:
        super().__init__()
        self.conv0 = ConvBnReLU3D(32, 8)
        self.conv1 = ConvBnReLU3D(8, 16, stride=2)
        self.conv2 = ConvBnReLU3D(16, 16)
        self.conv3 = ConvBnReLU3D(16, 32, stride=2)
        self.conv4 = ConvBnReLU3D(32, 32)
        self.conv5 = ConvBnReLU3D(32, 64, stride=2)
        self.conv6 = ConvBnReLU3D(64, 64)
        self.conv7 = DeconvBnReLU3D(64, 32)
        self.conv9 = DeconvBnReLU3D(32, 16)
        self.conv11 = DeconvBnReLU3D(16, 8)
        self.prob = nn.Conv3d(8, 1, 3, stride=1, padding=1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """``(B, 32, D, h, w)`` -> ``(B, D, h, w)`` logits (D, h, w multiples of 8)."""
        conv0 = self.conv0(volume)
        conv2 = self.conv2(self.conv1(conv0))
        conv4 = self.conv4(self.conv3(conv2))
        x = self.conv6(self.conv5(conv4))
        x = conv4 + self.conv7(x)
        x = conv2 + self.conv9(x)
        x = conv0 + self.conv11(x)
        return self.prob(x).squeeze(1)


# --- normal-depth consistency (section 3.2) ---------------------------------------------------
def _shift(x: torch.Tensor, du: int, dv: int) -> torch.Tensor:
    """Map of ``x`` ``(B, C, H, W)`` at ``(u + du, v + dv)``; edges replicated (|du|, |dv| <= 1)."""
    height, width = x.shape[-2:]
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    return padded[..., 1 + dv:1 + dv + height, 1 + du:1 + du + width]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along dim 1 of ``(B, 3, H, W)`` tensors (written out: exports everywhere)."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=1)


def pixel_rays(inv_intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``K^-1 (u, v, 1)`` for every pixel: ``(B, 3, H, W)`` (camera point at depth 1)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=inv_intrinsics.dtype, device=inv_intrinsics.device),
                          torch.arange(width, dtype=inv_intrinsics.dtype, device=inv_intrinsics.device),
                          indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=0).reshape(1, 3, -1)
    return (inv_intrinsics @ pixels).reshape(-1, 3, height, width)


def same_surface(depth: torch.Tensor, ratio: float = DEPTH_EDGE_RATIO) -> torch.Tensor:
    """Whether each of the 8 neighbours lies on the pixel's surface: ``(B, 8, H, W)`` booleans,
    ``|Z_k - Z_i| <= ratio * Z_i`` for a depth map ``(B, H, W)`` (unit-free, any scene scale)."""
    depth1 = depth.unsqueeze(1)
    return torch.cat([(_shift(depth1, du, dv) - depth1).abs() <= ratio * depth1.abs()
                      for du, dv in NEIGHBOUR_OFFSETS], dim=1)


def normals_from_depth(depth: torch.Tensor, inv_intrinsics: torch.Tensor,
                       same: torch.Tensor | None = None) -> torch.Tensor:
    """Unit normals ``(B, 3, H, W)`` of a depth map ``(B, H, W)`` (camera frame, facing the camera).

    ``P_i = Z_i K^-1 p_i``; for each of the 8 consecutive neighbour pairs (a, b) around a pixel the
    cross product ``(P_a - P_i) x (P_b - P_i)``; their mean, normalised (paper eq. 2-3).  At the
    image border the missing neighbours are replicates of the pixel, so their pairs add nothing.
    ``same`` (:func:`same_surface`) keeps only the pairs whose two neighbours lie on the pixel's
    surface, so that a normal next to a depth edge is not tilted by the other side; a pixel with no
    such pair keeps the mean over all pairs; one with no pair spanning a plane gets the zero normal
    (:data:`MIN_NORMAL_LENGTH`).
    """
    height, width = depth.shape[-2:]
    points = pixel_rays(inv_intrinsics, height, width) * depth.unsqueeze(1)
    vectors = [_shift(points, du, dv) - points for du, dv in NEIGHBOUR_OFFSETS]
    total = torch.zeros_like(points)
    kept = torch.zeros_like(points)
    pairs_kept = torch.zeros_like(points[:, :1])
    for index in range(len(vectors)):
        cross = _cross(vectors[index], vectors[(index + 1) % len(vectors)])
        total = total + cross
        if same is not None:
            pair = (same[:, index:index + 1] & same[:, (index + 1) % len(vectors):(index + 1) % len(vectors) + 1])
            pair = pair.to(points.dtype)
            kept = kept + cross * pair
            pairs_kept = pairs_kept + pair
    if same is not None:
        total = torch.where(pairs_kept > 0, kept, total)
    return F.normalize(total, dim=1, eps=MIN_NORMAL_LENGTH)


def neighbour_logits(image01: torch.Tensor, alpha: float) -> torch.Tensor:
    """``-alpha |I(p + o_k) - I(p)|`` for the 8 neighbours ``(B, 8, H, W)``: the channel mean of the
    absolute difference, on 0..255 (:data:`IMAGE_RANGE`) for an image ``(B, 3, H, W)`` in [0, 1]."""
    return torch.cat([-alpha * IMAGE_RANGE * (_shift(image01, du, dv) - image01).abs().mean(dim=1, keepdim=True)
                      for du, dv in NEIGHBOUR_OFFSETS], dim=1)


def neighbour_weights(image01: torch.Tensor, alpha: float) -> torch.Tensor:
    """Normalised weights ``(B, 8, H, W)`` of the 8 neighbours from the image ``(B, 3, H, W)`` in [0, 1].

    ``w_k = exp(-alpha |I(p + o_k) - I(p)|)`` (:func:`neighbour_logits`), divided by the sum over the
    8 neighbours (a softmax, stable for any alpha).  Each neighbour is its own map.
    """
    return torch.softmax(neighbour_logits(image01, alpha), dim=1)


def depth_candidates_from_normals(depth: torch.Tensor, normals: torch.Tensor,
                                  inv_intrinsics: torch.Tensor) -> torch.Tensor:
    """Depth of each pixel predicted from each neighbour's plane: ``(B, 8, H, W)``.

    Neighbour ``j`` (point ``P_j = Z_j r_j``, normal ``N_j``) predicts pixel ``i``'s depth from
    ``N_j . (Z_j r_j - Z_i r_i) = 0`` (paper eq. 4): ``Z_i = Z_j (N_j . r_j) / (N_j . r_i)``.
    Where the plane is grazing (``|N_j . r_i| < MIN_PLANE_DENOMINATOR``) or the prediction is not
    positive the pixel keeps its own depth.
    """
    height, width = depth.shape[-2:]
    rays = pixel_rays(inv_intrinsics, height, width)
    depth1 = depth.unsqueeze(1)
    candidates = []
    for du, dv in NEIGHBOUR_OFFSETS:
        normal_j = _shift(normals, du, dv)
        numerator = (normal_j * _shift(rays, du, dv)).sum(dim=1, keepdim=True) * _shift(depth1, du, dv)
        denominator = (normal_j * rays).sum(dim=1, keepdim=True)
        usable = denominator.abs() > MIN_PLANE_DENOMINATOR
        safe = torch.where(usable, denominator, torch.ones_like(denominator))
        candidate = numerator / safe
        candidates.append(torch.where(usable & (candidate > 0), candidate, depth1))
    return torch.cat(candidates, dim=1)


def refine_depth(depth: torch.Tensor, inv_intrinsics: torch.Tensor, image01: torch.Tensor,
                 alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal-depth consistency: the refined depth ``(B, H, W)`` and the normals ``(B, 3, H, W)``.

    ``image01`` is the reference image on the depth map's grid, RGB in [0, 1].  The refined depth is
    the image-weighted mean of the 8 neighbours' plane predictions (paper eq. 4-5), edge-preserving:
    neighbours across a depth edge (:data:`DEPTH_EDGE_RATIO`, in depth and in their prediction) are
    left out of the normals and of the mean, and a pixel with none left keeps its depth.
    """
    same = same_surface(depth.detach())
    normals = normals_from_depth(depth, inv_intrinsics, same)
    candidates = depth_candidates_from_normals(depth, normals, inv_intrinsics)
    depth1 = depth.unsqueeze(1).detach()
    kept = same & ((candidates.detach() - depth1).abs() <= DEPTH_EDGE_RATIO * depth1.abs())
    logits = torch.where(kept, neighbour_logits(image01, alpha), torch.full_like(candidates, _LEFT_OUT))
    weights = torch.softmax(logits, dim=1)
    refined = (weights * candidates).sum(dim=1)
    return torch.where(kept.any(dim=1), refined, depth), normals


# --- the network -------------------------------------------------------------------------------
def _volume_in_place() -> bool:
    """Whether the cost volume may be accumulated in place, source by source: in inference mode (no
    autograd), and not while a graph is traced for export (whose number of views stays dynamic)."""
    return (torch.is_inference_mode_enabled() and not torch.jit.is_tracing()
            and not torch.compiler.is_compiling())


def depth_confidence(prob_volume: torch.Tensor) -> torch.Tensor:
    """MVSNet confidence: probability summed over hypotheses ``k-1 .. k+2``, ``k`` = floor of the expected index.

    ``prob_volume`` ``(B, D, H, W)`` -> ``(B, H, W)``.
    """
    depth_num = prob_volume.shape[1]
    sum4 = 4.0 * F.avg_pool3d(F.pad(prob_volume.unsqueeze(1), (0, 0, 0, 0, 1, 2)), (4, 1, 1), stride=1).squeeze(1)
    indices = torch.arange(depth_num, dtype=prob_volume.dtype, device=prob_volume.device).view(1, -1, 1, 1)
    expected = (prob_volume * indices).sum(dim=1, keepdim=True)
    index = torch.clamp(torch.floor(expected), min=0).long()
    index = torch.minimum(index, torch.full_like(index, depth_num - 1))
    return torch.gather(sum4, 1, index).squeeze(1)


class M3VSNet(nn.Module):
    """M3VSNet: depth of the reference view from N >= 2 views.

    ``feature``: "pyramid" (section 3.1.1) or "plain" (MVSNet's extractor); ``normal_depth``:
    refine with the normal-depth consistency (section 3.2); ``alpha1``: its image-gradient weight.
    """

    def __init__(self, feature: str = "pyramid", normal_depth: bool = True, alpha1: float = 0.1) -> None:
        super().__init__()
        if feature not in FEATURE_KINDS:
            raise ValueError(f"feature must be one of {FEATURE_KINDS}, not {feature!r}")
        self.feature_kind = feature
        self.normal_depth = bool(normal_depth)
        self.alpha1 = float(alpha1)
        self.feature = PyramidFeatureNet() if feature == "pyramid" else PlainFeatureNet()
        self.cost_regularization = CostRegularization()
        #: Run the 2D feature network and the 3D U-Net under bfloat16 autocast (training on CPUs with
        #: AMX / AVX512-BF16); the warp, the variance, the softmax and the refinement stay float32.
        self.bf16 = False

    def _reduced_precision(self, tensor: torch.Tensor):
        """bfloat16 autocast on ``tensor``'s device when :attr:`bf16` is set, else a no-op context."""
        return torch.autocast(device_type=tensor.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    @property
    def config(self) -> dict:
        """The constructor arguments (stored in checkpoints to rebuild the model)."""
        return {"feature": self.feature_kind, "normal_depth": self.normal_depth, "alpha1": self.alpha1}

    def forward(self, images: torch.Tensor, proj_matrices: torch.Tensor, depth_values: torch.Tensor,
                inv_intrinsics: torch.Tensor) -> dict[str, torch.Tensor]:
        """Depth maps at 1/4 of the input.

        ``images`` ``(B, N, 3, H, W)`` normalised (``geometry.normalise_images``), H and W multiples
        of 32, view 0 the reference; ``proj_matrices`` ``(B, N-1, 4, 4)`` and ``inv_intrinsics``
        ``(B, 3, 3)`` from ``geometry.network_inputs``; ``depth_values`` ``(B, D)``, D a multiple of 8.
        Returns ``depth`` (refined), ``depth_initial`` and ``confidence``, each ``(B, H/4, W/4)``.
        """
        batch, views, _, height, width = images.shape
        features, guides = self.features_and_guides(images.reshape(batch * views, 3, height, width))
        channels, fh, fw = features.shape[1:]
        features = features.view(batch, views, channels, fh, fw)
        depth_num = depth_values.shape[1]

        ref_volume = features[:, 0].unsqueeze(2).expand(batch, channels, depth_num, fh, fw)
        if _volume_in_place():
            # the published code's inference path: one source at a time, accumulated in place
            volume_sum, volume_sq_sum = ref_volume.clone(), ref_volume.pow(2)
            for index in range(1, views):
                warped = homography_warp(features[:, index], proj_matrices[:, index - 1], depth_values)
                volume_sum += warped
                volume_sq_sum += warped.pow_(2)
                del warped
            variance = volume_sq_sum.div_(views).sub_(volume_sum.div_(views).pow_(2))
        else:
            sources = features[:, 1:].reshape(-1, channels, fh, fw)
            src_depths = depth_values.unsqueeze(1).expand(batch, views - 1, depth_num).reshape(-1, depth_num)
            warped = homography_warp(sources, proj_matrices.reshape(-1, 4, 4), src_depths)
            warped = warped.view(batch, views - 1, channels, depth_num, fh, fw)
            mean = (ref_volume + warped.sum(dim=1)) / views
            mean_sq = (ref_volume * ref_volume + (warped * warped).sum(dim=1)) / views
            variance = mean_sq - mean * mean
        guide = guides.view(batch, views, 3, fh, fw)[:, 0]
        return self.depth_from_variance(variance, depth_values, inv_intrinsics, guide)

    # The two stages of :meth:`forward` around the cost volume (the runtime runs them as separate
    # graphs, building the variance volume itself in tiles: :mod:`m3vsnet.runtime.engine.costvolume`).
    def features_and_guides(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per view ``(V, 3, H, W)`` normalised: the features ``(V, 32, H/4, W/4)`` and the refinement's
        guide, the image in [0, 1] on the depth map's grid ``(V, 3, H/4, W/4)``."""
        guides = downsample_to_depth_grid(denormalise_images(images), DEPTH_SCALE)
        with self._reduced_precision(images):
            features = self.feature(images)
        return features.float(), guides

    def depth_from_variance(self, variance: torch.Tensor, depth_values: torch.Tensor,
                            inv_intrinsics: torch.Tensor, guide: torch.Tensor) -> dict[str, torch.Tensor]:
        """The variance volume ``(B, 32, D, h, w)`` to ``depth``, ``depth_initial`` and ``confidence``
        ``(B, h, w)``: 3D U-Net, softmax, soft-argmin, confidence, normal-depth refinement (with the
        reference's ``guide`` ``(B, 3, h, w)`` and the inverse of the depth map's K)."""
        with self._reduced_precision(variance):
            logits = self.cost_regularization(variance)
        prob_volume = F.softmax(logits.float(), dim=1)
        return self.depth_from_probabilities(prob_volume, depth_values, inv_intrinsics, guide)

    def depth_from_probabilities(self, prob_volume: torch.Tensor, depth_values: torch.Tensor,
                                 inv_intrinsics: torch.Tensor, guide: torch.Tensor) -> dict[str, torch.Tensor]:
        """The probability volume ``(B, D, h, w)`` (softmax over D) to the outputs of :meth:`depth_from_variance`."""
        batch, depth_num = depth_values.shape
        depth_initial = (prob_volume * depth_values.view(batch, depth_num, 1, 1)).sum(dim=1)
        confidence = depth_confidence(prob_volume.detach())
        if self.normal_depth:
            depth, _ = refine_depth(depth_initial, inv_intrinsics, guide, self.alpha1)
        else:
            depth = depth_initial
        return {"depth": depth, "depth_initial": depth_initial, "confidence": confidence}
