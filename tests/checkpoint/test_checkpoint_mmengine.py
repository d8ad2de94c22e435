"""OpenMMLab 2.x (mmengine) checkpoints, the safetensors extra and ``ckpt export``.

The mmengine file is built here without mmengine: a throw-away module registered as
``mmengine.logging.history_buffer`` holds a ``HistoryBuffer`` class, so pickling writes exactly
the global mmengine writes (``Runner.save_checkpoint``: ``meta``, ``state_dict`` from
``weights_to_cpu`` with its ``_metadata``, ``message_hub`` from ``MessageHub.state_dict`` with
``log_scalars`` of history buffers, ``optimizer``, ``param_schedulers``). The module is removed
before loading, so nothing of it can run.
"""

from __future__ import annotations

import sys
import tomllib
import types
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from stabledrive.checkpoint import (CheckpointKind, UnsafeCheckpointError, inspect_checkpoint,
                                    load_state_dict_any, merge_checkpoints)
from stabledrive.checkpoint.export import export_state_dict
from stabledrive.checkpoint.io import OptionalDependencyError
from stabledrive.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _fake_mmengine(monkeypatch: pytest.MonkeyPatch) -> type:
    class HistoryBuffer:  # the state mmengine's HistoryBuffer pickles (its __init__ fields)
        def __init__(self, log_history: list[float], count_history: list[int]) -> None:
            self.max_length = 1000000
            self._log_history = np.array(log_history)
            self._count_history = np.array(count_history)

    module = types.ModuleType("mmengine.logging.history_buffer")
    HistoryBuffer.__module__ = module.__name__
    HistoryBuffer.__qualname__ = "HistoryBuffer"
    module.HistoryBuffer = HistoryBuffer  # type: ignore[attr-defined]
    for name in ("mmengine", "mmengine.logging"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return HistoryBuffer


def _state_dict(seed: int) -> OrderedDict:
    generator = torch.Generator().manual_seed(seed)
    state = OrderedDict([("backbone.conv.weight", torch.randn(4, 3, generator=generator)),
                         ("head.fc.bias", torch.randn(4, generator=generator)),
                         ("head.bn.num_batches_tracked", torch.tensor(7))])
    state._metadata = OrderedDict({"": {"version": 1}, "head.bn": {"version": 2}})  # type: ignore[attr-defined]
    return state


def _write_mmengine(path: Path, monkeypatch: pytest.MonkeyPatch, seed: int = 0) -> None:
    with monkeypatch.context() as patch:
        HistoryBuffer = _fake_mmengine(patch)
        checkpoint = {
            "meta": {"epoch": 3, "iter": 1200, "seed": np.int64(42), "cfg": "model = dict()",
                     "experiment_name": "sparsedrive_r50", "time": "20260101_000000",
                     "mmengine_version": "0.10.4", "dataset_meta": {"classes": ("car", "bus")},
                     "best_score": np.float64(0.71)},
            "state_dict": _state_dict(seed),
            "message_hub": {
                "log_scalars": OrderedDict({"train/loss": HistoryBuffer([0.9, 0.7], [1, 1]),
                                            "train/lr": HistoryBuffer([1e-4], [1])}),
                "runtime_info": OrderedDict({"epoch": 3, "iter": 1200,
                                             "best_ckpt_score": np.float32(0.5)}),
                "resumed_keys": OrderedDict({"train/loss": True, "epoch": True}),
            },
            "optimizer": {"state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.zeros(4)}},
                          "param_groups": [{"lr": 1e-4, "betas": (0.9, 0.999), "params": [0]}]},
            "param_schedulers": [{"base_lrs": [1e-4], "last_step": 3, "verbose": False}],
        }
        torch.save(checkpoint, path)
    assert "mmengine.logging.history_buffer" not in sys.modules


def test_mmengine_checkpoint_loads_without_mmengine(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "epoch_3.pth"
    _write_mmengine(path, monkeypatch)
    with pytest.raises(Exception, match="Unsupported global|not an allowed global|HistoryBuffer"):
        torch.load(path, weights_only=True)  # what refused these files before
    state_dict, kind = load_state_dict_any(path)
    assert kind is CheckpointKind.MMENGINE
    expected = _state_dict(0)
    assert list(state_dict) == list(expected)
    for name, tensor in expected.items():
        assert torch.equal(state_dict[name], tensor)
    summary = inspect_checkpoint(path)
    assert summary["kind"] == "mmengine" and summary["step"] == 1200
    assert summary["has_optimizer"] and summary["planner_tensors"] == 3


def test_history_buffers_and_numpy_values_become_builtins(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from stabledrive.checkpoint.io import read_model_file

    path = tmp_path / "epoch_3.pth"
    _write_mmengine(path, monkeypatch)
    container = read_model_file(path).container
    loss = container["message_hub"]["log_scalars"]["train/loss"]
    assert loss == {"log_history": [0.9, 0.7], "count_history": [1, 1], "max_length": 1000000}
    assert type(container["meta"]["seed"]) is int and container["meta"]["seed"] == 42
    assert type(container["meta"]["best_score"]) is float
    assert container["meta"]["dataset_meta"] == {"classes": ("car", "bus")}
    assert type(container["message_hub"]["runtime_info"]["best_ckpt_score"]) is float


def test_mmengine_merge_and_export_write_plain_weights_only_files(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = tmp_path / "a.pth", tmp_path / "b.pth"
    _write_mmengine(a, monkeypatch, seed=0)
    _write_mmengine(b, monkeypatch, seed=1)
    merge_checkpoints(a, b, 0.5, tmp_path / "mid.pth")
    merged = torch.load(tmp_path / "mid.pth", weights_only=True)  # no allowlist needed
    assert merged["meta"]["iter"] == 1200 and type(merged["meta"]["seed"]) is int
    expected = 0.5 * (_state_dict(0)["head.fc.bias"] + _state_dict(1)["head.fc.bias"])
    assert torch.allclose(merged["state_dict"]["head.fc.bias"], expected)
    kind, count = export_state_dict(a, tmp_path / "plain.pth")
    exported = torch.load(tmp_path / "plain.pth", weights_only=True)
    assert kind is CheckpointKind.MMENGINE and count == 3 and list(exported) == ["state_dict"]
    assert torch.equal(exported["state_dict"]["backbone.conv.weight"],
                       _state_dict(0)["backbone.conv.weight"])


def test_ckpt_export_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                             capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "epoch_3.pth"
    _write_mmengine(source, monkeypatch)
    assert main(["ckpt", "export", str(source), "--out", str(tmp_path / "w.pth")]) == 0
    assert "3 tensors" in capsys.readouterr().out
    assert main(["ckpt", "export", str(source), "--out", str(tmp_path / "w.pth")]) == 2
    assert "--force" in capsys.readouterr().err


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (Path.write_text, (str(self.marker), "ran"))  # type: ignore[return-value]


def test_an_unknown_object_beside_the_allowlist_is_still_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    marker = tmp_path / "executed"
    path = tmp_path / "evil.pth"
    with monkeypatch.context() as patch:
        HistoryBuffer = _fake_mmengine(patch)
        torch.save({"state_dict": _state_dict(0),
                    "message_hub": {"log_scalars": {"loss": HistoryBuffer([1.0], [1])}},
                    "meta": {"hook": _Payload(marker), "seed": np.int64(1)}}, path)
    with pytest.raises(UnsafeCheckpointError) as refusal:
        load_state_dict_any(path)
    assert not marker.exists()
    message = str(refusal.value)
    assert "pathlib.Path" in message  # what the payload needs; the allowlisted names are not
    assert "numpy" not in message and "HistoryBuffer" not in message


def test_safetensors_is_a_declared_extra() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extra = project["optional-dependencies"]["safetensors"]
    assert any(requirement.startswith("safetensors") for requirement in extra)


def test_missing_safetensors_is_one_line_naming_the_extra(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "safetensors", None)  # as if not installed
    monkeypatch.setitem(sys.modules, "safetensors.torch", None)
    source = tmp_path / "w.pth"
    torch.save(dict(_state_dict(0)), source)
    for argv in (["ckpt", "export", str(source), "--out", str(tmp_path / "w.safetensors")],
                 ["ckpt", "merge", str(source), str(source), "--out",
                  str(tmp_path / "m.safetensors")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "pip install 'stabledrive[safetensors]'" in err
        assert "Traceback" not in err
    (tmp_path / "x.safetensors").write_bytes(b"\0" * 16)
    with pytest.raises(OptionalDependencyError, match=r"stabledrive\[safetensors\]"):
        load_state_dict_any(tmp_path / "x.safetensors")
    assert not (tmp_path / "w.safetensors").exists() and not (tmp_path / "m.safetensors").exists()


def test_safetensors_round_trip_when_installed(tmp_path: Path) -> None:
    pytest.importorskip("safetensors")
    source = tmp_path / "w.pth"
    torch.save(dict(_state_dict(0)), source)
    export_state_dict(source, tmp_path / "w.safetensors")
    state_dict, kind = load_state_dict_any(tmp_path / "w.safetensors")
    assert kind is CheckpointKind.SAFETENSORS
    assert torch.equal(state_dict["head.fc.bias"], _state_dict(0)["head.fc.bias"])
