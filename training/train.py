"""The unsupervised training loop of M3VSNet (section 4.1.1 of the paper).

One process or many (``torchrun``: DistributedDataParallel, env:// initialisation when
``WORLD_SIZE`` is set, NCCL on GPUs, Gloo on CPUs).  Rank 0 alone writes the log, the
checkpoints and the validation results.  A run directory holds::

    RUN/config.json          the TrainConfig of the run
    RUN/last.pt              the newest checkpoint (every ``checkpoint_every`` steps and each epoch end)
    RUN/epoch_{e:03d}.pt     the checkpoint at the end of epoch e (1-based), kept
    RUN/best.pt              with ``keep_best``: the checkpoint of the lowest validation loss so far
    RUN/train_log.csv        every loss term of every ``log_every``-th step
    RUN/validation.csv       depth metrics (where ground truth exists) and losses per validation
    RUN/tensorboard/         the same scalars, only when the tensorboard package is installed

``resume=True`` continues from ``RUN/last.pt`` at exactly the step it holds: model, optimiser,
random states and the position in the epoch's (seeded) data order; the learning rate is a function
of the epoch or of the run's progress (:func:`learning_rate`, set before every step).  Validation runs at
the start, at epoch ends (``val_every_epochs``), every ``val_every_steps`` steps and at the end.
``init_from`` starts a new run (step 0, a fresh schedule) from another checkpoint's weights and, with
``init_optimizer``, its optimiser moments (fine-tuning, :mod:`m3vsnet.adaptation`).  The ground truth of a
dataset is never given to the loss; it only feeds the validation metrics.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from m3vsnet.runtime.engine.backends import cpu_has_bf16
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.synthetic import make_synthetic_scene
from m3vsnet.training import vgg as vgg_module
from m3vsnet.training.checkpoint import load_checkpoint, load_model_state
from m3vsnet.training.config import TrainConfig
from m3vsnet.training.datasets import build_dataset, detect_data_kind
from m3vsnet.training.distributed import Distributed, all_mean, setup_distributed
from m3vsnet.training.evaluation import depth_error_counts, forward_and_loss, to_device, validation_dataset
from m3vsnet.training.loss import LossConfig, MultiMetricLoss
from m3vsnet.training.network import M3VSNet
from m3vsnet.training.records import RunRecords
from m3vsnet.training.sampling import ResumableSampler, seed_everything, seed_worker, set_rng_state

log = logging.getLogger("m3vsnet")

#: Model fields of TrainConfig: a resumed run must not change them.
MODEL_FIELDS = ("feature", "normal_depth", "alpha1")
#: Terms shown on the progress bar (the CSV log has all of them).
PROGRESS_TERMS = ("photo", "gradient", "ssim", "smooth", "feature", "pseudo", "depth_mae")
#: The checkpoint of the lowest validation loss so far (``keep_best``).
BEST_NAME = "best.pt"


# --- the run's parts ----------------------------------------------------------------------------
def build_loss(config: TrainConfig, device: torch.device):
    """The MultiMetricLoss of the config (VGG16 with real ImageNet weights when the feature loss is on)."""
    loss_config = loss_config_from(config)
    vgg = load_feature_vgg(config) if config.feature_loss else None
    return MultiMetricLoss(loss_config, vgg).to(device)


def loss_config_from(config: TrainConfig):
    """The LossConfig: the paper's weights, the config's on/off switches and ``loss_weights`` overrides."""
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
    path = Path(config.vgg_weights) if config.vgg_weights else Path(vgg_module.default_vgg16_path())
    if not path.is_file():
        raise InputError("the feature-wise loss needs ImageNet VGG16 weights and there are none here: "
                         "run `m3vsnet fetch-weights vgg16` (or pass --vgg-weights FILE; "
                         "--no-feature-loss trains without the feature-wise loss)", path)
    return vgg_module.VGG16Features.from_file(path)


def learning_rate(config: TrainConfig, epoch: int, progress: float = 0.0) -> float:
    """The learning rate of a step in ``epoch``, ``progress`` (0..1) of the way through the run.

    ``lr_schedule`` ``step``, the paper's: ``lr`` for the first epoch, then multiplied by ``lr_decay`` at
    epoch 1 and every ``lr_decay_epochs`` after it (1e-3; 5e-4 for epochs 2-3; 2.5e-4 for epochs 4-5; ...).
    ``cosine``: from ``lr`` down to ``lr * lr_final_ratio`` along half a cosine over the run (adaptation's:
    its steps are few and an epoch is a handful of views)."""
    if config.lr_schedule == "cosine":
        final = config.lr * config.lr_final_ratio
        return final + 0.5 * (config.lr - final) * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
    decays = -(-epoch // config.lr_decay_epochs)  # ceil(epoch / lr_decay_epochs)
    return config.lr * config.lr_decay ** decays


def _set_learning_rate(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def build_model(config: TrainConfig):
    return M3VSNet(feature=config.feature, normal_depth=config.normal_depth, alpha1=config.alpha1)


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


def plan_steps(config: TrainConfig, sampler: ResumableSampler, batch_per_rank: int) -> StepPlan:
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


def optimisation_step(model, loss_fn, optimizer, batch: dict, config: TrainConfig, info: Distributed,
                      step: int) -> tuple[dict, list[str], torch.Tensor]:
    """One step: forward, the loss (ground truth kept out of it), backward, update.  Returns the step's terms,
    their names (plus ``depth_mae`` where the batch has ground truth, for the log) and the mean over ranks
    of the total followed by the terms."""
    batch = to_device(batch, info.device)
    depth_gt = batch.pop("depth_gt", None)  # ground truth never reaches the loss
    total, terms, outputs = forward_and_loss(model, loss_fn, batch, config.pseudo_label_weight,
                                              config.pseudo_label_cap)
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
    values = all_mean(torch.stack([total.detach()] + [terms[n].detach().reshape(()) for n in names]), info)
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
        model = DistributedDataParallel(model, device_ids=[info.device.index] if info.device.type == "cuda" else None)
    model.train()
    return model, loss_fn, optimizer, position


def check_bf16(config: TrainConfig, info: Distributed) -> None:
    """Turn ``bf16`` off, with a warning, on a CPU without bf16 units (AMX or AVX512-BF16): there the
    autocast emulates bfloat16 and a step takes several times longer than in float32 (8x for a 3D
    convolution on an AVX2 CPU)."""
    if config.bf16 and info.device.type == "cpu" and not cpu_has_bf16():
        log.warning("bf16 was asked for, but this CPU has no bf16 units (AMX or AVX512-BF16), where bfloat16 is "
                    "emulated and slower: training in float32")
        config.bf16 = False


def prepare_data(config: TrainConfig, info: Distributed) -> tuple[str, Dataset, ResumableSampler, StepPlan]:
    """Threads, determinism and seeds; the training set, its sampler and the run's step plan."""
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    check_bf16(config, info)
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


