"""A training job killed right after its first checkpoint, for resume tests."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest


class Killed(Exception):
    """Raised by `kill_after_first_checkpoint` right after the first checkpoint is written."""


def kill_after_first_checkpoint(monkeypatch: pytest.MonkeyPatch, module: object,
                                run: Callable[[], object]) -> None:
    """Call ``run`` as a job killed just after its first checkpoint: ``module.save_checkpoint``
    writes it, then the run stops (a resume test then continues from that file)."""
    real_save = module.save_checkpoint  # type: ignore[attr-defined]

    def save_then_die(path: Path, payload: object) -> None:
        real_save(path, payload)
        raise Killed

    monkeypatch.setattr(module, "save_checkpoint", save_then_die)
    with pytest.raises(Killed):
        run()
    monkeypatch.setattr(module, "save_checkpoint", real_save)
