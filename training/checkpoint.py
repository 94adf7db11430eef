"""Training checkpoints: written atomically, read safely, turned back into an :class:`M3VSNet`.

A checkpoint is a ``torch.save`` dict::

    {"format": "m3vsnet-checkpoint", "version": 1,
     "model_config": model.config, "model_state": state_dict,
     "optimizer_state": ..., "scheduler_state": ..., "step": int, "epoch": int,
     "train_config": TrainConfig as a dict, ...extras (RNG states, position in the epoch)}

It holds only tensors and plain Python values, so it loads with ``torch.load(weights_only=True)``:
opening a checkpoint never runs code from it.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import zipfile
from pathlib import Path

import torch

from m3vsnet.runtime.formats.atomic import atomic_path
from m3vsnet.runtime.errors import InputError
from m3vsnet.training.network import M3VSNet

CHECKPOINT_FORMAT = "m3vsnet-checkpoint"
CHECKPOINT_VERSION = 1
REQUIRED_KEYS = ("format", "version", "model_config", "model_state", "step", "epoch")


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The bare model inside DistributedDataParallel / DataParallel wrappers."""
    return model.module if hasattr(model, "module") and isinstance(model.module, torch.nn.Module) else model


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None,
                    scheduler, step: int, epoch: int, config, extra: dict | None = None) -> Path:
    """Write a checkpoint atomically (temporary file beside ``path``, then ``os.replace``).

    ``config`` is the :class:`TrainConfig` (or its dict); ``extra`` adds keys such as RNG states.
    """
    bare = unwrap_model(model)
    if dataclasses.is_dataclass(config):
        config = dataclasses.asdict(config)
    state = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": dict(bare.config),
        "model_state": {k: v.detach().cpu() for k, v in bare.state_dict().items()},
        "optimizer_state": optimizer.state_dict() if optimizer is not None else None,
        "scheduler_state": scheduler.state_dict() if scheduler is not None else None,
        "step": int(step),
        "epoch": int(epoch),
        "train_config": dict(config) if config is not None else None,
    }
    for key, value in (extra or {}).items():
        if key in state:
            raise ValueError(f"extra key {key!r} would overwrite a checkpoint field")
        state[key] = value
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read and check a checkpoint; :class:`InputError` naming the file when it is not ours or is damaged."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint file is missing", path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, OSError) as exc:
        reason = str(exc).splitlines()[0][:160] if str(exc) else exc.__class__.__name__
        raise InputError(f"not a readable PyTorch checkpoint (truncated or damaged?): {reason}", path) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"not an m3vsnet checkpoint (no format '{CHECKPOINT_FORMAT}' field)", path)
    missing = [key for key in REQUIRED_KEYS if key not in state]
    if missing:
        raise InputError(f"m3vsnet checkpoint lacks {missing}", path)
    if not isinstance(state["version"], int) or state["version"] > CHECKPOINT_VERSION:
        raise InputError(f"checkpoint version {state['version']!r} is newer than this m3vsnet reads "
                         f"({CHECKPOINT_VERSION}); upgrade m3vsnet", path)
    if not isinstance(state["model_config"], dict) or not isinstance(state["model_state"], dict):
        raise InputError("checkpoint's model_config / model_state are not dicts", path)
    return state


def load_model_state(model: torch.nn.Module, state: dict, path: str | os.PathLike) -> None:
    """Load ``state["model_state"]`` strictly into ``model``; a mismatch is an :class:`InputError`."""
    bare = unwrap_model(model)
    expected = bare.state_dict()
    given = state["model_state"]
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    wrong_shape = sorted(k for k in set(expected) & set(given)
                         if tuple(expected[k].shape) != tuple(getattr(given[k], "shape", ())))
    if missing or unexpected or wrong_shape:
        def few(keys):
            return ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing ({few(missing)})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected ({few(unexpected)})")
        if wrong_shape:
            parts.append(f"{len(wrong_shape)} of another shape ({few(wrong_shape)})")
        raise InputError(f"checkpoint is of a different architecture than {bare.__class__.__name__}"
                         f"{bare.config if hasattr(bare, 'config') else ''}: parameters " + "; ".join(parts), path)
    bare.load_state_dict(given, strict=True)


def build_model_from_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu"):
    """The :class:`M3VSNet` of a checkpoint, weights loaded, in eval mode."""
    state = load_checkpoint(path, map_location)
    try:
        model = M3VSNet(**state["model_config"])
    except (TypeError, ValueError) as exc:
        raise InputError(f"checkpoint's model_config {state['model_config']} does not describe an M3VSNet: {exc}",
                         path) from None
    load_model_state(model, state, path)
    return model.eval()