def _drop_stale_best(best: Path, step: int) -> None:
    """Remove a best.pt from past the step a run resumes at: a trajectory it no longer follows (its
    validation rows are dropped too)."""
    if best.is_file() and int(load_checkpoint(best)["step"]) > step:
        best.unlink()


def _log_start(config: TrainConfig, train_set: Dataset, kind: str, plan: StepPlan, out_dir: Path) -> None:
    budget = (f"{plan.total_steps} steps in all" if config.max_steps or not config.max_minutes
              else f"for {config.max_minutes:g} minutes")
    log.info("training on %d samples (%s), %d steps per epoch, %s; run folder %s",
             len(train_set), kind, plan.steps_per_epoch, budget, out_dir)
    if hasattr(train_set, "describe_sampling"):
        log.info("%s", train_set.describe_sampling())


def run_progress(config: TrainConfig, step: int, plan: StepPlan, began: float) -> float:
    """How far the run is, in [0, 1]: its share of the steps (of ``lr_total_steps`` when given), or with a
    time limit the share of the time if that is further (the cosine schedule's clock)."""
    done = step / max(config.lr_total_steps or plan.total_steps, 1)
    if config.max_minutes > 0:
        done = max(done if config.max_steps else 0.0, (time.monotonic() - began) / (60.0 * config.max_minutes))
    return min(max(done, 0.0), 1.0)


def _time_is_up(config: TrainConfig, began: float, info: Distributed) -> bool:
    """Whether ``max_minutes`` have passed since ``began`` (on every rank alike)."""
    stop = config.max_minutes > 0 and time.monotonic() - began >= 60.0 * config.max_minutes
    if info.active:  # every rank stops at the same step
        stop = bool(all_mean(torch.tensor(float(stop), device=info.device), info) > 0)
    return stop


