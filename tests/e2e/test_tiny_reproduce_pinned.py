"""The numbers of a tiny-budget ``reproduce --preset mini-cpu`` are pinned.

tests/e2e/pinned/tiny_reproduce.json (written by scripts/pin_tiny_reproduce.py) holds the run's
arguments, the fingerprint of the machine that made it, the sha256 of every table (the cost
table's latency / p90 / FPS / peak-memory measurements removed) and every number of the JSON
tables. On a machine with the same fingerprint the tables must be byte-identical: any change of
the numbers fails here, and the change regenerates the pins and the docs (docs/reproduce.md).
On another fingerprint bitwise equality is not promised (tests/conftest.py), so the numbers are
compared with a tolerance instead, and a warning says so.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from stabledrive.reproduce.pinning import (machine_fingerprint, number_differences,
                                           table_digests, table_numbers)

PINNED = Path(__file__).parent / "pinned" / "tiny_reproduce.json"
#: Another CPU or build: a few ulps per op, amplified over 20 + 10 + 10 training steps.
RTOL, ATOL = 1e-3, 1e-6
REGENERATE = ("if the change of numbers is on purpose, regenerate the pins with `PYTHONPATH=src "
              "OMP_NUM_THREADS=1 python scripts/pin_tiny_reproduce.py` and the documented "
              "tables with their commands (docs/reproduce.md)")


@pytest.mark.slow
def test_tiny_reproduce_tables_equal_the_pinned_ones(dataroot, mini_cache_dir, tmp_path):
    pinned = json.loads(PINNED.read_text())
    out = tmp_path / "run"
    shutil.copytree(mini_cache_dir, out / "cache")  # the same cache key: not rebuilt
    done = subprocess.run([sys.executable, "-m", "stabledrive", "reproduce", "--out", str(out),
                           "--dataroot", str(dataroot), *pinned["arguments"]],
                          capture_output=True, text=True, check=False,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    # The measured inference cost (the other reproduce tests start from a stand-in table): T0,
    # T1-off and StableDrive are one architecture.
    assert "identical parameters, FLOPs and state-dict keys: True" in (out / "summary.md"
                                                                       ).read_text()
    costs = json.loads((out / "tables" / "cost.json").read_text())
    same = {(c["parameters"], c["flops"], c["num_state_dict_keys"]) for c in costs
            if c["name"].startswith(("SMM planner", "MSTS-trained", "StableDrive"))}
    assert len(same) == 1
    digests = table_digests(out)
    assert set(digests) == set(pinned["sha256"]), (
        f"the run wrote other tables than the pinned ones: {sorted(set(digests))} vs "
        f"{sorted(pinned['sha256'])}; {REGENERATE}")
    here = machine_fingerprint()
    if here == pinned["fingerprint"]:
        changed = [name for name, digest in digests.items() if pinned["sha256"][name] != digest]
        differences = number_differences(pinned["numbers"], table_numbers(out), 0.0, 0.0)
        assert not changed, (
            f"same machine fingerprint as the pins, but tables changed: {changed}; first "
            f"changed numbers: {differences[:10]}; {REGENERATE}")
        return
    differences = number_differences(pinned["numbers"], table_numbers(out), RTOL, ATOL)
    assert not differences, (
        f"this machine's fingerprint {here} is not the pins' {pinned['fingerprint']}, so the "
        f"tables were compared by their numbers (rtol {RTOL}, atol {ATOL}), not bitwise; "
        f"{len(differences)} differ: {differences[:10]}; {REGENERATE}")
    warnings.warn(f"tiny reproduce: machine fingerprint {here} differs from the pins' "
                  f"{pinned['fingerprint']}; the tables' numbers agree to rtol {RTOL}, "
                  "not checked bitwise", stacklevel=1)
