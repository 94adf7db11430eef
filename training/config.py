"""Training configuration: the paper's schedule as defaults, JSON in and out, CLI overrides.

Defaults follow section 4.1.1 of the paper (Huang et al., ICIP 2021): 640x512 input,
D = 192, three views (reference + 2 sources), Adam with lr 1e-3 halved every two epochs,
10 epochs, batch 4 (the paper's total over four GPUs; with ``torchrun`` each process takes
``batch_size / world_size`` samples).  Every field can be overridden from the command line
(:func:`add_config_arguments` / :func:`config_from_args`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path

from m3vsnet.runtime.cli.argtypes import add_alias
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.geometry.cameras import DEPTH_SAMPLINGS

DATA_KINDS = ("auto", "dtu", "mvsnet", "synthetic")
FEATURES = ("pyramid", "plain")

#: Where the loss's pixel-wise terms are computed (training.loss.LossConfig.pixel_resolution).
PIXEL_RESOLUTIONS = ("depth", "input")
#: How the loss combines the source views (training.loss.LossConfig.source_aggregation).
SOURCE_AGGREGATIONS = ("sum", "min")
#: Learning-rate schedules (training.train.learning_rate) and validation windows (training.evaluation).
LR_SCHEDULES = ("step", "cosine")
VAL_WINDOWS = ("centre", "grid")
#: Fields whose default changed, and the value a config file written without them was trained with: a run
#: made before the depth-sampling rule (and the recipe's files, the bundled model's) sampled linearly, and a
#: resumed run goes on as it started.
EARLIER_VALUES = {"depth_sampling": "linear"}

@dataclass
class TrainConfig:
    """Everything that defines a training run (saved beside the checkpoints as ``config.json``)."""

    # data
    data: str = ""                       #: DTU layout, an MVSNet-layout scene, or a folder of scenes
    data_kind: str = "auto"              #: auto | dtu | mvsnet | synthetic
    val_data: str = ""                   #: validation data (same kinds); "" = see train.py
    width: int = 640                     #: network input width (multiple of 32)
    height: int = 512                    #: network input height (multiple of 32)
    num_views: int = 3                   #: reference + N-1 sources
    depth_num: int = 192                 #: D, the number of depth hypotheses
    depth_min: float = 0.0               #: > 0: override the near end of every view's range
    depth_max: float = 0.0               #: > 0: override the far end (DTU default: the paper's 425..935)
    #: spacing of the hypotheses: auto (inverse depth where a view's DEPTH_MAX / DEPTH_MIN is above
    #: runtime.geometry.cameras.INVERSE_DEPTH_RATIO, as in inference) | linear | inverse
    depth_sampling: str = "auto"
    native_crop: bool = False            #: train on width x height windows of the images at their own scale
    max_side: int = 0                    #: > 0: first shrink the views to this longer side (inference's --max-side)
    lightings: list[int] = field(default_factory=lambda: list(range(7)))  #: DTU lightings used
    scans: list[int] = field(default_factory=list)       #: DTU scans (empty: MVSNet's train split present)
    val_scans: list[int] = field(default_factory=list)   #: DTU validation scans (empty: MVSNet's val split present)
    val_max_samples: int = 32            #: cap on validation samples per epoch (0 = all)
    synthesize: int = 0                  #: synthetic kind: generate this many scenes into --data if it is empty
    synth_size: list[int] = field(default_factory=lambda: [640, 512])  #: size of generated synthetic scenes
    synth_views: int = 10                #: views per generated synthetic scene

    # model (stored in the checkpoint's model_config)
    feature: str = "pyramid"             #: pyramid (paper) | plain (MVSNet's 8-layer extractor)
    normal_depth: bool = True            #: normal-depth consistency (section 3.2)
    alpha1: float = 0.1                  #: image-gradient weight of the normal-depth refinement
    bf16: bool = False                   #: bfloat16 autocast for the 2D and 3D convolutions (CPUs with AMX/AVX512-BF16, GPUs)

    # loss (the paper's weights; each term can be switched off)
    photometric_loss: bool = True
    gradient_loss: bool = True
    ssim_loss: bool = True
    smooth_loss: bool = True
    feature_loss: bool = True
    #: "input": the pixel-wise terms on the input images, the depth upsampled (the loss ablation's winner,
    #: the bundled model's stage 4 and adaptation); "depth": on the 1/4 depth grid (stages 1-3 of the recipe)
    pixel_loss_resolution: str = "input"
    source_aggregation: str = "sum"      #: sources summed per term (the paper) | "min": per pixel, the best source
    loss_weights: dict = field(default_factory=dict)    #: LossConfig field -> value (e.g. {"lambda1": 0.8})
    vgg_weights: str = ""                #: VGG16 weights file ("" = training.vgg.default_vgg16_path())
    #: self-training: a folder of pseudo-labels (``m3vsnet pseudo-label DATA --out LABELS``) for the training scenes
    pseudo_labels: str = ""
    #: > 0: add this times the weighted smooth L1 of the initial and refined depth against the labels
    #: (in hypothesis spacings, :func:`training.loss.pseudo_label_term`) to the multi-metric loss
    pseudo_label_weight: float = 0.0
    #: a sample's label term (mean smooth L1 in hypothesis spacings) is capped here: past it the sample's labels
    #: are taken for wrong and pull no more (one bad view must not outweigh the unsupervised loss); 0 = no cap
    pseudo_label_cap: float = 8.0

    # optimisation
    epochs: int = 10
    batch_size: int = 4
    lr: float = 1e-3
    lr_decay: float = 0.5                #: multiply the learning rate by this after the first epoch ...
    lr_decay_epochs: int = 2             #: ... and then every this many epochs (the paper: 1e-3, then halved every 2)
    weight_decay: float = 0.0
    max_steps: int = 0                   #: > 0: stop after this many steps in total
    max_minutes: float = 0.0             #: > 0: stop (with a checkpoint) after this many minutes of this process
    lr_schedule: str = "step"            #: step (lr_decay every lr_decay_epochs) | cosine (over the run's steps)
    lr_final_ratio: float = 0.05         #: cosine: the last step's rate, as a share of lr
    lr_total_steps: int = 0              #: cosine: the steps the decay spans (0: the run's; runs in parts)
    init_from: str = ""                  #: start from this checkpoint's weights (a fresh schedule and step)
    init_optimizer: bool = True          #: with init_from: also take its optimiser state (Adam's moments)
    steps_per_epoch: int = 0             #: > 0: cap the steps of an epoch (small machines)

    # bookkeeping
    seed: int = 0
    workers: int = 2
    checkpoint_every: int = 500          #: write last.pt every this many steps (and at every epoch end)
    checkpoint_minutes: float = 0.0      #: > 0: also write last.pt every this many minutes
    epoch_checkpoints: bool = True       #: keep epoch_{e:03d}.pt at every epoch end
    log_every: int = 1                   #: CSV row every this many steps
    validate: bool = True
    val_every_epochs: int = 1            #: validate after every this many epochs (and at the end)
    val_every_steps: int = 0             #: > 0: also validate every this many steps
    #: validation windows: at the centre of each validation view (centre), or a grid of them covering the whole
    #: of each validation view's image (grid; with native_crop)
    val_windows: str = "centre"
    keep_best: bool = False              #: write best.pt at every validation with the lowest loss so far
    deterministic: bool = False          #: torch.use_deterministic_algorithms (slower on GPU)
    device: str = "auto"                 #: auto | cpu | cuda
    threads: int = 0                     #: > 0: torch.set_num_threads

    def validate_values(self) -> None:
        """Raise :class:`InputError` for values that cannot work."""
        problems = []
        if self.data_kind not in DATA_KINDS:
            problems.append(f"data_kind must be one of {DATA_KINDS}, not {self.data_kind!r}")
        if self.feature not in FEATURES:
            problems.append(f"feature must be one of {FEATURES}, not {self.feature!r}")
        if self.width % 32 or self.height % 32 or self.width <= 0 or self.height <= 0:
            problems.append(f"the input size must be positive multiples of 32, not {self.width}x{self.height}")
        if self.num_views < 2:
            problems.append(f"num_views must be at least 2 (a reference and a source), not {self.num_views}")
        if self.depth_num < 2:
            problems.append(f"depth_num must be at least 2, not {self.depth_num}")
        if self.depth_sampling not in DEPTH_SAMPLINGS:
            problems.append(f"depth_sampling must be one of {DEPTH_SAMPLINGS}, not {self.depth_sampling!r}")
        if self.depth_min > 0 and self.depth_max > 0 and self.depth_min >= self.depth_max:
            problems.append(f"depth_min {self.depth_min} must be below depth_max {self.depth_max}")
        if self.batch_size < 1 or self.epochs < 1 or self.lr <= 0:
            problems.append("batch_size and epochs must be at least 1 and lr positive")
        if self.lr_decay_epochs < 1 or not 0 < self.lr_decay <= 1:
            problems.append("lr_decay_epochs must be >= 1 and lr_decay in (0, 1]")
        if self.lr_schedule not in LR_SCHEDULES or not 0 < self.lr_final_ratio <= 1:
            problems.append(f"lr_schedule must be one of {LR_SCHEDULES} and lr_final_ratio in (0, 1]")
        if self.val_windows not in VAL_WINDOWS or self.val_every_steps < 0:
            problems.append(f"val_windows must be one of {VAL_WINDOWS} and val_every_steps not negative")
        if any(light not in range(7) for light in self.lightings) or not self.lightings:
            problems.append(f"lightings must be DTU lights 0..6, not {self.lightings}")
        if not any((self.photometric_loss, self.gradient_loss, self.ssim_loss, self.smooth_loss, self.feature_loss)):
            problems.append("every loss term is switched off")
        if self.pixel_loss_resolution not in PIXEL_RESOLUTIONS:
            problems.append(f"pixel_loss_resolution must be one of {PIXEL_RESOLUTIONS}, "
                            f"not {self.pixel_loss_resolution!r}")
        if self.source_aggregation not in SOURCE_AGGREGATIONS:
            problems.append(f"source_aggregation must be one of {SOURCE_AGGREGATIONS}, "
                            f"not {self.source_aggregation!r}")
        if not self.pseudo_label_weight >= 0:
            problems.append(f"pseudo_label_weight must not be negative, not {self.pseudo_label_weight}")
        if not self.pseudo_label_cap >= 0:
            problems.append(f"pseudo_label_cap must not be negative, not {self.pseudo_label_cap}")
        if self.pseudo_label_weight > 0 and not self.pseudo_labels:
            problems.append("pseudo_label_weight > 0 needs the labels' folder (--pseudo-labels DIR)")
        if self.max_side < 0 or 0 < self.max_side < 32:
            problems.append(f"max_side must be 0 (off) or at least 32, not {self.max_side}")
        if self.max_minutes < 0 or self.checkpoint_minutes < 0:
            problems.append("max_minutes and checkpoint_minutes must not be negative")
        if self.checkpoint_every < 1 or self.log_every < 1 or self.val_every_epochs < 1:
            problems.append("checkpoint_every, log_every and val_every_epochs must be at least 1")
        if problems:
            raise InputError("; ".join(problems))

    # --- JSON ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict, source: str | os.PathLike | None = None) -> "TrainConfig":
        """A config from a dict; unknown keys are an :class:`InputError` (a typo must not pass silently)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InputError(f"unknown training option(s) {unknown}", source)
        config = cls()
        hints = typing.get_type_hints(cls)
        for key, value in values.items():
            try:
                setattr(config, key, _coerce(hints[key], value))
            except (TypeError, ValueError) as exc:
                raise InputError(f"option {key}: {exc}", source) from None
        return config

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TrainConfig":
        """Read a JSON config file (a field it lacks: :data:`EARLIER_VALUES`, else the default)."""
        try:
            values = json.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError("config file is missing", path) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"config file is not valid JSON ({exc})", path) from None
        if not isinstance(values, dict):
            raise InputError("config file must hold a JSON object", path)
        return cls.from_dict({**EARLIER_VALUES, **values}, path)

    def save(self, path: str | os.PathLike) -> None:
        """Write the config as JSON, atomically."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")


def _coerce(hint, value):
    """Check/convert a JSON value to the field's type."""
    origin = typing.get_origin(hint) or hint
    if origin is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no", "on", "off"):
            return value.lower() in ("true", "1", "yes", "on")
        raise TypeError(f"expected true/false, not {value!r}")
    if origin is int:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise TypeError(f"expected an integer, not {value!r}")
        return int(value)
    if origin is float:
        if isinstance(value, bool):
            raise TypeError(f"expected a number, not {value!r}")
        return float(value)
    if origin is str:
        if not isinstance(value, str):
            raise TypeError(f"expected a string, not {value!r}")
        return value
    if origin is list:
        if isinstance(value, str):
            value = [v for v in value.replace("x", ",").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"expected a list, not {value!r}")
        (item,) = typing.get_args(hint) or (int,)
        return [_coerce(item, v) for v in value]
    if origin is dict:
        if isinstance(value, str):
            value = json.loads(value)
        if not isinstance(value, dict):
            raise TypeError(f"expected a JSON object, not {value!r}")
        return dict(value)
    return value


