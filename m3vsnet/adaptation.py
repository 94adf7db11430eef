"""Self-supervised adaptation to the user's own scene (``m3vsnet adapt``, ``reconstruct --adapt``).

An unsupervised network needs no ground truth to learn, so the scene to reconstruct is training
data too: :func:`adapt` fine-tunes a checkpoint (by default the bundled model's) on the scene's own
views with the full multi-metric loss of the recipe, on windows cut at the images' own scale
(each view in turn the reference, its best sources from ``pair.txt``), then exports it at the
given D with the usual verification against PyTorch.

The run folder (``WORK``, by default ``OUT`` with the suffix ``.adapt``) holds the training run
(``last.pt`` every few minutes, ``best.pt``, ``train_log.csv``, ``validation.csv``) and ``adapt.json``,
the summary; ``resume=True`` continues it.  The learning rate decays along a cosine over the steps, with
fresh Adam moments (not the starting checkpoint's).  Every ``eval_every`` steps (and at the start and the
end) the scene loss is measured on fixed windows that cover the whole of each of :data:`LOSS_VIEWS`
views' images; the checkpoint with the lowest such loss (``best.pt``, the starting weights included) is
the one exported, not the last.  The report gives the loss before, the best step and its loss, the last
step's loss and the curve.  The scene loss is not a safe judge of depth on its own (docs/benchmarks.md,
"Adapting to a scene"): it may fall while depth gets worse.

With ``pseudo_rounds`` R > 0 the steps are split into R rounds of self-training: each round first
makes pseudo-labels of every view of the scene with the current model (:mod:`m3vsnet.pseudo_labels`:
its depth where geometrically consistent with the scene's other views; round 1 uses the starting
model, round r the lowest-loss checkpoint by the end of round r-1, ``WORK/round_{r}.pt``), then trains its
share of the steps with the pseudo-label term (``pseudo_label_weight``) beside the multi-metric loss.  The loss
"before" and "after" stays the multi-metric loss alone.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from m3vsnet import training
from m3vsnet.pseudo_labels import LabelOptions, make_pseudo_labels
from m3vsnet.runtime.engine.backends import cpu_has_bf16
from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH, DepthModel
from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.runtime.geometry.cameras import DEPTH_SAMPLINGS
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.layouts.scenes import read_scene
from m3vsnet.runtime.runs.guard import check_output_file, check_placement
from m3vsnet.runtime.sources.inputs import input_scene
from m3vsnet.training.config import TrainConfig

log = logging.getLogger("m3vsnet")

#: The bundled model's checkpoint (shipped with the package): the default starting point.
BUNDLED_CHECKPOINT = Path(training.__file__).resolve().parent / "configs" / "default_model.pt"
#: The recipe whose loss and network settings adaptation keeps (its data, size and schedule are replaced).
RECIPE_CONFIG = Path(training.__file__).resolve().parent / "configs" / "default_model_mixed.json"
#: Steps when neither steps nor minutes are given (about 10 minutes on two CPU cores).
DEFAULT_STEPS = 400
#: Window size (at the images' own scale) and learning rate of the adaptation.
DEFAULT_SIZE = (160, 128)
DEFAULT_LR = 1e-4
#: Views of the scene (spread over it) whose whole images the scene loss is measured on, in windows.
LOSS_VIEWS = 4
#: Scene-loss measurements over a run of ``steps`` (every ``steps // DEFAULT_EVALUATIONS`` steps) and, for a
#: run bounded by minutes only, every this many steps.
DEFAULT_EVALUATIONS = 8
MINUTES_EVAL_EVERY = 50
#: The rate at the last step, as a share of the first (cosine decay).
FINAL_LR_RATIO = 0.05
SUMMARY_NAME = "adapt.json"
#: Weight of the pseudo-label term in the rounds of ``pseudo_rounds`` (training.loss.pseudo_label_term).
DEFAULT_PSEUDO_WEIGHT = 0.5
#: The torch.onnx exporter of the adapted model and of the rounds' label models (``exporter=None``):
#: TorchScript, which exported the bundled checkpoint at D=192 in a fifth of dynamo's time with the same
#: verified depth (docs/benchmarks.md, "Exporters"); ``auto`` is dynamo, falling back to TorchScript.
DEFAULT_EXPORTER = "torchscript"


@dataclass
class AdaptResult:
    """What an adaptation did: the exported model, its checkpoint, steps, minutes and the loss
    on the scene's centre windows before and after."""

    model: Path
    checkpoint: Path
    scene: Path
    source_checkpoint: str
    steps: int
    minutes: float
    loss_before: float
    loss_after: float
    depth_num: int
    size: tuple[int, int]
    export_error: float
    pseudo_rounds: int = 0
    labelled: list[float] | None = None   #: per round, the share of the scene's pixels that got a label
    best_step: int = 0                    #: the step of the exported weights (0: the starting weights)
    last_loss: float = float("nan")       #: the scene loss at the last step (``loss_after`` is the exported one's)
    curve: list[list[float]] | None = None  #: ``[step, scene loss]`` of every measurement
    depth_sampling: str = "auto"
    max_side: int | None = None

    def as_dict(self) -> dict:
        values = asdict(self)
        values.update(model=str(self.model), checkpoint=str(self.checkpoint), scene=str(self.scene),
                      size=list(self.size))
        return values

    def format(self) -> str:
        kept = ("the last" if self.best_step == self.steps else
                "the starting weights" if self.best_step == 0 else f"step {self.best_step}")
        return (f"adapted {self.steps} steps in {self.minutes:.1f} min: loss on the scene {self.loss_before:.4f} "
                f"at the start, {self.loss_after:.4f} at the best step ({self.best_step}), {self.last_loss:.4f} at "
                f"the last; exported {kept}: model {self.model} (D={self.depth_num})")


