"""Digests of a reproduce run's tables, to pin its numbers and to check a fresh run against them.

A run's tables (``RUN_DIR/tables/*.md`` and ``*.json``) are the numbers of the protocol, except
the inference-cost table's wall-clock and memory measurements (``TIMING_FIELDS`` of
``cost.json``, ``TIMING_COLUMNS`` of ``cost.md``), which no two runs share; those are dropped
before hashing. Bitwise equal tables are expected only on the same CPU, build and thread count
(`machine_fingerprint`; docs/reproduce.md); elsewhere `number_differences` compares the
tables' numbers with a tolerance.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["TIMING_COLUMNS", "TIMING_FIELDS", "machine_fingerprint", "number_differences",
           "table_digests", "table_numbers"]

#: Measured (not computed) fields of ``cost.json``: latency, its p90, FPS, peak memory.
TIMING_FIELDS = ("latency_ms", "latency_p90_ms", "fps", "peak_memory_mb")
#: The same measurements' columns in ``cost.md`` (`stabledrive.evaluation.cost.cost_table`).
TIMING_COLUMNS = ("latency (ms, median)", "p90 (ms)", "FPS", "peak mem (MiB)")


def _without_timings(name: str, text: str) -> str:
    """``text`` of table file ``name`` with the cost table's measurements removed."""
    if name == "cost.json":
        rows = json.loads(text)
        return json.dumps([{k: v for k, v in row.items() if k not in TIMING_FIELDS}
                           for row in rows], indent=2)
    if name != "cost.md":
        return text
    lines, keep = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            cells = line.strip().strip("|").split("|")
            if keep is None:  # the header row decides which columns stay
                keep = [i for i, cell in enumerate(cells) if cell.strip() not in TIMING_COLUMNS]
            line = "|" + "|".join(cells[i] for i in keep) + "|"
        lines.append(line)
    return "\n".join(lines) + "\n"


def _table_files(run_dir: Path) -> list[Path]:
    tables = Path(run_dir) / "tables"
    files = sorted(p for p in tables.iterdir() if p.suffix in (".md", ".json"))
    if not files:
        raise ValueError(f"{tables}: no tables (*.md, *.json); is this a finished reproduce "
                         "run directory?")
    return files


def table_digests(run_dir: Path) -> dict[str, str]:
    """sha256 of every table of a run (``tables/NAME`` -> hex digest), cost measurements
    removed (module docstring)."""
    return {f"tables/{path.name}": hashlib.sha256(
        _without_timings(path.name, path.read_text()).encode()).hexdigest()
        for path in _table_files(run_dir)}


def table_numbers(run_dir: Path) -> dict[str, float]:
    """Every number of the run's JSON tables, cost measurements removed, by its place:
    ``tables/NAME.json:key/key/index`` -> value (booleans and strings left out)."""
    numbers: dict[str, float] = {}

    def walk(value: Any, place: str) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(item, f"{place}/{key}")
        elif isinstance(value, list):
            for index, item in enumerate(value):
                walk(item, f"{place}/{index}")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            numbers[place] = float(value)

    for path in _table_files(run_dir):
        if path.suffix == ".json":
            walk(json.loads(_without_timings(path.name, path.read_text())),
                 f"tables/{path.name}:")
    return numbers


def number_differences(expected: dict[str, float], actual: dict[str, float], rtol: float,
                       atol: float) -> list[str]:
    """Places where ``actual`` leaves |actual - expected| <= atol + rtol |expected| (NaN
    equals NaN), or lacks or adds a number; one line each."""
    lines = [f"{place}: missing" for place in expected if place not in actual]
    lines += [f"{place}: not pinned" for place in actual if place not in expected]
    for place, want in expected.items():
        got = actual.get(place)
        if got is None or (math.isnan(want) and math.isnan(got)):
            continue
        if not abs(got - want) <= atol + rtol * abs(want):
            lines.append(f"{place}: {got!r}, pinned {want!r}")
    return lines


def machine_fingerprint() -> dict[str, str]:
    """What bitwise equality of seeded CPU runs depends on besides the code and the thread
    count (a run's config sets it): the CPU model and the kernels torch picks for it, and the
    torch / numpy / Python builds."""
    fields = {"model name": platform.processor() or platform.machine()}
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():  # Linux: the first processor's identity and instruction set
        for line in cpuinfo.read_text().split("\n\n")[0].splitlines():
            key, _, value = line.partition(":")
            fields[key.strip()] = value.strip()
    cpu_id = " ".join(f"{key} {fields[key]}" for key in ("cpu family", "model", "stepping")
                      if key in fields)
    flags = hashlib.sha256(" ".join(sorted(fields.get("flags", "").split())).encode())
    return {"cpu": fields["model name"], "cpu_id": cpu_id,
            "cpu_flags_sha256": flags.hexdigest()[:16],
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "machine": platform.machine(), "torch": torch.__version__,
            "numpy": np.__version__, "python": ".".join(map(str, sys.version_info[:2]))}
