"""Regenerate the pinned tables of the tiny-budget ``reproduce --preset mini-cpu`` run.

Runs ``ARGUMENTS`` (a few steps per stage, the preset's 1 thread) on the bundled data into a
temporary directory and writes tests/e2e/pinned/tiny_reproduce.json: the arguments, this
machine's fingerprint (`stabledrive.reproduce.pinning.machine_fingerprint`), the commit, the
sha256 of every table (the cost table's measurements removed) and every number of the JSON
tables. tests/e2e/test_tiny_reproduce_pinned.py reruns the arguments and compares. Run it when
a change moves the numbers on purpose, and commit the file with that change (docs/reproduce.md):

    PYTHONPATH=src OMP_NUM_THREADS=1 python scripts/pin_tiny_reproduce.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from stabledrive.reproduce.pinning import machine_fingerprint, table_digests, table_numbers

ROOT = Path(__file__).resolve().parents[1]
PINNED = ROOT / "tests" / "e2e" / "pinned" / "tiny_reproduce.json"
#: ``stabledrive reproduce`` arguments besides --out / --dataroot: mini-cpu (main fold only)
#: at a few steps per stage, every variant, table and figure of the main fold.
ARGUMENTS = ["--preset", "mini-cpu", "--no-progress",
             "--set", "reproduce.base_steps=20", "--set", "reproduce.smm_init_steps=10",
             "--set", "reproduce.branch_steps=10", "--set", "reproduce.cost_repeats=2",
             "--set", "reproduce.bootstrap_resamples=50"]


def run_tiny_reproduce(out: Path, arguments: list[str], dataroot: Path | None = None
                       ) -> subprocess.CompletedProcess:
    """``python -m stabledrive reproduce --out OUT [--dataroot D] ARGUMENTS`` at 1 thread."""
    command = [sys.executable, "-m", "stabledrive", "reproduce", "--out", str(out), *arguments]
    if dataroot is not None:
        command += ["--dataroot", str(dataroot)]
    return subprocess.run(command, capture_output=True, text=True, check=False,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", type=Path, default=None,
                        help="nuScenes dataroot (default: the bundled data)")
    parser.add_argument("--output", type=Path, default=PINNED, help="the pinned JSON")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        done = run_tiny_reproduce(Path(folder) / "run", ARGUMENTS, args.dataroot)
        if done.returncode != 0:
            sys.exit(f"reproduce failed:\n{done.stderr[-3000:]}")
        digests, numbers = table_digests(Path(folder) / "run"), table_numbers(Path(folder)
                                                                              / "run")
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True, check=False).stdout.strip()
    payload = {"arguments": ARGUMENTS, "fingerprint": machine_fingerprint(),
               "made_at_commit": commit or "unknown", "sha256": digests, "numbers": numbers}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"pinned {len(digests)} tables and {len(numbers)} numbers -> {args.output}")


if __name__ == "__main__":
    main()
