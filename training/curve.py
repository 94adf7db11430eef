"""The learning curve of a run as a picture: ``train_log.csv`` (and ``validation.csv`` beside it) to a PNG.

    python -m m3vsnet.training.curve RUN/train_log.csv RUN/curve.png

Top panel: the training loss (``loss_total`` where the run has it, else ``loss``) and the pseudo-label term
(over the steps whose sample had labels), each as a running median over ``window`` steps (single steps of batch 1 are too noisy to read); bottom
panel: the validation share within 4 mm where ``validation.csv`` has it.  Drawn with OpenCV alone.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import cv2
import numpy as np

WIDTH, PANEL_HEIGHT, MARGIN = 900, 260, 60
COLOURS = {"loss": (200, 80, 20), "pseudo": (30, 140, 30), "within_4": (20, 20, 200)}  # BGR


def read_columns(path: Path) -> dict[str, np.ndarray]:
    """The numeric columns of a CSV file (empty cells as NaN)."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    columns: dict[str, np.ndarray] = {}
    for key in (rows[0].keys() if rows else []):
        try:
            columns[key] = np.array([float(row[key]) if row[key] not in ("", None) else np.nan for row in rows])
        except ValueError:
            continue
    return columns


def running_median(values: np.ndarray, window: int) -> np.ndarray:
    half = max(window // 2, 0)
    return np.array([np.nanmedian(values[max(0, i - half):i + half + 1]) for i in range(len(values))])


def draw_panel(canvas: np.ndarray, top: int, steps: np.ndarray, series: dict[str, np.ndarray], title: str) -> None:
    """Lines of ``series`` against ``steps`` in the panel whose top edge is ``top``, with its value range."""
    left, right, bottom = MARGIN, WIDTH - 20, top + PANEL_HEIGHT - 30
    cv2.rectangle(canvas, (left, top + 20), (right, bottom), (180, 180, 180), 1)
    cv2.putText(canvas, title, (left, top + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    finite = np.concatenate([v[np.isfinite(v)] for v in series.values()] or [np.zeros(1)])
    if not finite.size or not len(steps):
        return
    low, high = float(np.percentile(finite, 1)), float(np.percentile(finite, 99))
    high = high if high > low else low + 1.0
    x = left + (steps - steps.min()) / max(steps.max() - steps.min(), 1) * (right - left)
    for name, values in series.items():
        y = bottom - (np.clip(values, low, high) - low) / (high - low) * (bottom - top - 20)
        ok = np.isfinite(y)
        points = np.stack([x[ok], y[ok]], 1).astype(np.int32)
        if len(points) > 1:
            cv2.polylines(canvas, [points], False, COLOURS.get(name, (0, 0, 0)), 1, cv2.LINE_AA)
    legend = ", ".join(series)
    cv2.putText(canvas, f"{legend}   [{low:.3g} .. {high:.3g}]   steps {int(steps.min())}..{int(steps.max())}",
                (left, bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)


def plot_learning_curve(train_log: str | Path, out: str | Path, window: int = 51) -> Path:
    """Write the picture of a run's curve (see the module docstring) to ``out``; returns it."""
    train_log, out = Path(train_log), Path(out)
    train = read_columns(train_log)
    if "step" not in train:
        raise ValueError(f"{train_log}: no 'step' column")
    loss = train.get("loss_total", train.get("loss"))
    series = {"loss": running_median(loss, window)}
    if "loss_pseudo" in train:    # over the steps whose sample had labels (a view without any logs 0)
        labelled = train.get("loss_pseudo_fraction", np.ones_like(train["loss_pseudo"])) > 0
        series["pseudo"] = running_median(np.where(labelled, train["loss_pseudo"], np.nan), window)
    validation = train_log.with_name("validation.csv")
    panels = 2 if validation.is_file() else 1
    canvas = np.full((PANEL_HEIGHT * panels + 10, WIDTH, 3), 255, np.uint8)
    draw_panel(canvas, 0, train["step"], series, f"{train_log.parent.name}: training loss, running median")
    if panels == 2:
        val = read_columns(validation)
        if "within_4" in val:
            draw_panel(canvas, PANEL_HEIGHT, val["step"], {"within_4": val["within_4"]},
                       "validation: share within 4 mm")
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), canvas):
        raise OSError(f"{out}: could not write the picture")
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m m3vsnet.training.curve TRAIN_LOG.csv OUT.png")
    print(plot_learning_curve(sys.argv[1], sys.argv[2]))
