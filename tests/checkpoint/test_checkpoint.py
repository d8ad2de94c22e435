"""Tests of checkpoint save/load, train–retire, the fixed-midpoint merge and safe loading.

Small synthetic modules stand in for the planner and the scaffold, so these tests depend on
nothing but `stabledrive.checkpoint`.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from stabledrive.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    CheckpointKind,
    MergeReport,
    Stage,
    StateDictMismatchError,
    UnsafeCheckpointError,
    capture_rng_state,
    file_sha256,
    inspect_checkpoint,
    load_checkpoint,
    load_state_dict_any,
    merge_checkpoints,
    merge_state_dicts,
    restore_rng_state,
    retire,
    save_checkpoint,
    strip_wrapper_prefixes,
)

CONFIG = {
    "model": {"d_model": 8, "memory": "smm", "mamba": {"d_state": 16, "expand": 2}},
    "train": {"steps": 10, "seed": 0},
}


class TinyPlanner(nn.Module):
    """Stands in for the planner: float parameters, float buffers and an int64 buffer."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(4, 8)
        self.norm = nn.BatchNorm1d(8)
        self.head = nn.Linear(8, 2)


def _planner(seed: int) -> TinyPlanner:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return TinyPlanner()


def _scaffold(seed: int) -> nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return nn.Sequential(nn.Linear(8, 8), nn.Linear(8, 2))


def _payload(seed: int, stage: str, with_scaffold: bool) -> dict[str, Any]:
    """A checkpoint payload after one AdamW step, as a training loop would save it."""
    planner = _planner(seed)
    scaffold = _scaffold(seed + 100) if with_scaffold else None
    parameters = list(planner.parameters()) + (list(scaffold.parameters()) if scaffold else [])
    optimizer = torch.optim.AdamW(parameters, lr=1e-3)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        loss = planner.head(planner.encoder(torch.randn(3, 4))).square().sum()
        if scaffold is not None:
            loss = loss + scaffold(torch.randn(3, 8)).square().sum()
    loss.backward()
    optimizer.step()
    scheduler.step()
    payload = {
        "config": CONFIG,
        "stage": stage,
        "step": 1,
        "planner": planner.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": capture_rng_state(),
        "extra": {"metrics": {"l2": 1.25}, "note": "synthetic"},
    }
    if scaffold is not None:
        payload["scaffold"] = scaffold.state_dict()
    return payload


def _state_dict(seed: int) -> dict[str, torch.Tensor]:
    """A planner state dict plus a float16 tensor and an equal -inf buffer (an attention mask)."""
    generator = torch.Generator().manual_seed(seed)
    state_dict = dict(_planner(seed).state_dict())
    state_dict["head.scale"] = torch.randn(5, generator=generator).half()
    state_dict["attention_mask"] = torch.tensor([0.0, float("-inf"), 0.0])
    return state_dict


# --------------------------------------------------------------------------------------------
# save / load


def test_save_load_round_trip(tmp_path: Path) -> None:
    payload = _payload(0, "msts", with_scaffold=True)
    path = tmp_path / "run" / "t1.pt"
    save_checkpoint(path, payload)

    loaded = load_checkpoint(path)
    assert loaded["format"] == CHECKPOINT_FORMAT
    assert (loaded["stage"], loaded["step"], loaded["config"]) == ("msts", 1, CONFIG)
    assert loaded["extra"] == payload["extra"]
    for key in ("planner", "scaffold"):
        assert list(loaded[key]) == list(payload[key])
        assert all(torch.equal(loaded[key][name], payload[key][name]) for name in payload[key])
    # The file is plain weights-only data and its training state restores.
    assert torch.load(path, weights_only=True)["stage"] == "msts"
    planner = _planner(7)
    planner.load_state_dict(loaded["planner"], strict=True)
    optimizer = torch.optim.AdamW(list(planner.parameters()) + list(_scaffold(1).parameters()))
    optimizer.load_state_dict(loaded["optimizer"])
    assert "format" not in payload, "the caller's payload must not be mutated"


