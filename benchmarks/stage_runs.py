"""One training stage of a preset run for a benchmark, through the public entry point.

Shared by ``bench_training.py`` and ``bench_msts.py``: each trains stages of a preset in a
temporary folder and reads their ``train_log.csv``. It uses only `stabledrive.training.run`, so
it also drives an older checkout (``PYTHONPATH=/path/to/old/src``).
"""

from __future__ import annotations

from pathlib import Path

from stabledrive.config import StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.training.run import config_for_stage, train


def run_stage(preset: StableDriveConfig, cache: PlanningCache, root: Path, stage: str,
              steps: int, name: str, init: Path | None) -> Path:
    """Train ``stage`` of ``preset`` for ``steps`` steps into ``root / name`` (one checkpoint, at
    the end; from ``init``'s checkpoint when given) and return that folder."""
    cfg = config_for_stage(preset, stage, [f"train.steps={steps}",
                                           f"train.checkpoint_every={max(steps, 1)}"])
    train(cfg, stage, cache, root / name, init=init, show_progress=False)
    return root / name
