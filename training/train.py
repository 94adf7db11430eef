"""The unsupervised training loop of M3VSNet (section 4.1.1 of the paper).

One process or many (``torchrun``: DistributedDataParallel, env:// initialisation when
``WORLD_SIZE`` is set, NCCL on GPUs, Gloo on CPUs).  Rank 0 alone writes the log, the
checkpoints and the validation results.  A run directory holds::

    RUN/config.json          the TrainConfig of the run
    RUN/last.pt              the newest checkpoint (every ``checkpoint_every`` steps and each epoch end)
    RUN/epoch_{e:03d}.pt     the checkpoint at the end of epoch e (1-based), kept
    RUN/train_log.csv        every loss term of every ``log_every``-th step
    RUN/validation.csv       depth metrics (where ground truth exists) and losses per validation
    RUN/tensorboard/         the same scalars, only when the tensorboard package is installed

``resume=True`` continues from ``RUN/last.pt`` at exactly the step it holds: model, optimiser,
random states and the position in the epoch's (seeded) data order; the learning rate is a function
of the epoch (:func:`learning_rate`).  ``init_from`` starts a new run (step 0, a fresh schedule) from
another checkpoint's weights and, with ``init_optimizer``, its optimiser moments (fine-tuning,
:mod:`m3vsnet.adaptation`).  The ground truth
of a dataset is never given to the loss; it only feeds the validation metrics.
"""

from __future__ import annotations

import copy
import csv
import io
import logging
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Sampler, Subset

from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.errors import InputError
from m3vsnet.training.checkpoint import load_checkpoint, load_model_state, save_checkpoint, unwrap_model
from m3vsnet.training.config import TrainConfig
from m3vsnet.training.geometry import network_inputs, normalise_images

log = logging.getLogger("m3vsnet")

#: Thresholds (in depth units, mm on DTU) of the "share of pixels within" metrics (table 3 of the paper).
DEPTH_THRESHOLDS = (2.0, 4.0, 8.0)
#: Model fields of TrainConfig: a resumed run must not change them.
MODEL_FIELDS = ("feature", "normal_depth", "alpha1")
#: Terms shown on the progress bar (the CSV log has all of them).
PROGRESS_TERMS = ("photo", "gradient", "ssim", "smooth", "feature", "pseudo", "depth_mae")


# --- distributed --------------------------------------------------------------------------------
@dataclass
class Distributed:
    """Where this process stands: rank, world size, its device, whether it set up the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    initialised: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> Distributed:
    """Join the process group when started by ``torchrun`` (``WORLD_SIZE`` > 1), pick the device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but no CUDA device is available")
    if use_cuda:
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
        chosen = torch.device("cuda", local_rank % torch.cuda.device_count())
    else:
        chosen = torch.device("cpu")
    initialised = False
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
        initialised = True
    return Distributed(rank, world_size, local_rank, chosen, initialised)


def _all_mean(values: torch.Tensor, info: Distributed) -> torch.Tensor:
    if info.active:
        values = values.clone()
        dist.all_reduce(values)
        values /= info.world_size
    return values


