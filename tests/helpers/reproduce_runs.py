"""A stand-in inference-cost table for ``reproduce`` tests that do not measure the cost.

``reproduce`` reuses an existing ``RUN_DIR/tables/cost.json`` (the resume behaviour), so a run
seeded with `write_stand_in_costs` starts no cost subprocesses (~5 s each, six of them).
tests/e2e/test_tiny_reproduce_pinned.py measures the real table and pins it.
"""

from __future__ import annotations

import json
from pathlib import Path

from stabledrive.evaluation.cost import InferenceCost
from stabledrive.reproduce.plan import COST_VARIANTS, LABELS


def write_stand_in_costs(run_dir: Path) -> Path:
    """RUN_DIR/tables/cost.json with made-up costs (the same in every run) of every cost
    variant; returns its path."""
    costs = [InferenceCost(name=LABELS[name], parameters=1000, flops=2000, latency_ms=1.0,
                           latency_p90_ms=1.5, fps=1000.0, peak_memory_mb=0.0,
                           memory_method="stand-in", device="cpu", batch_size=1, repeats=1,
                           num_state_dict_keys=10).to_dict() for name in COST_VARIANTS]
    path = run_dir / "tables" / "cost.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(costs))
    return path