def _check_options(out: Path, steps: int, minutes: float, size: tuple[int, int], depth_num: int,
                   num_views: int, lr: float, scene: Path, work: Path, overwrite: bool) -> None:
    if out.suffix.lower() != ".onnx":
        raise InputError("the adapted model's file must end in .onnx", out)
    if out.is_dir():
        raise InputError("is a folder; give the adapted model's .onnx file", out)
    _check_outputs(out, scene, work, overwrite)
    if steps < 0 or minutes < 0 or minutes != minutes:
        raise InputError(f"steps and minutes must not be negative (steps {steps}, minutes {minutes})")
    width, height = size
    if width <= 0 or height <= 0 or width % 32 or height % 32:
        raise InputError(f"the window size must be positive multiples of 32, not {width}x{height}")
    if depth_num < 8 or depth_num % 8:
        raise InputError(f"the number of depth hypotheses must be a multiple of 8, not {depth_num}")
    if num_views < 2:
        raise InputError(f"views per sample must be at least 2 (a reference and a source), not {num_views}")
    if not lr > 0:
        raise InputError(f"the learning rate must be positive, not {lr}")


def _check_outputs(out: Path, scene: Path, work: Path, overwrite: bool) -> None:
    """The model and the work folder go neither into the scene nor into the installed package; an existing
    model file is replaced only with ``overwrite``, or by the adaptation whose work folder is ``work`` (which
    asks for ``resume`` itself)."""
    ours = (work / SUMMARY_NAME).is_file()
    check_output_file(out, [scene], "--out", replace=overwrite or ours, replace_option="--overwrite")
    check_placement(work, [scene], "--work" if work != out.with_suffix(".adapt") else "--out's work folder",
                    hint="; give another --out or --work")


def _check_pseudo_options(steps: int, minutes: float, pseudo_rounds: int, weight: float) -> None:
    if pseudo_rounds < 0 or not weight >= 0:
        raise InputError(f"pseudo_rounds and the pseudo-label weight must not be negative ({pseudo_rounds}, {weight})")
    if pseudo_rounds and (minutes or steps < pseudo_rounds):
        raise InputError(f"--pseudo-rounds {pseudo_rounds} splits --steps into rounds: give at least as many steps "
                         "(not --minutes)")


