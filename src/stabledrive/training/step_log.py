"""The per-step training log of every stage: ``DIR/train_log.csv``, ``DIR/train_samples.csv``,
TensorBoard scalars, and the meter of one training call.

``DIR/train_log.csv`` has one row per optimiser step; its columns are the stage's (step, lr,
loss, unweighted loss terms, grad_norm, row-fraction flags, samples_per_s). Values are written
as integers when whole, else as ``repr`` (shortest round-trip float). On resume the rows up to
the checkpoint's step are kept and the rest dropped: a killed run may have logged steps after
its last checkpoint, which the resumed run repeats.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from stabledrive.outputs import write_text
from stabledrive.training.distributed import DistributedContext, gather_objects

__all__ = ["LOG_NAME", "SAMPLES_NAME", "SAMPLE_COLUMNS", "Meter", "StepLog", "read_log",
           "sample_rows"]

LOG_NAME = "train_log.csv"
SAMPLES_NAME = "train_samples.csv"
#: Columns of ``DIR/train_samples.csv``: which rank saw which sample in which batch row, whether
#: the row was reset, and whether it used carried state (memory or instances).
SAMPLE_COLUMNS = ["step", "rank", "row", "sample_token", "reset", "history_valid"]


class StepLog:
    """The per-step CSV (and TensorBoard when installed), written by rank 0 only.

    Args:
        out_dir: DIR; ``DIR/train_log.csv`` (and ``DIR/train_samples.csv``) are written there,
            TensorBoard events under ``DIR/tensorboard``.
        columns: the train log's columns; ``write`` rows must have every one.
        resume_step: None: start both files afresh; else keep their rows up to this step.
        log_samples: also write ``DIR/train_samples.csv``.

    Raises:
        ValueError: on resume, the existing log's columns differ from ``columns``.
    """

    def __init__(self, out_dir: Path, columns: list[str], resume_step: int | None,
                 log_samples: bool) -> None:
        self.path = out_dir / LOG_NAME
        self.columns = columns
        self.samples_path = out_dir / SAMPLES_NAME if log_samples else None
        for path, header in ((self.path, columns), (self.samples_path, SAMPLE_COLUMNS)):
            if path is not None:
                _keep_rows_up_to(path, header, resume_step)
        self.file = open(self.path, "a", newline="")
        self.samples = open(self.samples_path, "a", newline="") if self.samples_path else None
        self.tensorboard = _tensorboard_writer(out_dir / "tensorboard")

    def write(self, row: dict[str, float], samples: list[list[Any]] | None,
              tensorboard: bool) -> None:
        """One step's row (every step) and, when ``tensorboard``, its TensorBoard scalars."""
        csv.writer(self.file).writerow([_fmt(row[c]) for c in self.columns])
        self.file.flush()  # a killed run keeps every finished step's row
        if self.samples is not None and samples is not None:
            csv.writer(self.samples).writerows(samples)
            self.samples.flush()
        if self.tensorboard is not None and tensorboard:
            for name, value in row.items():
                if name != "step":
                    self.tensorboard.add_scalar(f"train/{name}", value, int(row["step"]))

    def close(self) -> None:
        """Close the files and the TensorBoard writer."""
        self.file.close()
        if self.samples is not None:
            self.samples.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() and abs(value) < 2**53 else repr(value)


def _tensorboard_writer(path: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))


def _keep_rows_up_to(path: Path, header: list[str], step: int | None) -> None:
    """Start ``path`` afresh, or (on resume) keep its rows up to ``step``."""
    rows: list[list[str]] = []
    if step is not None and path.is_file():
        with open(path, newline="") as handle:
            reader = csv.reader(handle)
            found = next(reader, None)
            if found != header:
                raise ValueError(f"{path}: columns {found} differ from this run's {header}")
            rows = [row for row in reader if row and int(row[0]) <= step]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    write_text(path, buffer.getvalue())


def sample_rows(step: int, tokens: list[str], reset: np.ndarray, valid: Tensor,
                context: DistributedContext) -> list[list[Any]]:
    """Every rank's ``SAMPLE_COLUMNS`` rows of one step, gathered (a collective when DDP).

    Args:
        step: the 1-based optimiser step.
        tokens: this rank's B sample tokens, in batch-row order.
        reset: (B,) bool the row starts a new segment.
        valid: (B,) bool (CPU) the row used carried state.
    """
    mine = [[step, context.rank, row, token, int(reset[row]), int(valid[row])]
            for row, token in enumerate(tokens)]
    return [row for rank_rows in gather_objects(mine, context) for row in rank_rows]


@dataclass
class Meter:
    """First and last logged loss and the mean throughput of one training call."""

    first: float | None = None
    last: float | None = None
    elapsed: float = 0.0
    seen: int = 0

    def add(self, loss: float, seconds: float, samples: int) -> None:
        """Count one step: its rank-averaged loss, wall time [s] and samples (all ranks)."""
        self.first = loss if self.first is None else self.first
        self.last = loss
        self.elapsed, self.seen = self.elapsed + seconds, self.seen + samples

    @property
    def throughput(self) -> float | None:
        """Samples per second over the counted steps (None before the first)."""
        return self.seen / self.elapsed if self.elapsed > 0 else None


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """A ``train_log.csv`` as columns of float64 arrays.

    Raises:
        ValueError: the file has no logged step.
    """
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path}: no logged steps")
    return {name: np.array([float(row[name]) for row in rows]) for name in rows[0]}
