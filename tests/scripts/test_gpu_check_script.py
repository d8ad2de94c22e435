"""scripts/gpu_check.sh cannot run here (no GPU), nor scripts/device_bundle.sh --run (it runs
it); what a CPU can check of them is checked."""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "gpu_check.sh"
BUNDLE = ROOT / "scripts" / "device_bundle.sh"


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_perception",
                                                  ROOT / "benchmarks" / "bench_perception.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _commands() -> list[list[str]]:
    text = SCRIPT.read_text().replace("\\\n", " ")  # join continuation lines
    lines = [line.strip() for line in text.splitlines() if not line.lstrip().startswith("#")]
    return [shlex.split(line) for line in lines if line]


def test_script_parses_and_every_benchmark_call_has_valid_arguments() -> None:
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    parser = _bench_module().build_parser()
    calls = [words[words.index("benchmarks/bench_perception.py") + 1:]
             for words in _commands() if "benchmarks/bench_perception.py" in words]
    assert len(calls) == 2
    for arguments in calls:
        args = parser.parse_args(arguments)  # argparse exits on an unknown flag or value
        assert args.device == "cuda"
        for dtype in args.dtypes.split(","):
            assert dtype in ("fp32", "fp16", "bf16")
        for part in args.parts.split(","):
            assert part in ("forward", "aggregation", "train")


def test_script_names_existing_tests_and_time_limits_fit_eight_minutes() -> None:
    words = [w for command in _commands() for w in command]
    tests = [w for w in words if w.startswith("tests/")]  # files or node ids
    assert tests and all((ROOT / t.split("::")[0]).is_file() for t in tests)
    limits = [int(m) for m in re.findall(r"timeout (\d+)", SCRIPT.read_text())]
    assert limits and sum(limits) <= 8 * 60
    # the CUDA tests are collected and skipped on a CPU, not broken
    if not torch.cuda.is_available():
        run = subprocess.run([sys.executable, "-m", "pytest", "-q",
                              "-rs", "-p", "no:cacheprovider", *tests], capture_output=True,
                             text=True, cwd=ROOT, timeout=300)
        assert run.returncode == 0 and "SKIPPED" in run.stdout, run.stdout + run.stderr


def test_device_bundle_parses_and_refuses_a_missing_dataroot(tmp_path: Path) -> None:
    subprocess.run(["bash", "-n", str(BUNDLE)], check=True)
    # A folder that is not a nuScenes dataroot (no v1.0-mini tables): refused before any
    # download or write.
    run = subprocess.run(["bash", str(BUNDLE)], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "STABLEDRIVE_DATAROOT": str(tmp_path)})
    assert run.returncode == 2, run.stdout + run.stderr
    assert f"no bundled data at {tmp_path} (expected {tmp_path}/v1.0-mini" in run.stderr