def _log_column(path: Path, column: str) -> list[float]:
    """A numeric column of one of the run's CSV logs (empty when there is no log yet)."""
    if not path.is_file():
        return []
    return [float(row[column]) for row in csv.DictReader(path.open(newline="")) if row.get(column)]


def _check_same_run(work: Path, size: tuple[int, int], depth_num: int, num_views: int,
                    settings: dict | None = None) -> None:
    """:class:`InputError` when ``--resume`` asks for another window size, D, number of views, ``--max-side`` or
    depth sampling than the run in ``work`` was made with (its ``config.json``): a resumed run goes on as it
    started."""
    try:
        before = json.loads((work / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    settings = settings or {}
    asked = {"--size": f"{size[0]}x{size[1]}", "--depth-num": depth_num, "--views": num_views,
             "--max-side": settings.get("max_side") or 0, "--depth-sampling": settings.get("depth_sampling", "auto")}
    made = {"--size": f"{before.get('width')}x{before.get('height')}", "--depth-num": before.get("depth_num"),
            "--views": before.get("num_views"), "--max-side": before.get("max_side", 0),
            "--depth-sampling": before.get("depth_sampling", "auto")}
    changed = [f"{name} {made[name]} (asked {asked[name]})" for name in asked if made[name] != asked[name]]
    if changed:
        raise InputError(f"--resume continues the adaptation run here, made with {', '.join(changed)}; give the "
                         f"same options, or another --work to start anew", work)


def _training_minutes(work: Path) -> float:
    return sum(_log_column(work / "train_log.csv", "seconds")) / 60.0


def bundled_confidence_threshold() -> float | None:
    """The fusion threshold stored in the bundled default model (None when it has none)."""
    import onnx

    if not DEFAULT_MODEL_PATH.is_file():
        return None
    props = {entry.key: entry.value for entry in onnx.load(str(DEFAULT_MODEL_PATH)).metadata_props}
    return float(props["confidence_threshold"]) if props.get("confidence_threshold") else None


def _continuing(work: Path, resume: bool, size: tuple[int, int], depth_num: int, num_views: int,
                settings: dict) -> bool:
    """Whether the adaptation continues the run in ``work`` (``resume`` and a checkpoint there, made with the
    same window, D, N, ``max_side`` and depth sampling); :class:`InputError` for a run there that ``resume``
    does not ask to continue."""
    continuing = resume and (work / "last.pt").is_file()
    if not continuing and (work / "last.pt").is_file():
        raise InputError("holds an earlier adaptation run: pass --resume to continue it, or remove the folder", work)
    if continuing:
        _check_same_run(work, size, depth_num, num_views, settings)
    return continuing


def adapt(scene: str | os.PathLike, out: str | os.PathLike, *, checkpoint: str | os.PathLike | None = None,
          steps: int = 0, minutes: float = 0.0, size: tuple[int, int] = DEFAULT_SIZE, depth_num: int = 192,
          num_views: int = 3, lr: float = DEFAULT_LR, resume: bool = False, work_dir: str | os.PathLike | None = None,
          threads: int = 0, bf16: bool = False, int8: bool = False, progress: bool = True,
          pseudo_rounds: int = 0, pseudo_label_weight: float = DEFAULT_PSEUDO_WEIGHT,
          pseudo_method: str = "model", pseudo_geo_depth: float | None = None,
          exporter: str | None = None, overwrite: bool = False, max_side: int | None = None,
          depth_sampling: str = "auto", eval_every: int = 0) -> AdaptResult:
    """Fine-tune ``checkpoint`` (default: the bundled model's) on ``scene`` and export its best weights to ``out``.

    ``scene``: an MVSNet-layout scene, a COLMAP project or a folder of photos (SfM first). ``steps`` and/or
    ``minutes`` bound the training (neither: :data:`DEFAULT_STEPS`); ``size`` is the training window (W, H)
    at the images' own scale, or at the scale of ``max_side`` (the views shrunk to that longer side first, as
    inference with ``--max-side`` sees them); ``depth_num`` the D of training and export; ``depth_sampling``
    the spacing of the hypotheses (:func:`m3vsnet.runtime.geometry.cameras.depth_sampling_of`); ``eval_every``
    the steps between scene-loss measurements (0: :data:`DEFAULT_EVALUATIONS` in the run); ``bf16``: bfloat16
    autocast where the CPU has bf16 units (off by default: it adapted less on the DTU sample); ``int8``: the
    export also carries an int8 head; ``pseudo_rounds``: rounds of self-training on the scene's own
    pseudo-labels (module docstring), the term weighted ``pseudo_label_weight``, labels made by
    ``pseudo_method`` (``model``, ``planesweep`` or ``both``) within the relative depth ``pseudo_geo_depth``
    (None: the label maker's default); ``exporter``: the torch.onnx exporter (None: :data:`DEFAULT_EXPORTER`;
    every export is verified against PyTorch either way); ``overwrite``: replace an existing ``out`` (else
    refused, unless ``resume`` finds the adaptation that wrote it).  Bad input raises :class:`InputError`
    before any training starts.
    """
    from m3vsnet.training.checkpoint import load_checkpoint
    from m3vsnet.training.datasets import build_dataset
    from m3vsnet.training.train import load_feature_vgg, train

    out = Path(out)
    steps, minutes = int(steps), float(minutes)
    if not steps and not minutes:
        steps = DEFAULT_STEPS
    size = (int(size[0]), int(size[1]))
    work = Path(work_dir) if work_dir is not None else out.with_suffix(".adapt")
    _check_options(out, steps, minutes, size, depth_num, num_views, lr, Path(scene), work, overwrite)
    _check_pseudo_options(steps, minutes, pseudo_rounds, pseudo_label_weight)
    _check_schedule_options(max_side, depth_sampling, eval_every)
    source = Path(checkpoint) if checkpoint is not None else BUNDLED_CHECKPOINT
    state = load_checkpoint(source)                 # a clear error for a missing or foreign file
    settings = {"max_side": max_side, "depth_sampling": depth_sampling}
    done = (_completed_run(work / SUMMARY_NAME, out, steps, minutes, source, depth_num, pseudo_rounds, settings)
            if resume else None)
    if done is not None:
        log.info("adaptation already complete: %s", out)
        return done
    continuing = _continuing(work, resume, size, depth_num, num_views, settings)
    config = _adaptation_config(state, source, size, depth_num, num_views, lr, steps, minutes, threads, bf16,
                                max_side or 0, depth_sampling, eval_every)
    if continuing and minutes:  # the time limit counts the minutes of the earlier runs too
        config.max_minutes = max(minutes - _training_minutes(work), 1e-6)
    config.validate_values()
    load_feature_vgg(config)                        # the VGG16 weights are there (a clear error if not)

    scene_dir = input_scene(Path(scene), work / "scene", resume=resume, progress=progress)
    config.data = str(scene_dir)
    log.info("%s", build_dataset(config.data, "mvsnet", config).describe_sampling())  # it loads, has sources

    labelled = None
    if pseudo_rounds:
        label_choice = {"method": pseudo_method, **({"geo_depth": pseudo_geo_depth} if pseudo_geo_depth else {})}
        result, labelled = _pseudo_rounds(config, work, scene_dir, source, checkpoint is None, pseudo_rounds,
                                          pseudo_label_weight, steps, continuing, threads, progress, label_choice,
                                          exporter or DEFAULT_EXPORTER)
    else:
        result = train(config, work, resume=continuing, progress=progress)
    if result.checkpoint is None:
        raise InputError("the adaptation wrote no checkpoint", work)
    adapted = _export_best(work, out, result.step, scene_dir, source, checkpoint is None, depth_num, size, int8,
                           exporter or DEFAULT_EXPORTER, pseudo_rounds, labelled, settings)
    atomic_write_text(work / SUMMARY_NAME, json.dumps({**adapted.as_dict(), "complete": True, "target_steps": steps,
                                                       "target_minutes": minutes, "bf16": config.bf16}, indent=1)
                      + "\n")
    log.info("%s", adapted.format())
    return adapted


def _check_schedule_options(max_side: int | None, depth_sampling: str, eval_every: int) -> None:
    if max_side is not None and max_side < 32:
        raise InputError(f"--max-side must be at least 32, not {max_side}")
    if depth_sampling not in DEPTH_SAMPLINGS:
        raise InputError(f"--depth-sampling must be one of {', '.join(DEPTH_SAMPLINGS)}, not {depth_sampling!r}")
    if eval_every < 0:
        raise InputError(f"--eval-every must not be negative, not {eval_every}")


def scene_loss_curve(work: Path) -> list[list[float]]:
    """``[step, scene loss]`` of every measurement of the run in ``work`` (``validation.csv``)."""
    path = work / "validation.csv"
    if not path.is_file():
        return []
    return [[int(float(row["step"])), float(row["loss"])] for row in csv.DictReader(path.open(newline=""))
            if row.get("loss")]


def _export_best(work: Path, out: Path, steps: int, scene_dir: Path, source: Path, bundled: bool, depth_num: int,
                 size: tuple[int, int], int8: bool, exporter: str, pseudo_rounds: int, labelled,
                 settings: dict) -> AdaptResult:
    """Export the run's lowest-loss checkpoint (``best.pt``; ``last.pt`` where there is none) to ``out``."""
    from m3vsnet.export.onnx_export import export_checkpoint
    from m3vsnet.training.checkpoint import load_checkpoint
    from m3vsnet.training.train import BEST_NAME

    curve = scene_loss_curve(work)
    best_path = work / BEST_NAME if (work / BEST_NAME).is_file() else work / "last.pt"
    best_step = int(load_checkpoint(best_path)["step"])
    best_loss = next((loss for step, loss in reversed(curve) if step == best_step), float("nan"))
    # starting from the bundled model: its measured fusion threshold is the adapted model's default too
    threshold = bundled_confidence_threshold() if bundled else None
    report = export_checkpoint(best_path, out, depth_num, exporter=exporter, confidence_threshold=threshold,
                               int8=int8)
    nan = float("nan")
    return AdaptResult(out, best_path, scene_dir, str(source), steps, round(_training_minutes(work), 3),
                       curve[0][1] if curve else nan, best_loss, depth_num, size, report.max_depth_error,
                       pseudo_rounds, labelled, best_step, curve[-1][1] if curve else nan, curve, **settings)


def _completed_run(summary_path: Path, out: Path, steps: int, minutes: float, source: Path, depth_num: int,
                   pseudo_rounds: int, settings: dict) -> "AdaptResult | None":
    """The result of an adaptation in this work folder that completed with the same settings, or None."""
    if not (summary_path.is_file() and out.is_file()):
        return None
    done = json.loads(summary_path.read_text())
    same = (done.get("complete") and done.get("target_steps") == steps and done.get("target_minutes") == minutes
            and done.get("source_checkpoint") == str(source) and done.get("depth_num") == depth_num
            and done.get("pseudo_rounds", 0) == pseudo_rounds and "best_step" in done
            and all(done.get(key) == value for key, value in settings.items()))
    if not same:
        return None
    return AdaptResult(out, Path(done["checkpoint"]), Path(done["scene"]), done["source_checkpoint"],
                       done["steps"], done["minutes"], done["loss_before"], done["loss_after"],
                       done["depth_num"], tuple(done["size"]), done["export_error"],
                       done.get("pseudo_rounds", 0), done.get("labelled"), done["best_step"], done["last_loss"],
                       done["curve"], **settings)


def _adaptation_config(state: dict, source: Path, size: tuple[int, int], depth_num: int, num_views: int, lr: float,
                       steps: int, minutes: float, threads: int, bf16: bool, max_side: int = 0,
                       depth_sampling: str = "auto", eval_every: int = 0):
    """The recipe's loss and network settings with the adaptation's data, size and schedule: a cosine decay
    from ``lr``, fresh Adam moments, the scene loss on whole views every ``eval_every`` steps, best.pt kept."""
    import torch

    config = TrainConfig.load(RECIPE_CONFIG)
    eval_every = eval_every or (max(1, steps // DEFAULT_EVALUATIONS) if steps else MINUTES_EVAL_EVERY)
    return TrainConfig.from_dict({
        **config.to_dict(), **state["model_config"],
        "width": size[0], "height": size[1], "depth_num": depth_num, "num_views": num_views, "native_crop": True,
        "max_side": max_side, "depth_sampling": depth_sampling,
        "lr": lr, "lr_decay": 1.0, "lr_schedule": "cosine", "lr_final_ratio": FINAL_LR_RATIO, "lr_total_steps": steps,
        "init_optimizer": False,
        "epochs": 10 ** 6, "max_steps": steps, "max_minutes": minutes,
        "init_from": str(source), "checkpoint_every": 10 ** 9, "checkpoint_minutes": 2.0,
        "epoch_checkpoints": False, "validate": True, "val_every_epochs": 10 ** 6, "val_max_samples": LOSS_VIEWS,
        "val_windows": "grid", "val_every_steps": eval_every, "keep_best": True,
        "val_data": "", "data_kind": "mvsnet", "workers": 0, "threads": threads,
        "bf16": bool(bf16) and (cpu_has_bf16() or torch.cuda.is_available()), "synthesize": 0, "seed": 0,
        # the loss of the bundled model's last stage (the pixel-wise terms at the input resolution)
        "pixel_loss_resolution": "input"})


def _pseudo_rounds(config, work: Path, scene_dir: Path, source: Path, bundled: bool, rounds: int, weight: float,
                   steps: int, continuing: bool, threads: int, progress: bool, label_choice: dict,
                   exporter: str = DEFAULT_EXPORTER):
    """The rounds of :func:`adapt` with ``pseudo_rounds``: labels of the scene from the current model, then
    that round's steps with the pseudo-label term; returns the last training result and the labelled shares."""
    from m3vsnet.training.train import BEST_NAME, train

    views = len(read_scene(scene_dir).views)
    options = LabelOptions(num_views=min(config.num_views, views), depth_num=config.depth_num,
                           max_side=config.max_side or None, depth_sampling=config.depth_sampling,
                           geo_views=min(LabelOptions.geo_views, views - 1),
                           num_sources=min(LabelOptions.num_sources, views - 1), **label_choice).validate()
    labelled = []
    result = None
    for round_index in range(1, rounds + 1):
        done = work / f"round_{round_index}.pt"
        target = steps * round_index // rounds
        labels = work / f"labels_r{round_index}"
        if round_index > 1:
            model = work / f"round_{round_index - 1}.pt"
        elif bundled and DEFAULT_MODEL_PATH.is_file() and DepthModel(DEFAULT_MODEL_PATH).info.depth_num == config.depth_num:
            model = DEFAULT_MODEL_PATH      # the bundled checkpoint's own export: no export to wait for
        else:
            model = source
        summary = make_pseudo_labels(scene_dir, labels, model, options, resume=labels.is_dir(), progress=progress,
                                     threads=threads or None, exporter=exporter)
        labelled.append(summary["fraction"])
        if done.is_file():
            continue
        resume = continuing or (work / "last.pt").is_file()
        round_config = replace(config, max_steps=target, pseudo_labels=str(labels), pseudo_label_weight=weight)
        result = train(round_config, work, resume=resume, progress=progress)
        # the next round's labels come from the lowest scene loss so far, not from wherever this round ended
        shutil.copyfile(work / BEST_NAME if (work / BEST_NAME).is_file() else work / "last.pt", done)
    if result is None:  # every round was done before: the run's state as it stands
        result = train(replace(config, max_steps=steps, pseudo_labels=str(labels), pseudo_label_weight=weight), work,
                       resume=True, progress=progress)
    return result, labelled
