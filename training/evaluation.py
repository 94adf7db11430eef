"""The network and the loss on a batch, and validation: mean losses and, where a dataset has ground truth,
the depth metrics (the ground truth never reaches the loss)."""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from m3vsnet.runtime.errors import InputError
from m3vsnet.training.checkpoint import unwrap_model
from m3vsnet.training.config import TrainConfig
from m3vsnet.training.datasets import WindowGrid, build_dataset
from m3vsnet.training.geometry import network_inputs, normalise_images
from m3vsnet.training.loss import pseudo_label_term

#: Thresholds (in depth units, mm on DTU) of the "share of pixels within" metrics (table 3 of the paper).
DEPTH_THRESHOLDS = (2.0, 4.0, 8.0)


def to_device(batch: dict, device: torch.device) -> dict:
    return {key: value.to(device, non_blocking=True) for key, value in batch.items()}


def forward_and_loss(model, loss_fn, batch: dict, pseudo_label_weight: float = 0.0,
                     pseudo_label_cap: float = 0.0) -> tuple[torch.Tensor, dict, dict]:
    """Run the network on a batch and the unsupervised loss on its refined depth (no ground truth).

    With ``pseudo_label_weight`` > 0 and the batch's ``label_depth`` / ``label_weight`` (self-training),
    the loss adds that weight times the mean of :func:`~m3vsnet.training.loss.pseudo_label_term` on the
    initial and on the refined depth (each sample's term capped at ``pseudo_label_cap`` > 0); ``terms``
    then has ``pseudo`` (that mean) and ``pseudo_fraction``
    (the share of labelled pixels).
    """
    images01 = batch["images"]
    proj, inv_k = network_inputs(batch["intrinsics"], batch["extrinsics"])
    outputs = model(normalise_images(images01), proj, batch["depth_values"], inv_k)
    total, terms = loss_fn(images01, batch["intrinsics"], batch["extrinsics"], outputs["depth"])
    if pseudo_label_weight > 0 and "label_depth" in batch:
        labels, weights, values = batch["label_depth"], batch["label_weight"], batch["depth_values"]
        term = 0.5 * (pseudo_label_term(outputs["depth"], labels, weights, values, cap=pseudo_label_cap)
                      + pseudo_label_term(outputs["depth_initial"], labels, weights, values, cap=pseudo_label_cap))
        total = total + pseudo_label_weight * term
        terms = {**terms, "pseudo": term.detach(),
                 "pseudo_fraction": ((labels > 0) & (weights > 0)).float().mean().detach(), "total": total.detach()}
    return total, terms, outputs


def depth_error_counts(depth: torch.Tensor, depth_gt: torch.Tensor) -> dict[str, float]:
    """Sums over the valid ground-truth pixels: count, |error|, and counts within each threshold."""
    valid = depth_gt > 0
    error = (depth - depth_gt).abs()[valid]
    counts = {"valid_pixels": float(valid.sum()), "abs_error_sum": float(error.sum())}
    for threshold in DEPTH_THRESHOLDS:
        counts[f"within_{threshold:g}"] = float((error < threshold).sum())
    return counts


@torch.no_grad()
def validate(model, loss_fn, dataset: Dataset, batch_size: int, device: torch.device, workers: int = 0) -> dict:
    """Mean losses over ``dataset`` and, where it has ground truth, the depth metrics:
    ``mae`` (mean absolute error) and ``within_2/4/8`` (share of valid pixels under each threshold)."""
    bare = unwrap_model(model)
    was_training = bare.training
    bare.eval()
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers)
    sums: dict[str, float] = {}
    batches = 0
    counts = {"valid_pixels": 0.0, "abs_error_sum": 0.0, **{f"within_{t:g}": 0.0 for t in DEPTH_THRESHOLDS}}
    for batch in loader:
        batch = to_device(batch, device)
        total, terms, outputs = forward_and_loss(bare, loss_fn, batch)
        batches += 1
        sums["loss"] = sums.get("loss", 0.0) + float(total)
        for key, value in terms.items():
            sums[f"loss_{key}"] = sums.get(f"loss_{key}", 0.0) + float(value)
        if "depth_gt" in batch:
            for key, value in depth_error_counts(outputs["depth"], batch["depth_gt"]).items():
                counts[key] += value
    bare.train(was_training)
    result = {key: value / max(batches, 1) for key, value in sums.items()}
    result["samples"] = len(dataset)
    if counts["valid_pixels"] > 0:
        result["mae"] = counts["abs_error_sum"] / counts["valid_pixels"]
        for threshold in DEPTH_THRESHOLDS:
            result[f"within_{threshold:g}"] = counts[f"within_{threshold:g}"] / counts["valid_pixels"]
        result["valid_pixels"] = counts["valid_pixels"]
    return result


def validation_dataset(config: TrainConfig, train_set: Dataset, kind: str) -> Dataset:
    """``val_data`` if given; on DTU the validation scans present; else ``train_set``: at most
    ``val_max_samples`` samples of it, spread; with ``val_windows`` ``grid`` (and windows cut at the images'
    own scale), each as a grid of windows that covers its whole reference image.

    Evaluating on training scenes is sound here: the training never saw their ground truth.
    """
    if config.val_data:
        dataset = build_dataset(config.val_data, "auto", config, validation=True)
    else:
        dataset = train_set
        if getattr(train_set, "crop", None) == "random":  # validation windows stay put
            dataset = copy.copy(train_set)
            dataset.set_crop("centre", config.seed)
        if kind == "dtu":
            try:
                dataset = build_dataset(config.data, "dtu", config, validation=True)
            except InputError:
                dataset = train_set
    picks = list(range(len(dataset)))
    if config.val_max_samples and len(dataset) > config.val_max_samples:
        picks = sorted(set(np.linspace(0, len(dataset) - 1, config.val_max_samples).round().astype(int).tolist()))
    if config.val_windows == "grid" and getattr(dataset, "crop", None) and hasattr(dataset, "sample"):
        return WindowGrid(dataset, picks)  # every part of each picked view's image
    return Subset(dataset, picks) if len(picks) < len(dataset) else dataset