# --- command line ---------------------------------------------------------------------------
#: Fields whose flag is not their name: the names every command uses for the concept (the field's own
#: spelling stays, hidden, as an older one).
FLAG_NAMES = {"num_views": "--views", "synth_views": "--rendered-views"}
#: Fields set only through ``--size WxH`` (their own flags stay, hidden).
SIZE_FIELDS = ("width", "height")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One ``--option`` per TrainConfig field (default None = keep the config's value).

    Booleans get ``--name/--no-name``, lists take ``1,2,3``, dicts a JSON object; ``--size WxH`` sets
    width and height at once (``--width``, ``--height`` and ``--resolution`` still work, hidden);
    :data:`FLAG_NAMES` spell a few fields as the other commands do.
    """
    group = parser.add_argument_group("training options (override the config file and the paper's defaults)")
    hints = typing.get_type_hints(TrainConfig)
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        if f.name in ("data", "data_kind", "val_data"):
            continue
        own = "--" + f.name.replace("_", "-")
        flag = FLAG_NAMES.get(f.name, own)
        hint = typing.get_origin(hints[f.name]) or hints[f.name]
        default = getattr(defaults, f.name)
        shown = argparse.SUPPRESS if f.name in SIZE_FIELDS else None
        if hint is bool:
            group.add_argument(flag, dest=f"cfg_{f.name}", action=argparse.BooleanOptionalAction, default=None,
                               help=shown or f"(default {default})")
        else:
            group.add_argument(flag, dest=f"cfg_{f.name}", default=None, metavar=f.name.upper(),
                               help=shown or f"(default {json.dumps(default)})")
        if flag != own:
            add_alias(parser, flag, own)
    group.add_argument("--size", dest="cfg_resolution", default=None, metavar="WxH",
                       help=f"input size, e.g. 640x512 (default {defaults.width}x{defaults.height})")
    add_alias(parser, "--size", "--resolution")


def config_overrides(args: argparse.Namespace) -> dict:
    """The TrainConfig values given on the command line (as strings, coerced by from_dict)."""
    values = {}
    for key, value in vars(args).items():
        if not key.startswith("cfg_") or value is None:
            continue
        name = key[4:]
        if name == "resolution":
            try:
                width, height = (int(v) for v in value.lower().split("x"))
            except ValueError:
                raise InputError(f"--size must look like 640x512, not {value!r}") from None
            values["width"], values["height"] = width, height
        else:
            values[name] = value
    return values


def merge_config(base: TrainConfig, overrides: dict) -> TrainConfig:
    """``base`` with ``overrides`` applied (coerced and checked like a JSON file)."""
    merged = base.to_dict()
    merged.update(overrides)
    return TrainConfig.from_dict(merged)
