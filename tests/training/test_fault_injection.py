"""The tests' fault-injection hook kills exactly the named stage folder, step and rank."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from stabledrive.training.fault_injection import KILL_AFTER_STEP, kill_if_requested

PROGRAM = """
import sys
from pathlib import Path
from stabledrive.training.fault_injection import kill_if_requested
stage = Path(sys.argv[1]) / "main" / "train" / "t0_smm"
kill_if_requested(stage, 2, 1)                                # another step
kill_if_requested(stage, 3, 0)                                # another rank
kill_if_requested(stage.with_name("t0_smm_2f"), 3, 1)         # another stage folder
kill_if_requested(Path(sys.argv[1]) / "cv0" / "train" / "t0_smm", 3, 1)  # another fold
print("survived", flush=True)
kill_if_requested(stage, 3, 1)
print("not killed", flush=True)
"""


def test_the_hook_kills_only_the_named_step_of_the_named_stage_and_rank(tmp_path: Path) -> None:
    env = {**os.environ, KILL_AFTER_STEP: "main/train/t0_smm:3:1"}
    result = subprocess.run([sys.executable, "-c", PROGRAM, str(tmp_path)], env=env,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == -9, result.stderr
    assert result.stdout == "survived\n"


def test_the_hook_kills_every_rank_with_a_star(tmp_path: Path) -> None:
    env = {**os.environ, KILL_AFTER_STEP: "main/train/t0_smm:3:*"}
    program = (PROGRAM.replace("stage, 3, 0)", "stage, 2, 0)")  # rank 0: another step
               .replace("stage, 3, 1)", "stage, 3, 7)"))  # the kill: any rank, here 7
    result = subprocess.run([sys.executable, "-c", program, str(tmp_path)], env=env,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == -9, result.stderr
    assert result.stdout == "survived\n"


def test_the_hook_is_off_without_the_variable_and_refuses_a_bad_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(KILL_AFTER_STEP, raising=False)
    kill_if_requested(tmp_path / "main" / "train" / "t0_smm", 3, 0)  # returns
    for bad in ("main/train/t0_smm", "main/train/t0_smm:x", "main/train/t0_smm:3:all"):
        monkeypatch.setenv(KILL_AFTER_STEP, bad)
        with pytest.raises(ValueError, match="STAGE_DIR:STEP"):
            kill_if_requested(tmp_path, 1, 0)