def train(config: TrainConfig, out_dir: str | os.PathLike, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train M3VSNet without ground truth; see the module docstring for what the run directory holds."""
    config.validate_values()
    out_dir = Path(out_dir)
    if not config.data:
        raise InputError("no training data given (--data PATH)")
    info = setup_distributed(config.device)
    try:
        kind, train_set, sampler, plan = prepare_data(config, info)
        last_path = out_dir / "last.pt"
        model, loss_fn, optimizer, (step, epoch, epoch_step) = build_training(config, last_path, resume, info)
        val_set = validation_dataset(config, train_set, kind) if info.is_main and config.validate else None
        records = RunRecords(config, out_dir, step if resume else None, val_set, info)
        if info.is_main:
            _log_start(config, train_set, kind, plan, out_dir)
            if resume:
                _drop_stale_best(out_dir / BEST_NAME, step)

        def save(path: Path) -> None:
            records.checkpoint(path, model, optimizer, step, epoch, epoch_step, plan.steps_per_epoch)

        def validation(at_epoch: float) -> None:  # once per step; best.pt follows the lowest loss (keep_best)
            lowest = records.validated_step != step and records.validation(model, loss_fn, step, at_epoch,
                                                                            plan.batch_per_rank)
            if lowest and config.keep_best:
                save(out_dir / BEST_NAME)

        began = time.monotonic()
        if not resume:
            validation(0.0)
        if info.active:
            dist.barrier()
        bar = tqdm(total=plan.total_steps, initial=step, file=sys.stderr, disable=not (progress and info.is_main),
                   dynamic_ncols=True, desc="train", unit="step")
        finished = step >= plan.total_steps
        while not finished and epoch < config.epochs:
            loader = _epoch_loader(config, sampler, train_set, epoch, epoch_step, plan, info)
            started = time.perf_counter()
            for batch in loader:
                _set_learning_rate(optimizer, learning_rate(config, epoch, run_progress(config, step, plan, began)))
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
                finished = step >= plan.total_steps or _time_is_up(config, began, info)
                if config.val_every_steps and step % config.val_every_steps == 0 and not finished:
                    validation(row["epoch"])
                if finished:
                    break
            if epoch_step >= plan.steps_per_epoch:  # the epoch is complete
                epoch += 1
                epoch_step = 0
                save(last_path)
                if config.epoch_checkpoints:
                    save(out_dir / f"epoch_{epoch:03d}.pt")
                if config.validate and (epoch % config.val_every_epochs == 0 or epoch == config.epochs or finished):
                    validation(float(epoch))
            elif finished:
                save(last_path)
                validation(epoch + epoch_step / plan.steps_per_epoch)
            if info.active:
                dist.barrier()
        bar.close()
        records.close()
        return TrainResult(step, epoch, last_path if info.is_main and last_path.exists() else None,
                           records.history, records.validations)
    finally:
        if info.initialised:
            dist.destroy_process_group()


def _epoch_loader(config: TrainConfig, sampler: ResumableSampler, train_set: Dataset, epoch: int,
                  epoch_step: int, plan: StepPlan, info: Distributed) -> DataLoader:
    """The epoch's data order (from ``epoch_step`` on) and crop windows, and its loader."""
    sampler.set_epoch(epoch, epoch_step, plan.steps_per_epoch)
    if hasattr(train_set, "set_epoch"):  # the epoch's crop windows
        train_set.set_epoch(epoch)
    return DataLoader(train_set, batch_size=plan.batch_per_rank, sampler=sampler, num_workers=config.workers,
                      pin_memory=info.device.type == "cuda", drop_last=True,
                      worker_init_fn=seed_worker, generator=torch.Generator().manual_seed(config.seed + epoch))


def ensure_synthetic_scenes(config: TrainConfig, info: Distributed) -> None:
    """Generate ``config.synthesize`` synthetic scenes into ``config.data`` when it holds none (rank 0)."""
    root = Path(config.data)
    if info.is_main:
        existing = [p for p in root.iterdir() if p.is_dir() and (p / "cams").is_dir()] if root.is_dir() else []
        if not existing:
            width, height = (config.synth_size + [512])[:2] if len(config.synth_size) == 1 else config.synth_size[:2]
            for index in range(config.synthesize):
                make_synthetic_scene(root / f"synthetic_{index:03d}", seed=config.seed + index, width=width,
                                     height=height, num_views=config.synth_views)
            log.info("generated %d synthetic scenes in %s", config.synthesize, root)
    if info.active:
        dist.barrier()
