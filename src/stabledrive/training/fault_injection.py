"""A fault-injection hook for the resume tests: a training process kills itself after a step.

With ``STABLEDRIVE_TEST_KILL_AFTER_STEP=STAGE_DIR:STEP[:RANK]`` in the environment, the process
of rank RANK (default 0; ``*``: every rank, the whole job) that has just finished optimiser step
STEP (its log row and, on the cadence, its checkpoint done) of the stage whose output folder
ends with STAGE_DIR (e.g. ``main/train/t0_smm``) sends itself SIGKILL: no cleanup and no flush,
as the OOM killer or a lost node would. Under torchrun the launcher then tears the other ranks
down. Tests only; unset (always, outside tests) it costs one environment lookup per step.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

__all__ = ["KILL_AFTER_STEP", "kill_if_requested"]

#: The environment variable naming the step to die after (module docstring).
KILL_AFTER_STEP = "STABLEDRIVE_TEST_KILL_AFTER_STEP"


def kill_if_requested(out_dir: Path, step: int, rank: int) -> None:
    """SIGKILL this process when ``KILL_AFTER_STEP`` names this stage folder, step and rank.

    Raises:
        ValueError: the variable is set but not ``STAGE_DIR:STEP[:RANK]``.
    """
    request = os.environ.get(KILL_AFTER_STEP)
    if not request:
        return
    parts = request.split(":")
    ranks = parts[2] if len(parts) == 3 else "0"
    if (len(parts) not in (2, 3) or not parts[1].isdigit()
            or not (ranks.isdigit() or ranks == "*")):
        raise ValueError(f"{KILL_AFTER_STEP}={request!r}: expected STAGE_DIR:STEP[:RANK] (RANK "
                         "a number or *), e.g. main/train/t0_smm:2:1")
    stage_dir, kill_step = parts[0], int(parts[1])
    if (step == kill_step and ranks in ("*", str(rank))
            and Path(out_dir).resolve().as_posix().endswith("/" + stage_dir.strip("/"))):
        os.kill(os.getpid(), signal.SIGKILL)
