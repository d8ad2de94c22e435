"""Table digests ignore exactly the cost table's measurements; numbers compare with a tolerance."""

from __future__ import annotations

import json
import math
from pathlib import Path

from stabledrive.evaluation.cost import InferenceCost, cost_table
from stabledrive.reproduce.pinning import (TIMING_COLUMNS, TIMING_FIELDS, machine_fingerprint,
                                           number_differences, table_digests, table_numbers)


def cost(latency_ms: float, parameters: int = 1000) -> InferenceCost:
    return InferenceCost(name="T0", parameters=parameters, flops=5000, latency_ms=latency_ms,
                         latency_p90_ms=latency_ms + 1, fps=1000 / latency_ms,
                         peak_memory_mb=latency_ms / 10, memory_method="rss", device="cpu",
                         batch_size=1, repeats=2, num_state_dict_keys=7)


def write_run(root: Path, latency_ms: float, parameters: int = 1000, l2: float = 1.5) -> Path:
    tables = root / "tables"
    tables.mkdir(parents=True)
    row = cost(latency_ms, parameters)
    (tables / "cost.json").write_text(json.dumps([row.to_dict()]))
    (tables / "cost.md").write_text("# cost\n\n" + cost_table([row]) + "\n")
    (tables / "main.json").write_text(json.dumps({"T0": {"l2": [l2, 2.0], "ok": True}}))
    return root


def test_digests_drop_the_measurements_and_keep_the_rest(tmp_path) -> None:
    assert set(TIMING_FIELDS) < set(cost(1.0).to_dict())
    header = cost_table([cost(1.0)]).splitlines()[0]
    assert all(f" {column} " in header for column in TIMING_COLUMNS)
    first = table_digests(write_run(tmp_path / "a", 10.0))
    assert set(first) == {"tables/cost.json", "tables/cost.md", "tables/main.json"}
    assert table_digests(write_run(tmp_path / "b", 12.5)) == first  # only timings differ
    other = table_digests(write_run(tmp_path / "c", 10.0, parameters=1001))
    assert other["tables/cost.json"] != first["tables/cost.json"]
    assert other["tables/cost.md"] != first["tables/cost.md"]
    numbers = table_numbers(tmp_path / "b")
    assert numbers["tables/main.json:/T0/l2/0"] == 1.5
    assert "tables/main.json:/T0/ok" not in numbers  # booleans are not numbers
    assert not any(field in place for place in numbers for field in TIMING_FIELDS)


def test_number_differences_within_tolerance_and_not() -> None:
    pinned = {"a": 1.0, "b": math.nan, "c": 2.0}
    assert number_differences(pinned, {"a": 1.0005, "b": math.nan, "c": 2.0}, 1e-3, 0) == []
    lines = number_differences(pinned, {"a": 1.01, "b": math.nan, "d": 3.0}, 1e-3, 0)
    assert lines == ["c: missing", "d: not pinned", "a: 1.01, pinned 1.0"]
    assert set(machine_fingerprint()) >= {"cpu", "cpu_capability", "torch", "numpy"}
