"""A run folder's records: ``settings.json`` (what the depth maps were made with, compared by ``--resume``)
and ``model.json`` (the model that made them, with its fusion confidence threshold)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from m3vsnet.runtime.formats.atomic import atomic_write_text

#: The file beside a run's outputs recording what its depth maps were made with.
SETTINGS_FILE = "settings.json"

#: The run's record of the model that made its depth maps (fusion reads its confidence threshold).
MODEL_RECORD = "model.json"


def write_model_record(out_dir: Path, info) -> None:
    """``RUN/model.json``: the model's file, D and its measured fusion confidence threshold (or null)."""
    path = getattr(info, "path", None)
    record = {"model": str(path) if path is not None else None, "depth_num": info.depth_num,
              "confidence_threshold": getattr(info, "confidence_threshold", None)}
    atomic_write_text(out_dir / MODEL_RECORD, json.dumps(record, indent=1) + "\n")


def model_confidence_threshold(run_dir: str | os.PathLike) -> float | None:
    """The confidence threshold recorded for the model of a run (None: none recorded, or no record)."""
    path = Path(run_dir) / MODEL_RECORD
    try:
        value = json.loads(path.read_text()).get("confidence_threshold")
    except (OSError, ValueError, AttributeError):
        return None
    return float(value) if isinstance(value, (int, float)) and 0.0 <= value <= 1.0 else None


def read_run_record(out_dir: Path) -> dict | None:
    """A run folder's ``settings.json`` as a dict: ``kind``, the ``inference`` settings and the ``views``
    records (None when there is none or it is unreadable)."""
    try:
        recorded = json.loads((out_dir / SETTINGS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return recorded if isinstance(recorded, dict) else None


def settings_differences(old: dict, new: dict) -> list[str]:
    """``"key old -> new"`` for every setting that differs (the model by content, not only by path)."""
    differences = []
    for key in sorted(set(old) | set(new)):
        if key == "model" and old.get("model_sha256") == new.get("model_sha256"):
            continue  # the same model file, moved or copied
        if old.get(key) != new.get(key):
            before, after = old.get(key), new.get(key)
            if key == "model_sha256":
                before, after = str(before)[:12], str(after)[:12]
            if isinstance(before, list):
                before = "x".join(map(str, before))
            if isinstance(after, list):
                after = "x".join(map(str, after))
            differences.append(f"{key} {before} -> {after}")
    return differences
