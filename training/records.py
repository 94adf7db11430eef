"""What a training run writes besides its weights' progress: ``config.json``, the CSV logs, TensorBoard
scalars, validation results and checkpoints (rank 0 only)."""

from __future__ import annotations

import csv
import io
import logging
import time
from pathlib import Path

from torch.utils.data import Dataset

from m3vsnet.runtime.formats.atomic import atomic_write_text
from m3vsnet.training.checkpoint import save_checkpoint
from m3vsnet.training.config import TrainConfig
from m3vsnet.training.distributed import Distributed
from m3vsnet.training.evaluation import validate
from m3vsnet.training.sampling import rng_state

log = logging.getLogger("m3vsnet")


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


def _column(path: Path, column: str) -> list[float]:
    """A numeric column of a CSV log (empty when there is none)."""
    if not path.is_file():
        return []
    return [float(row[column]) for row in csv.DictReader(path.open(newline="")) if row.get(column)]


def _fmt(value):
    return f"{value:.6g}" if isinstance(value, float) else value


def _tensorboard(out_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(out_dir / "tensorboard"))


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
        #: the step of the last validation (None: none yet in this process) and the lowest loss so far
        self.validated_step: int | None = None
        self.best_loss = float("inf")
        if info.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
            config.save(out_dir / "config.json")
            self.train_log = CsvLog(out_dir / "train_log.csv", resume_step)
            self.val_log = CsvLog(out_dir / "validation.csv", resume_step)
            self.board = _tensorboard(out_dir)
            if resume_step is not None:  # the resumed run's validations so far (rows past its step were dropped)
                self.best_loss = min(_column(out_dir / "validation.csv", "loss"), default=float("inf"))

    def validation(self, model, loss_fn, step: int, at_epoch: float, batch_size: int) -> bool:
        """Validate now (when there is a validation set) and log the result; True when its loss is the
        lowest of the run so far (its resumed parts included)."""
        self.validated_step = step
        if self.val_set is None or not self.info.is_main:
            return False
        result = {"step": step, "epoch": at_epoch,
                  **validate(model, loss_fn, self.val_set, batch_size, self.info.device)}
        self.validations.append(result)
        self.val_log.write(result)
        best = result.get("loss", float("inf")) < self.best_loss
        if best:
            self.best_loss = result["loss"]
        if self.board is not None:
            for key, value in result.items():
                if key not in ("step", "epoch", "samples"):
                    self.board.add_scalar(f"val/{key}", value, step)
        metrics = "".join(f", {k} {result[k]:.4g}" for k in ("mae", "within_2", "within_4", "within_8") if k in result)
        log.info("validation at step %d: loss %.4f%s", step, result.get("loss", float("nan")), metrics)
        return best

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