# --- data order ---------------------------------------------------------------------------------
class ResumableSampler(Sampler[int]):
    """Seeded epoch order, split over ranks, that can start part-way through an epoch.

    The order of epoch ``e`` is ``randperm(len, seed + e)``; rank ``r`` of ``w`` takes every
    ``w``-th index from ``r``.  Only whole batches are kept (like ``drop_last``).
    """

    def __init__(self, length: int, batch_size: int, rank: int = 0, world_size: int = 1, seed: int = 0,
                 shuffle: bool = True):
        self.length, self.batch_size, self.rank, self.world_size = length, batch_size, rank, world_size
        self.seed, self.shuffle = seed, shuffle
        self.batches_per_epoch = (length // world_size) // batch_size
        self.epoch, self.start_batch, self.num_batches = 0, 0, self.batches_per_epoch

    def set_epoch(self, epoch: int, start_batch: int = 0, num_batches: int | None = None) -> None:
        self.epoch, self.start_batch = epoch, start_batch
        self.num_batches = self.batches_per_epoch if num_batches is None else min(num_batches, self.batches_per_epoch)

    def indices(self) -> list[int]:
        if self.shuffle:
            order = torch.randperm(self.length, generator=torch.Generator().manual_seed(self.seed + self.epoch))
        else:
            order = torch.arange(self.length)
        mine = order[: (self.length // self.world_size) * self.world_size][self.rank::self.world_size].tolist()
        return mine[self.start_batch * self.batch_size: self.num_batches * self.batch_size]

    def __iter__(self):
        return iter(self.indices())

    def __len__(self) -> int:
        return max(0, (self.num_batches - self.start_batch) * self.batch_size)


# --- the run's parts ----------------------------------------------------------------------------
def build_loss(config: TrainConfig, device: torch.device):
    """The MultiMetricLoss of the config (VGG16 with real ImageNet weights when the feature loss is on)."""
    from m3vsnet.training.loss import MultiMetricLoss

    loss_config = loss_config_from(config)
    vgg = load_feature_vgg(config) if config.feature_loss else None
    return MultiMetricLoss(loss_config, vgg).to(device)


def loss_config_from(config: TrainConfig):
    """The LossConfig: the paper's weights, the config's on/off switches and ``loss_weights`` overrides."""
    from m3vsnet.training.loss import LossConfig

    values = LossConfig().to_dict()
    bad = sorted(set(config.loss_weights) - set(values))
    if bad:
        raise InputError(f"loss_weights names unknown loss option(s) {bad}; known: {sorted(values)}")
    values.update(config.loss_weights)
    values.update(photometric=config.photometric_loss, gradient=config.gradient_loss, ssim=config.ssim_loss,
                  smooth=config.smooth_loss, feature=config.feature_loss,
                  pixel_resolution=config.pixel_loss_resolution, source_aggregation=config.source_aggregation)
    try:
        return LossConfig.from_dict(values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"loss_weights: {exc}") from None


def load_feature_vgg(config: TrainConfig):
    """VGG16 features with ImageNet weights, or an :class:`InputError` telling how to get them (never random)."""
    from m3vsnet.training import vgg as vgg_module

    path = Path(config.vgg_weights) if config.vgg_weights else Path(vgg_module.default_vgg16_path())
    if not path.is_file():
        raise InputError("the feature-wise loss needs ImageNet VGG16 weights and there are none here: "
                         "run `m3vsnet fetch-weights vgg16` (or pass --vgg-weights FILE; "
                         "--no-feature-loss trains without the feature-wise loss)", path)
    return vgg_module.VGG16Features.from_file(path)


def learning_rate(config: TrainConfig, epoch: int) -> float:
    """The paper's schedule: ``lr`` for the first epoch, then multiplied by ``lr_decay`` at epoch 1 and
    every ``lr_decay_epochs`` after it (1e-3; 5e-4 for epochs 2-3; 2.5e-4 for epochs 4-5; ...)."""
    decays = -(-epoch // config.lr_decay_epochs)  # ceil(epoch / lr_decay_epochs)
    return config.lr * config.lr_decay ** decays


def _set_learning_rate(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def build_model(config: TrainConfig):
    from m3vsnet.training.network import M3VSNet

    return M3VSNet(feature=config.feature, normal_depth=config.normal_depth, alpha1=config.alpha1)


def validation_dataset(config: TrainConfig, train_set: Dataset, kind: str) -> Dataset:
    """``val_data`` if given; on DTU the validation scans present; else a spread subset of ``train_set``.

    Evaluating on training scenes is sound here: the training never saw their ground truth.
    """
    from m3vsnet.training.datasets import build_dataset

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
    if config.val_max_samples and len(dataset) > config.val_max_samples:
        picks = np.linspace(0, len(dataset) - 1, config.val_max_samples).round().astype(int)
        dataset = Subset(dataset, sorted(set(picks.tolist())))
    return dataset


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Random states of Python, NumPy and torch (CPU and CUDA) as checkpoint-safe values."""
    np_state = np.random.get_state()
    state = {"python": random.getstate(), "torch": torch.get_rng_state(),
             "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                       int(np_state[3]), float(np_state[4])]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(_as_tuple(state["python"]))
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuple(value):
    return tuple(_as_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value


def to_device(batch: dict, device: torch.device) -> dict:
    return {key: value.to(device, non_blocking=True) for key, value in batch.items()}


def forward_and_loss(model, loss_fn, batch: dict, pseudo_label_weight: float = 0.0) -> tuple[torch.Tensor, dict, dict]:
    """Run the network on a batch and the unsupervised loss on its refined depth (no ground truth).

    With ``pseudo_label_weight`` > 0 and the batch's ``label_depth`` / ``label_weight`` (self-training),
    the loss adds that weight times the mean of :func:`~m3vsnet.training.loss.pseudo_label_term` on the
    initial and on the refined depth; ``terms`` then has ``pseudo`` (that mean) and ``pseudo_fraction``
    (the share of labelled pixels).
    """
    images01 = batch["images"]
    proj, inv_k = network_inputs(batch["intrinsics"], batch["extrinsics"])
    outputs = model(normalise_images(images01), proj, batch["depth_values"], inv_k)
    total, terms = loss_fn(images01, batch["intrinsics"], batch["extrinsics"], outputs["depth"])
    if pseudo_label_weight > 0 and "label_depth" in batch:
        from m3vsnet.training.loss import pseudo_label_term

        labels, weights, values = batch["label_depth"], batch["label_weight"], batch["depth_values"]
        term = 0.5 * (pseudo_label_term(outputs["depth"], labels, weights, values)
                      + pseudo_label_term(outputs["depth_initial"], labels, weights, values))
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


# --- logs ---------------------------------------------------------------------------------------
class CsvLog:
    """Append-only CSV with a header fixed by the first row; on resume, rows after the resumed step are dropped."""

    def __init__(self, path: Path, resume_step: int | None = None):
        self.path = path
        self.columns: list[str] | None = None
        if resume_step is not None and path.is_file():
            rows = list(csv.DictReader(path.open(newline="")))
            kept = [row for row in rows if row.get("step") and int(float(row["step"])) <= resume_step]
            if rows:
                self.columns = list(rows[0].keys())
                buffer = io.StringIO()
                writer = csv.DictWriter(buffer, self.columns)
                writer.writeheader()
                writer.writerows(kept)
                atomic_write_text(path, buffer.getvalue())
        elif path.exists():
            path.unlink()

    def write(self, row: dict) -> None:
        if self.columns is None:
            self.columns = list(row.keys())
            with self.path.open("w", newline="") as handle:
                csv.DictWriter(handle, self.columns).writeheader()
        with self.path.open("a", newline="") as handle:
            csv.DictWriter(handle, self.columns, extrasaction="ignore").writerow(
                {key: _fmt(row.get(key, "")) for key in self.columns})


def _fmt(value):
    return f"{value:.6g}" if isinstance(value, float) else value


def _tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))


# --- the loop -----------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What a run did: its final step, the last checkpoint, the logged steps and validations (rank 0)."""

    step: int
    epoch: int
    checkpoint: Path | None
    history: list[dict]
    validations: list[dict]


@dataclass
class StepPlan:
    """How many steps a run takes: per epoch (a possibly capped pass over the sampler) and in all."""

    batch_per_rank: int
    steps_per_epoch: int
    total_steps: int


def plan_steps(config: TrainConfig, sampler: "ResumableSampler", batch_per_rank: int) -> StepPlan:
    """The run's steps per epoch and in all, from the data, ``steps_per_epoch``, ``epochs`` and ``max_steps``."""
    steps_per_epoch = sampler.batches_per_epoch
    if config.steps_per_epoch > 0:
        steps_per_epoch = min(steps_per_epoch, config.steps_per_epoch)
    total_steps = steps_per_epoch * config.epochs
    if config.max_steps > 0:
        total_steps = min(total_steps, config.max_steps)
    return StepPlan(batch_per_rank, steps_per_epoch, total_steps)


def restore_start(config: TrainConfig, model, optimizer, last_path: Path, resume: bool,
                  info: Distributed) -> tuple[int, int, int]:
    """Load ``init_from`` (a new run) or ``last.pt`` (``resume``) into the model and optimiser; returns the
    (step, epoch, step within the epoch) to go on from."""
    if config.init_from and not resume:
        start = load_checkpoint(config.init_from, map_location=info.device)
        load_model_state(model, start, config.init_from)
        if config.init_optimizer and start.get("optimizer_state"):
            # Adam's moments carried over: a fresh Adam's first updates are ~lr on every weight at once
            optimizer.load_state_dict(start["optimizer_state"])
            _set_learning_rate(optimizer, config.lr)
    if not resume:
        return 0, 0, 0
    if not last_path.is_file():
        raise InputError("nothing to resume: the run folder has no last.pt", last_path.parent)
    state = load_checkpoint(last_path, map_location=info.device)
    saved = state.get("train_config") or {}
    changed = [key for key in MODEL_FIELDS if key in saved and saved[key] != getattr(config, key)]
    if changed:
        raise InputError(f"cannot resume with another model ({', '.join(changed)} differ from the checkpoint)",
                         last_path)
    load_model_state(model, state, last_path)
    optimizer.load_state_dict(state["optimizer_state"])
    step, epoch, epoch_step = int(state["step"]), int(state["epoch"]), int(state.get("epoch_step", 0))
    if "rng" in state and info.is_main:
        set_rng_state(state["rng"])
    else:
        seed_everything(config.seed + info.rank + 7919 * step)
    return step, epoch, epoch_step


class RunRecords:
    """Rank 0's records of a run: ``config.json``, the CSV logs, TensorBoard, validations and checkpoints.

    On other ranks every method does nothing, so the loop calls them unconditionally.
    """

    def __init__(self, config: TrainConfig, out_dir: Path, resume_step: int | None, val_set: Dataset | None,
                 info: Distributed):
        self.config, self.out_dir, self.info, self.val_set = config, out_dir, info, val_set
        self.history: list[dict] = []
        self.validations: list[dict] = []
        self.train_log = self.val_log = self.board = None
        self.last_saved = time.monotonic()
        if info.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
            config.save(out_dir / "config.json")
            self.train_log = CsvLog(out_dir / "train_log.csv", resume_step)
            self.val_log = CsvLog(out_dir / "validation.csv", resume_step)
            self.board = _tensorboard(out_dir)

    def validation(self, model, loss_fn, step: int, at_epoch: float, batch_size: int) -> None:
        """Validate now (when there is a validation set) and log the result."""
        if self.val_set is None or not self.info.is_main:
            return
        result = {"step": step, "epoch": at_epoch,
                  **validate(model, loss_fn, self.val_set, batch_size, self.info.device)}
        self.validations.append(result)
        self.val_log.write(result)
        if self.board is not None:
            for key, value in result.items():
                if key not in ("step", "epoch", "samples"):
                    self.board.add_scalar(f"val/{key}", value, step)
        metrics = "".join(f", {k} {result[k]:.4g}" for k in ("mae", "within_2", "within_4", "within_8") if k in result)
        log.info("validation at step %d: loss %.4f%s", step, result.get("loss", float("nan")), metrics)

    def step_row(self, row: dict, step: int) -> None:
        """Keep one step's row; every ``log_every``-th goes to the CSV log and TensorBoard."""
        if not self.info.is_main:
            return
        self.history.append(row)
        if step % self.config.log_every == 0:
            self.train_log.write(row)
            if self.board is not None:
                for key, value in row.items():
                    if key.startswith("loss") or key == "lr":
                        self.board.add_scalar(f"train/{key}", value, step)

    def checkpoint(self, path: Path, model, optimizer, step: int, epoch: int, epoch_step: int,
                   steps_per_epoch: int) -> None:
        """Save the model, optimiser, position and random states (rank 0)."""
        if not self.info.is_main:
            return
        save_checkpoint(path, model, optimizer, None, step, epoch, self.config,
                        extra={"epoch_step": epoch_step, "rng": rng_state(), "steps_per_epoch": steps_per_epoch})
        self.last_saved = time.monotonic()

    def checkpoint_due(self, step: int) -> bool:
        """Whether ``checkpoint_every`` steps or ``checkpoint_minutes`` have passed since the last one."""
        minutes = self.config.checkpoint_minutes
        return step % self.config.checkpoint_every == 0 or (
            minutes > 0 and time.monotonic() - self.last_saved >= 60.0 * minutes)

    def close(self) -> None:
        if self.board is not None:
            self.board.close()


def optimisation_step(model, loss_fn, optimizer, batch: dict, config: TrainConfig, info: Distributed,
                      step: int) -> tuple[dict, list[str], torch.Tensor]:
    """One step: forward, the loss (ground truth kept out of it), backward, update.  Returns the step's terms,
    their names (plus ``depth_mae`` where the batch has ground truth, for the log) and the mean over ranks
    of the total followed by the terms."""
    batch = to_device(batch, info.device)
    depth_gt = batch.pop("depth_gt", None)  # ground truth never reaches the loss
    total, terms, outputs = forward_and_loss(model, loss_fn, batch, config.pseudo_label_weight)
    if not torch.isfinite(total):
        raise FloatingPointError(f"the loss is {float(total)} at step {step + 1}")
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    names = list(terms)
    if depth_gt is not None:  # a metric of the training batch, for the log only
        counts = depth_error_counts(outputs["depth"].detach(), depth_gt)
        terms = {**terms, "depth_mae": outputs["depth"].new_tensor(
            counts["abs_error_sum"] / max(counts["valid_pixels"], 1.0))}
        names.append("depth_mae")
    values = _all_mean(torch.stack([total.detach()] + [terms[n].detach().reshape(()) for n in names]), info)
    return terms, names, values


def build_training(config: TrainConfig, last_path: Path, resume: bool, info: Distributed):
    """The network (wrapped for DistributedDataParallel when several processes run), the loss, the optimiser
    and the (step, epoch, step within the epoch) the run starts from (:func:`restore_start`)."""
    model = build_model(config).to(info.device)
    model.bf16 = config.bf16
    loss_fn = build_loss(config, info.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    position = restore_start(config, model, optimizer, last_path, resume, info)
    if info.active:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(model, device_ids=[info.device.index] if info.device.type == "cuda" else None)
    model.train()
    return model, loss_fn, optimizer, position


def prepare_data(config: TrainConfig, info: Distributed) -> tuple[str, Dataset, "ResumableSampler", StepPlan]:
    """Threads, determinism and seeds; the training set, its sampler and the run's step plan."""
    from m3vsnet.training.datasets import build_dataset, detect_data_kind

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    if config.batch_size % info.world_size:
        raise InputError(f"batch_size {config.batch_size} must be divisible by the {info.world_size} processes")
    batch_per_rank = config.batch_size // info.world_size
    if config.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
    seed_everything(config.seed + info.rank)
    kind = config.data_kind if config.data_kind != "auto" else detect_data_kind(config.data)
    if kind == "synthetic" and config.synthesize > 0:
        ensure_synthetic_scenes(config, info)
    train_set = build_dataset(config.data, kind, config)
    sampler = ResumableSampler(len(train_set), batch_per_rank, info.rank, info.world_size, config.seed)
    if sampler.batches_per_epoch == 0:
        raise InputError(f"{len(train_set)} samples do not make one batch of {batch_per_rank} "
                         f"on each of {info.world_size} processes", config.data)
    return kind, train_set, sampler, plan_steps(config, sampler, batch_per_rank)


def _show_progress(bar, config: TrainConfig, epoch: int, row: dict, names: list[str], values: torch.Tensor,
                   began: float, steps_done: int) -> None:
    """The bar's loss terms; with a time limit only, its total from the pace so far (the time left)."""
    bar.set_postfix_str(f"ep {epoch + 1} loss {row['loss']:.4f} " + " ".join(
        f"{n} {float(v):.3f}" for n, v in zip(names, values[1:]) if n in PROGRESS_TERMS), refresh=False)
    bar.update(1)
    if config.max_minutes > 0 and not config.max_steps:
        pace = (time.monotonic() - began) / max(steps_done, 1)
        step = int(row["step"])
        bar.total = max(step, step + int((60.0 * config.max_minutes - (time.monotonic() - began)) / pace))


def train(config: TrainConfig, out_dir: str | os.PathLike, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train M3VSNet without ground truth; see the module docstring for what the run directory holds."""
    from tqdm import tqdm

    config.validate_values()
    out_dir = Path(out_dir)
    if not config.data:
        raise InputError("no training data given (--data PATH)")
    info = setup_distributed(config.device)
    try:
        kind, train_set, sampler, plan = prepare_data(config, info)
        batch_per_rank = plan.batch_per_rank

        last_path = out_dir / "last.pt"
        model, loss_fn, optimizer, (step, epoch, epoch_step) = build_training(config, last_path, resume, info)
        val_set = validation_dataset(config, train_set, kind) if info.is_main and config.validate else None
        records = RunRecords(config, out_dir, step if resume else None, val_set, info)
        if info.is_main:
            budget = (f"{plan.total_steps} steps in all" if config.max_steps or not config.max_minutes
                      else f"for {config.max_minutes:g} minutes")
            log.info("training on %d samples (%s), %d steps per epoch, %s; run folder %s",
                     len(train_set), kind, plan.steps_per_epoch, budget, out_dir)

        def save(path: Path) -> None:
            records.checkpoint(path, model, optimizer, step, epoch, epoch_step, plan.steps_per_epoch)

        began = time.monotonic()
        if not resume:
            records.validation(model, loss_fn, step, 0.0, batch_per_rank)
        if info.active:
            dist.barrier()

        bar = tqdm(total=plan.total_steps, initial=step, file=sys.stderr, disable=not (progress and info.is_main),
                   dynamic_ncols=True, desc="train", unit="step")
        finished = step >= plan.total_steps
        while not finished and epoch < config.epochs:
            loader = _epoch_loader(config, optimizer, sampler, train_set, epoch, epoch_step, plan, info)
            started = time.perf_counter()
            for batch in loader:
                _terms, names, values = optimisation_step(model, loss_fn, optimizer, batch, config, info, step)
                step += 1
                epoch_step += 1
                seconds, started = time.perf_counter() - started, time.perf_counter()
                row = {"step": step, "epoch": epoch + epoch_step / plan.steps_per_epoch,
                       "lr": optimizer.param_groups[0]["lr"], "loss": float(values[0]),
                       **{(n if n == "depth_mae" else f"loss_{n}"): float(v) for n, v in zip(names, values[1:])},
                       "seconds": seconds}
                records.step_row(row, step)
                if info.is_main:
                    _show_progress(bar, config, epoch, row, names, values, began, len(records.history))
                    if records.checkpoint_due(step):
                        save(last_path)
                stop = config.max_minutes > 0 and time.monotonic() - began >= 60.0 * config.max_minutes
                if info.active:  # every rank stops at the same step
                    stop = bool(_all_mean(torch.tensor(float(stop), device=info.device), info) > 0)
                if step >= plan.total_steps or stop:
                    finished = True
                    break
            if epoch_step >= plan.steps_per_epoch:  # the epoch is complete
                epoch += 1
                epoch_step = 0
                save(last_path)
                if config.epoch_checkpoints:
                    save(out_dir / f"epoch_{epoch:03d}.pt")
                if config.validate and (epoch % config.val_every_epochs == 0 or epoch == config.epochs or finished):
                    records.validation(model, loss_fn, step, float(epoch), batch_per_rank)
            elif finished:
                save(last_path)
                records.validation(model, loss_fn, step, epoch + epoch_step / plan.steps_per_epoch, batch_per_rank)
            if info.active:
                dist.barrier()
        bar.close()
        records.close()
        return TrainResult(step, epoch, last_path if info.is_main and last_path.exists() else None,
                           records.history, records.validations)
    finally:
        if info.initialised:
            dist.destroy_process_group()


def _epoch_loader(config: TrainConfig, optimizer, sampler: "ResumableSampler", train_set: Dataset, epoch: int,
                  epoch_step: int, plan: StepPlan, info: Distributed) -> DataLoader:
    """The epoch's learning rate, data order (from ``epoch_step`` on) and crop windows, and its loader."""
    _set_learning_rate(optimizer, learning_rate(config, epoch))
    sampler.set_epoch(epoch, epoch_step, plan.steps_per_epoch)
    if hasattr(train_set, "set_epoch"):  # the epoch's crop windows
        train_set.set_epoch(epoch)
    return DataLoader(train_set, batch_size=plan.batch_per_rank, sampler=sampler, num_workers=config.workers,
                      pin_memory=info.device.type == "cuda", drop_last=True,
                      worker_init_fn=_seed_worker, generator=torch.Generator().manual_seed(config.seed + epoch))


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2 ** 32
    np.random.seed(seed)
    random.seed(seed)


def ensure_synthetic_scenes(config: TrainConfig, info: Distributed) -> None:
    """Generate ``config.synthesize`` synthetic scenes into ``config.data`` when it holds none (rank 0)."""
    root = Path(config.data)
    if info.is_main:
        existing = [p for p in root.iterdir() if p.is_dir() and (p / "cams").is_dir()] if root.is_dir() else []
        if not existing:
            from m3vsnet.runtime.synthetic import make_synthetic_scene

            width, height = (config.synth_size + [512])[:2] if len(config.synth_size) == 1 else config.synth_size[:2]
            for index in range(config.synthesize):
                make_synthetic_scene(root / f"synthetic_{index:03d}", seed=config.seed + index, width=width,
                                     height=height, num_views=config.synth_views)
            log.info("generated %d synthetic scenes in %s", config.synthesize, root)
    if info.active:
        dist.barrier()