def test_save_strips_wrapper_prefixes(tmp_path: Path) -> None:
    payload = _payload(0, "msts", with_scaffold=True)
    planner = payload["planner"]
    wrapped = {("module._orig_mod." if i % 2 else "module.") + name: tensor
               for i, (name, tensor) in enumerate(planner.items())}
    scaffold = {"_orig_mod." + name: tensor for name, tensor in payload["scaffold"].items()}
    save_checkpoint(tmp_path / "c.pt", {**payload, "planner": wrapped, "scaffold": scaffold})

    loaded = load_checkpoint(tmp_path / "c.pt")
    assert list(loaded["planner"]) == list(planner)
    assert list(loaded["scaffold"]) == list(payload["scaffold"])
    _planner(3).load_state_dict(loaded["planner"], strict=True)
    assert strip_wrapper_prefixes({"encoder._orig_mod.weight": torch.ones(1)}).keys() == {
        "encoder.weight"}


def test_save_refuses_keys_that_collide_once_unwrapped(tmp_path: Path) -> None:
    payload = _payload(0, "smm", with_scaffold=False)
    planner = {"head.bias": torch.zeros(2), "module.head.bias": torch.ones(2)}
    with pytest.raises(CheckpointError, match=r"'head.bias' and 'module.head.bias'"):
        save_checkpoint(tmp_path / "c.pt", {**payload, "planner": planner})
    assert not (tmp_path / "c.pt").exists()


class _Color(enum.Enum):
    RED = "red"


class _Opaque:
    """An object that only a full unpickle could rebuild."""


@pytest.mark.parametrize(
    ("key", "value", "key_path"),
    [
        ("extra", {"metrics": {"l2": np.float64(1.0)}}, r"extra\.metrics\.l2: a numpy\.float64"),
        ("config", {"model": {"norm": _Color.RED}}, r"config\.model\.norm: a .*_Color"),
        ("rng", {"torch": torch.get_rng_state(), "numpy": np.zeros(3)}, r"rng\.numpy: a numpy"),
        ("optimizer", {"state": {}, "param_groups": [{"hook": _Opaque()}]},
         r"optimizer\.param_groups\[0\]\.hook: a .*_Opaque"),
        ("planner", {"encoder.weight": [1.0, 2.0]}, r"planner\.encoder\.weight: expected a tensor"),
    ],
)
def test_save_refuses_values_that_would_not_load_weights_only(
    tmp_path: Path, key: str, value: Any, key_path: str
) -> None:
    payload = {**_payload(0, "smm", with_scaffold=False), key: value}
    with pytest.raises(CheckpointError, match=key_path):
        save_checkpoint(tmp_path / "c.pt", payload)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"optimiser": {}}, r"unknown top-level keys \['optimiser'\]"),
        ({"stage": "final"}, r"stage 'final' is not one of"),
        ({"step": -1}, r"step must be an int >= 0"),
        ({"step": 1.0}, r"step must be an int >= 0"),
        ({"format": "stabledrive-checkpoint/v0"}, r"unsupported checkpoint format"),
        ({"config": "nuscenes-full"}, r"config: expected a dict"),
    ],
)
def test_save_refuses_malformed_payloads(tmp_path: Path, change: dict, message: str) -> None:
    with pytest.raises(CheckpointError, match=message):
        save_checkpoint(tmp_path / "c.pt", {**_payload(0, "smm", with_scaffold=False), **change})
    payload = _payload(0, "smm", with_scaffold=False)
    del payload["planner"]
    with pytest.raises(CheckpointError, match=r"missing required keys \['planner'\]"):
        save_checkpoint(tmp_path / "c.pt", payload)


def test_save_accepts_stage_enum_and_stores_its_string(tmp_path: Path) -> None:
    save_checkpoint(tmp_path / "c.pt", {**_payload(0, "smm", with_scaffold=False),
                                        "stage": Stage.SMM})
    assert type(torch.load(tmp_path / "c.pt", weights_only=True)["stage"]) is str


