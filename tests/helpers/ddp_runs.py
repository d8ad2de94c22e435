"""torchrun jobs for DDP tests that see every rank's weights, not only rank 0's checkpoint.

`torchrun` starts ``stabledrive train`` through `RANK_WEIGHTS`, a wrapper that patches the
training engine's collective ``save_run``: after each checkpoint every rank also writes its own
model weights to ``DUMP/rank{R}_step{S}.pt``, and with ``kill_at`` every rank stops right after
that step's checkpoint (a killed job, for resume tests).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]

RANK_WEIGHTS = """
import importlib
import inspect
import os
import sys
from pathlib import Path

import torch

from stabledrive.cli import main

module = importlib.import_module(os.environ["DDP_TEST_SAVE_MODULE"])
save = module.save_run
signature = inspect.signature(save)
dump = Path(os.environ["DDP_TEST_DUMP"])
kill_at = int(os.environ.get("DDP_TEST_KILL_AT", "0"))


def save_and_dump(*args, **kwargs):
    save(*args, **kwargs)
    bound = signature.bind(*args, **kwargs).arguments
    run, step, context = bound["run"], bound["step"], bound["context"]
    model = run.planner if hasattr(run, "planner") else run.model
    dump.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), dump / f"rank{context.rank}_step{step}.pt")
    if step == kill_at:
        raise SystemExit(3)


module.save_run = save_and_dump
sys.exit(main(sys.argv[1:]))
"""


def torchrun(tmp: Path, save_module: str, args: list[str], dump: Path | None = None,
             kill_at: int = 0, ranks: int = 2, timeout: int = 300
             ) -> subprocess.CompletedProcess:
    """``torchrun --nproc_per_node ranks`` of ``stabledrive ARGS``; with ``dump`` through
    `RANK_WEIGHTS` (``save_module``: the module whose ``save_run`` the loop calls)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "src")}
    program = ["-m", "stabledrive"]
    if dump is not None:
        script = tmp / "rank_weights.py"
        script.write_text(RANK_WEIGHTS)
        program = [str(script)]
        env.update({"DDP_TEST_SAVE_MODULE": save_module, "DDP_TEST_DUMP": str(dump),
                    "DDP_TEST_KILL_AT": str(kill_at)})
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc_per_node", str(ranks), *program, *args]
    return subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout,
                          check=False)


def assert_same_weights(dump: Path, step: int, ranks: int = 2) -> dict[str, torch.Tensor]:
    """Every rank's weights after ``step`` are bit-identical; returns rank 0's."""
    weights = [torch.load(dump / f"rank{rank}_step{step}.pt", weights_only=True)
               for rank in range(ranks)]
    assert weights[0], "no weights dumped"
    for other in weights[1:]:
        assert set(other) == set(weights[0])
        for name, tensor in weights[0].items():
            assert torch.equal(other[name], tensor), f"ranks differ in {name}"
    return weights[0]