def test_atomic_save_leaves_no_partial_output(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    payload = _payload(0, "smm", with_scaffold=False)
    fresh, existing = tmp_path / "fresh.pt", tmp_path / "existing.pt"
    existing.write_bytes(b"old content")

    def failing_save(obj: Any, handle: Any, *args: Any, **kwargs: Any) -> None:
        handle.write(b"PK\x03\x04 half a zip archive")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", failing_save)
    for target in (fresh, existing):
        with pytest.raises(OSError, match="disk full"):
            save_checkpoint(target, payload)
    assert not fresh.exists()
    assert existing.read_bytes() == b"old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.pt"], "temp file left behind"


def test_load_missing_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        load_checkpoint(tmp_path / "nowhere.pt")
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        load_state_dict_any(tmp_path / "nowhere.pt")


@pytest.mark.parametrize("damage", ["truncate", "empty", "junk"])
def test_load_corrupt_file_is_a_clear_error(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "broken.pt"
    save_checkpoint(path, _payload(0, "smm", with_scaffold=False))
    data = path.read_bytes()
    damaged = {"truncate": data[: len(data) // 2], "empty": b"", "junk": b"\x00junk" * 50}
    path.write_bytes(damaged[damage])
    for loader in (load_checkpoint, load_state_dict_any, inspect_checkpoint):
        with pytest.raises(CheckpointError, match=r"broken\.pt is not a valid checkpoint"):
            loader(path)


def test_load_checkpoint_refuses_other_objects(tmp_path: Path) -> None:
    torch.save(_planner(0).state_dict(), tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match=r"plain\.pt is not a stabledrive checkpoint"):
        load_checkpoint(tmp_path / "plain.pt")
    torch.save([torch.ones(2)], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match=r"not a stabledrive checkpoint.*a list"):
        load_checkpoint(tmp_path / "list.pt")
    future = {**_payload(0, "smm", with_scaffold=False), "format": "stabledrive-checkpoint/v9"}
    torch.save(future, tmp_path / "future.pt")
    with pytest.raises(CheckpointError,
                       match=r"unsupported checkpoint format 'stabledrive-checkpoint/v9'"):
        load_checkpoint(tmp_path / "future.pt")


def test_load_state_dict_any_refuses_unknown_layouts(tmp_path: Path) -> None:
    torch.save({"epoch": 3, "weights": [1.0, 2.0]}, tmp_path / "odd.pt")
    with pytest.raises(CheckpointError, match=r"cannot find model weights.*'epoch', 'weights'"):
        load_state_dict_any(tmp_path / "odd.pt")
    torch.save({"state_dict": {"w": torch.ones(1), "step": 3}}, tmp_path / "mixed.pt")
    with pytest.raises(CheckpointError, match=r"'state_dict' must map names to tensors.*'step'"):
        load_state_dict_any(tmp_path / "mixed.pt")


# --------------------------------------------------------------------------------------------
# Safe loading: pickled objects are refused without running anything


class _TouchOnUnpickle:
    """Unpickling this calls open(marker, "w"), which creates the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (open, (str(self.marker), "w"))


def _touch(marker: str) -> None:
    Path(marker).touch()


def test_pickled_object_is_refused_without_executing_it(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pt"
    torch.save({**_planner(0).state_dict(), "hook": _TouchOnUnpickle(marker)}, path)
    for action in (
        lambda: load_checkpoint(path),
        lambda: load_state_dict_any(path),
        lambda: inspect_checkpoint(path),
        lambda: merge_checkpoints(path, path, 0.5, tmp_path / "out.pt"),
    ):
        with pytest.raises(UnsafeCheckpointError, match=r"arbitrary Python objects \(io\.open\)"):
            action()
        assert not marker.exists(), "the pickled payload ran"
    assert not (tmp_path / "out.pt").exists()
    # Control: an unsafe load does run the payload, so the assertions above can fail.
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_pickled_function_reference_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "function.pt"
    torch.save({"weight": torch.ones(2), "callback": _touch}, path)
    with pytest.raises(UnsafeCheckpointError, match=r"_touch.*will not be unpickled"):
        load_state_dict_any(path)


# --------------------------------------------------------------------------------------------
# retire


def test_retire_keeps_exactly_the_planner() -> None:
    t1 = _payload(1, "msts", with_scaffold=True)
    t0 = _payload(2, "smm", with_scaffold=False)
    retired = retire(t1)

    assert retired["stage"] == "retired"
    assert set(retired) == {"format", "config", "stage", "step", "planner", "extra"}
    assert list(retired["planner"]) == list(t1["planner"]) == list(t0["planner"])
    for name, tensor in t1["planner"].items():
        kept = retired["planner"][name]
        assert (kept.shape, kept.dtype) == (tensor.shape, tensor.dtype)
        assert torch.equal(kept, tensor)
    assert retired["extra"]["retire"] == {
        "from_stage": "msts",
        "dropped": ["scaffold", "optimizer", "scheduler", "rng"],
        "scaffold_tensors": 4,
        "scaffold_parameters": 8 * 8 + 8 + 8 * 2 + 2,
    }
    assert retired["extra"]["metrics"] == t1["extra"]["metrics"]
    assert "scaffold" in t1 and "optimizer" in t1 and "retire" not in t1["extra"], "input mutated"


def test_retired_checkpoint_saves_and_loads_strict(tmp_path: Path) -> None:
    save_checkpoint(tmp_path / "t1.pt", _payload(1, "msts", with_scaffold=True))
    retired = retire(load_checkpoint(tmp_path / "t1.pt"))
    save_checkpoint(tmp_path / "t1-off.pt", retired)
    loaded = load_checkpoint(tmp_path / "t1-off.pt")
    assert loaded["stage"] == "retired" and "scaffold" not in loaded
    _planner(0).load_state_dict(loaded["planner"], strict=True)


def test_retire_refuses_scaffold_tensors_inside_the_planner() -> None:
    t1 = _payload(1, "msts", with_scaffold=True)
    leaked = {**t1["planner"], "scaffold.phase_head.weight": torch.ones(2),
              "module.scaffold.gate": torch.ones(1)}
    with pytest.raises(CheckpointError, match=r"2 planner keys.*'scaffold.phase_head.weight'"):
        retire({**t1, "planner": leaked})
    with pytest.raises(CheckpointError, match=r"prefix 'head\.'"):
        retire(t1, scaffold_prefix="head.")


def test_retire_without_a_scaffold_is_refused_unless_allowed() -> None:
    with pytest.raises(CheckpointError, match=r"'smm' checkpoint has no MSTS scaffold"):
        retire(_payload(0, "smm", with_scaffold=False))
    retired = retire(_payload(0, "smm", with_scaffold=False), require_scaffold=False)
    assert retired["extra"]["retire"]["scaffold_tensors"] == 0
    assert retired["extra"]["retire"]["dropped"] == ["optimizer", "scheduler", "rng"]


# --------------------------------------------------------------------------------------------
# merge_state_dicts


def test_midpoint_is_the_element_wise_mean() -> None:
    a, b = _state_dict(1), _state_dict(2)
    merged, report = merge_state_dicts(a, b, 0.5)

    assert list(merged) == list(a)
    for name in report.merged:
        assert merged[name].dtype == a[name].dtype
        if name != "attention_mask":
            assert torch.equal(merged[name], (a[name] + b[name]) / 2), name
    assert torch.equal(merged["attention_mask"], a["attention_mask"]), "equal -inf must stay -inf"
    assert report.copied == ("norm.num_batches_tracked",)
    assert torch.equal(merged["norm.num_batches_tracked"], a["norm.num_batches_tracked"])
    assert report.merged_elements == sum(a[name].numel() for name in report.merged)


def test_alpha_is_the_weight_of_b() -> None:
    a = {"w": torch.zeros(3), "v": torch.tensor([1.0, -2.0, 3.0])}
    b = {"w": torch.full((3,), 4.0), "v": torch.tensor([5.0, 2.0, -1.0])}
    merged, _ = merge_state_dicts(a, b, 0.25)
    assert torch.equal(merged["w"], torch.ones(3))
    assert torch.equal(merged["v"], torch.tensor([2.0, -1.0, 2.0]))


@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_endpoints_are_returned_exactly(alpha: float) -> None:
    a, b = _state_dict(1), _state_dict(2)
    merged, report = merge_state_dicts(a, b, alpha)
    endpoint = a if alpha == 0.0 else b
    assert all(torch.equal(merged[name], endpoint[name]) for name in a)
    assert (report.distance_merged_to_a == 0.0) == (alpha == 0.0)
    assert (report.distance_merged_to_b == 0.0) == (alpha == 1.0)


@pytest.mark.parametrize(("dtype", "tolerance"), [(torch.float32, 1e-6), (torch.float64, 1e-12)])
def test_midpoint_is_equidistant_from_the_endpoints(dtype: torch.dtype, tolerance: float) -> None:
    # Distances are measured to the midpoint as stored, so its rounding to `dtype` sets the
    # tolerance (float16 tensors are left out: their rounding is ~1e-4 relative).
    a, b = ({name: tensor.to(dtype) if tensor.is_floating_point() else tensor
             for name, tensor in _state_dict(seed).items() if name != "head.scale"}
            for seed in (1, 2))
    merged, report = merge_state_dicts(a, b, 0.5)

    def distance(x: dict[str, torch.Tensor], y: dict[str, torch.Tensor]) -> float:
        names = [name for name in report.merged if name != "attention_mask"]
        return math.sqrt(sum(float(((x[n].double() - y[n].double()) ** 2).sum()) for n in names))

    assert report.distance_a_to_b > 0
    assert report.distance_merged_to_a == pytest.approx(report.distance_merged_to_b, rel=tolerance)
    assert report.distance_merged_to_a == pytest.approx(report.distance_a_to_b / 2, rel=tolerance)
    assert report.distance_merged_to_a == pytest.approx(distance(merged, a), rel=1e-12)
    assert report.distance_a_to_b == pytest.approx(distance(a, b), rel=1e-12)


def test_tensors_equal_in_both_endpoints_stay_bit_identical() -> None:
    generator = torch.Generator().manual_seed(0)
    shared = {"w64": torch.randn(1000, generator=generator, dtype=torch.float64),
              "w32": torch.randn(1000, generator=generator)}
    merged, report = merge_state_dicts(shared, {n: t.clone() for n, t in shared.items()}, 0.3)
    assert all(torch.equal(merged[name], shared[name]) for name in shared)
    assert report.distance_a_to_b == report.distance_merged_to_a == 0.0


def test_merge_does_not_mutate_its_inputs() -> None:
    a, b = _state_dict(1), _state_dict(2)
    a_before = {name: tensor.clone() for name, tensor in a.items()}
    b_before = {name: tensor.clone() for name, tensor in b.items()}
    merged, _ = merge_state_dicts(a, b, 0.3)
    for name in a:
        assert torch.equal(a[name], a_before[name]) and torch.equal(b[name], b_before[name])
        assert merged[name].data_ptr() not in (a[name].data_ptr(), b[name].data_ptr())


@given(alpha=st.floats(0.0, 1.0), seed=st.integers(0, 2**16))
@settings(max_examples=25, deadline=None)
def test_merge_lies_between_the_endpoints(alpha: float, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    a = {"w": torch.randn(16, generator=generator), "h": torch.randn(4, generator=generator).half()}
    b = {"w": torch.randn(16, generator=generator), "h": torch.randn(4, generator=generator).half()}
    merged, report = merge_state_dicts(a, b, alpha)
    for name in a:
        assert torch.all(torch.minimum(a[name], b[name]) <= merged[name])
        assert torch.all(merged[name] <= torch.maximum(a[name], b[name]))
    assert report.distance_merged_to_a + report.distance_merged_to_b == pytest.approx(
        report.distance_a_to_b, rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("alpha", [-0.1, 1.5, float("nan"), True, "0.5"])
def test_merge_refuses_alpha_outside_the_unit_interval(alpha: Any) -> None:
    with pytest.raises(ValueError, match=r"alpha must be a real number in \[0, 1\]"):
        merge_state_dicts(_state_dict(1), _state_dict(2), alpha)


def test_merge_refuses_names_present_on_one_side_only() -> None:
    a, b = _state_dict(1), _state_dict(2)
    a["extra_a.weight"] = torch.ones(1)
    b["extra_b.weight"] = torch.ones(1)
    with pytest.raises(StateDictMismatchError) as error:
        merge_state_dicts(a, b)
    assert "1 names only in A: ['extra_a.weight']" in str(error.value)
    assert "1 names only in B: ['extra_b.weight']" in str(error.value)


def test_merge_lists_the_first_few_of_many_missing_names() -> None:
    a = {f"layer{i}.weight": torch.ones(1) for i in range(30)}
    with pytest.raises(StateDictMismatchError,
                       match=r"30 names only in A: \['layer0.weight'.*and 22 more\]"):
        merge_state_dicts(a, {})


def test_merge_refuses_shape_and_dtype_mismatches() -> None:
    a, b = _state_dict(1), _state_dict(2)
    b["encoder.weight"] = torch.zeros(8, 5)
    b["head.bias"] = b["head.bias"].double()
    with pytest.raises(StateDictMismatchError) as error:
        merge_state_dicts(a, b)
    message = str(error.value)
    assert "1 shape mismatches (A vs B): ['encoder.weight (8, 4) vs (8, 5)']" in message
    assert "1 dtype mismatches (A vs B): ['head.bias torch.float32 vs torch.float64']" in message


def test_merge_refuses_unequal_integer_buffers() -> None:
    a, b = _state_dict(1), _state_dict(2)
    b["norm.num_batches_tracked"] = torch.tensor(7)
    b["flags"] = torch.tensor([True, False])
    a["flags"] = torch.tensor([True, True])
    with pytest.raises(StateDictMismatchError,
                       match=r"2 non-floating tensors differ.*'norm.num_batches_tracked', 'flags'"):
        merge_state_dicts(a, b)


def test_merge_refuses_non_tensor_values() -> None:
    a, b = _state_dict(1), _state_dict(2)
    a["version"] = 3
    b["version"] = 3
    with pytest.raises(StateDictMismatchError,
                       match=r"entries of A are not tensors: \['version'\]"):
        merge_state_dicts(a, b)


def test_merge_report_serialises() -> None:
    _, report = merge_state_dicts(_state_dict(1), _state_dict(2), 0.5)
    as_dict = json.loads(json.dumps(report.to_dict()))
    assert as_dict["alpha"] == 0.5 and as_dict["copied"] == ["norm.num_batches_tracked"]
    markdown = report.to_markdown()
    assert markdown.startswith("| quantity | value |")
    assert f"{report.distance_a_to_b:.6g}" in markdown
    assert isinstance(report, MergeReport)


# --------------------------------------------------------------------------------------------
# merge_checkpoints


def _endpoints(tmp_path: Path) -> tuple[Path, Path]:
    """T0 (SMM-only, with training state) and T1 (MSTS, scaffold still attached) on disk."""
    t0, t1 = tmp_path / "t0.pt", tmp_path / "t1.pt"
    save_checkpoint(t0, _payload(1, "smm", with_scaffold=False))
    save_checkpoint(t1, _payload(2, "msts", with_scaffold=True))
    return t0, t1


def test_merge_checkpoints_builds_the_midpoint_checkpoint(tmp_path: Path) -> None:
    t0, t1 = _endpoints(tmp_path)
    t1_off = tmp_path / "t1-off.pt"
    save_checkpoint(t1_off, retire(load_checkpoint(t1)))
    out = tmp_path / "midpoint.pt"
    report = merge_checkpoints(t0, t1_off, 0.5, out)

    merged = load_checkpoint(out)
    expected, _ = merge_state_dicts(load_checkpoint(t0)["planner"],
                                    load_checkpoint(t1_off)["planner"])
    assert (merged["stage"], merged["config"], merged["step"]) == ("merged", CONFIG, 1)
    assert set(merged) == {"format", "config", "stage", "step", "planner", "extra"}
    assert all(torch.equal(merged["planner"][name], expected[name]) for name in expected)
    _planner(0).load_state_dict(merged["planner"], strict=True)
    assert merged["extra"]["alpha"] == 0.5
    sources = merged["extra"]["sources"]
    assert [source["sha256"] for source in sources] == [file_sha256(t0), file_sha256(t1_off)]
    assert [source["stage"] for source in sources] == ["smm", "retired"]
    assert merged["extra"]["report"] == report.to_dict()
    assert report.excluded == ("A.optimizer", "A.scheduler", "A.rng")


def test_merge_checkpoints_excludes_an_unretired_scaffold(tmp_path: Path) -> None:
    t0, t1 = _endpoints(tmp_path)
    report = merge_checkpoints(t0, t1, 0.5, tmp_path / "out.pt")
    assert "B.scaffold" in report.excluded and "B.optimizer" in report.excluded
    assert "scaffold" not in load_checkpoint(tmp_path / "out.pt")


def test_merge_checkpoints_refuses_different_architectures(tmp_path: Path) -> None:
    t0, _ = _endpoints(tmp_path)
    other_config = {**CONFIG, "model": {**CONFIG["model"], "d_model": 16, "mamba": {"d_state": 8}}}
    other = tmp_path / "other.pt"
    save_checkpoint(other, {**_payload(2, "smm", with_scaffold=False), "config": other_config})
    with pytest.raises(CheckpointError) as error:
        merge_checkpoints(t0, other, 0.5, tmp_path / "out.pt")
    message = str(error.value)
    assert "model.d_model: 8 (A) vs 16 (B)" in message
    assert "model.mamba.d_state: 16 (A) vs 8 (B)" in message
    assert "model.mamba.expand: 2 (A) vs absent (B)" in message
    assert not (tmp_path / "out.pt").exists()


def test_merge_checkpoints_refuses_to_overwrite_an_input(tmp_path: Path) -> None:
    t0, t1 = _endpoints(tmp_path)
    before = t0.read_bytes()
    with pytest.raises(ValueError, match="is one of the merge inputs"):
        merge_checkpoints(t0, t1, 0.5, t0)
    assert t0.read_bytes() == before


def test_plain_state_dicts_merge(tmp_path: Path) -> None:
    a, b = _state_dict(1), _state_dict(2)
    torch.save(a, tmp_path / "a.pth")
    torch.save(b, tmp_path / "b.pth")
    report = merge_checkpoints(tmp_path / "a.pth", tmp_path / "b.pth", 0.25, tmp_path / "c.pth")

    loaded, kind = load_state_dict_any(tmp_path / "c.pth")
    expected, _ = merge_state_dicts(a, b, 0.25)
    assert kind is CheckpointKind.PLAIN and report.excluded == ()
    assert list(loaded) == list(expected)
    assert all(torch.equal(loaded[name], expected[name]) for name in expected)


def test_mmengine_style_checkpoints_merge(tmp_path: Path) -> None:
    for seed, name in ((1, "a.pth"), (2, "b.pth")):
        payload = _payload(seed, "smm", with_scaffold=False)
        torch.save({
            "meta": {"epoch": 4, "iter": 120, "dataset_meta": {"classes": ("car", "pedestrian")}},
            "state_dict": payload["planner"],
            "optimizer": payload["optimizer"],
            "message_hub": {"log_scalars": {}},
        }, tmp_path / name)
    report = merge_checkpoints(tmp_path / "a.pth", tmp_path / "b.pth", 0.5, tmp_path / "c.pth")

    out = torch.load(tmp_path / "c.pth", weights_only=True)
    assert set(out) == {"state_dict", "meta"}
    assert out["meta"]["dataset_meta"] == {"classes": ("car", "pedestrian")}
    assert out["meta"]["alpha"] == 0.5 and len(out["meta"]["sources"]) == 2
    assert out["meta"]["sources"][1]["sha256"] == file_sha256(tmp_path / "b.pth")
    assert set(report.excluded) == {"A.optimizer", "A.message_hub", "B.optimizer", "B.message_hub"}
    a, kind = load_state_dict_any(tmp_path / "a.pth")
    b, _ = load_state_dict_any(tmp_path / "b.pth")
    assert kind is CheckpointKind.MMENGINE
    assert all(torch.equal(out["state_dict"][n], merge_state_dicts(a, b)[0][n]) for n in a)
    assert inspect_checkpoint(tmp_path / "a.pth")["step"] == 120


def test_safetensors_files_merge(tmp_path: Path) -> None:
    safetensors_torch = pytest.importorskip("safetensors.torch")
    a, b = _state_dict(1), _state_dict(2)
    safetensors_torch.save_file(a, str(tmp_path / "a.safetensors"))
    safetensors_torch.save_file(b, str(tmp_path / "b.safetensors"))
    merge_checkpoints(tmp_path / "a.safetensors", tmp_path / "b.safetensors", 0.5,
                      tmp_path / "c.safetensors")

    loaded, kind = load_state_dict_any(tmp_path / "c.safetensors")
    expected, _ = merge_state_dicts(a, b)
    assert kind is CheckpointKind.SAFETENSORS
    assert all(torch.equal(loaded[name], expected[name]) for name in expected)
    from safetensors import safe_open

    with safe_open(str(tmp_path / "c.safetensors"), framework="pt") as handle:
        assert json.loads(handle.metadata()["alpha"]) == 0.5
    (tmp_path / "bad.safetensors").write_bytes(b"\x08\x00\x00\x00")
    with pytest.raises(CheckpointError, match=r"bad\.safetensors is not a valid safetensors file"):
        load_state_dict_any(tmp_path / "bad.safetensors")


# --------------------------------------------------------------------------------------------
# inspect, rng


def test_inspect_checkpoint_summarises(tmp_path: Path) -> None:
    path = tmp_path / "t1.pt"
    save_checkpoint(path, _payload(1, "msts", with_scaffold=True))
    summary = inspect_checkpoint(path)

    assert json.loads(json.dumps(summary)) == summary
    assert summary["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() == file_sha256(path)
    assert (summary["kind"], summary["stage"], summary["step"]) == ("stabledrive", "msts", 1)
    assert summary["planner_tensors"] == 9
    planner = _planner(0).state_dict()
    assert summary["planner_parameters"] == sum(tensor.numel() for tensor in planner.values())
    assert summary["planner_dtypes"] == {"float32": 8, "int64": 1}
    assert (summary["scaffold_tensors"], summary["scaffold_parameters"]) == (4, 90)
    assert summary["has_optimizer"] and summary["has_scheduler"] and summary["has_rng"]
    assert summary["config_sections"] == ["model", "train"]
    assert summary["model_config"] == CONFIG["model"]


def test_rng_state_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    def draw() -> tuple[list[float], list[float], float]:
        return torch.rand(3).tolist(), np.random.rand(3).tolist(), random.random()

    state = capture_rng_state()
    expected = draw()
    payload = {**_payload(0, "smm", with_scaffold=False), "rng": state}
    save_checkpoint(tmp_path / "c.pt", payload)
    draw()
    restore_rng_state(load_checkpoint(tmp_path / "c.pt")["rng"])
    assert draw() == expected


def test_no_private_checkpoint_name_is_imported_elsewhere() -> None:
    """checkpoint/'s modules share public names only (io's helpers are documented API)."""
    import ast

    package = Path(__file__).resolve().parents[1] / "src" / "stabledrive"
    crossings = []
    for path in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.ImportFrom) and node.module
                    and node.module.startswith("stabledrive.checkpoint")):
                crossings += [f"{path.relative_to(package)}: {node.module}.{alias.name}"
                              for alias in node.names if alias.name.startswith("_")]
    assert crossings == []
