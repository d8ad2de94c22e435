"""The training loop on the bundled data: learning, resume, stages, bad input, retire, merge."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest
import torch

from stabledrive.checkpoint import (CheckpointError, StateDictMismatchError, file_sha256,
                                    load_checkpoint, merge_state_dicts, retire, save_checkpoint)
from stabledrive.config import MINI_CPU, ModelConfig, from_dict
from stabledrive.models.planner import Planner
from stabledrive.training.engine import NonFiniteLossError, lr_factor
from stabledrive.training.loop import build_optimizer
from stabledrive.training.run import config_for_stage, train
from stabledrive.training.step_log import read_log

TINY = ["model.d_model=32", "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
        "model.max_agents=16", "model.mamba.d_state=8", "scaffold.mamba.d_state=8",
        "train.batch_size=4", "train.segments_per_scene=2", "optim.warmup_steps=2"]


def tiny(stage: str, steps: int, *overrides: str):
    return config_for_stage(MINI_CPU, stage, [*TINY, f"train.steps={steps}", *overrides])


def run(stage: str, steps: int, cache, out: Path, init: Path | None = None, *overrides: str,
        **kwargs):
    return train(tiny(stage, steps, *overrides), stage, cache, out, init=init,
                 show_progress=False, **kwargs)


@pytest.fixture(scope="module")
def theta_init(mini_cache, tmp_path_factory) -> Path:
    """A short base run and the SMM initialisation from it (0 extra steps)."""
    root = tmp_path_factory.mktemp("protocol")
    run("base", 4, mini_cache, root / "base")
    run("smm-init", 0, mini_cache, root / "init", root / "base" / "checkpoint.pt")
    return root / "init" / "checkpoint.pt"


def weights(path: Path) -> dict[str, torch.Tensor]:
    checkpoint = load_checkpoint(path)
    state = {f"planner.{k}": v for k, v in checkpoint["planner"].items()}
    state.update({f"scaffold.{k}": v for k, v in (checkpoint["scaffold"] or {}).items()})
    return state


def test_schedule_warms_up_then_anneals() -> None:
    cfg = MINI_CPU.optim  # warm-up 50 steps
    assert lr_factor(0, 300, cfg) == pytest.approx(1 / 50)
    assert lr_factor(49, 300, cfg) == pytest.approx(1.0)
    assert lr_factor(50, 300, cfg) == pytest.approx(1.0)
    assert lr_factor(300, 300, cfg) == pytest.approx(cfg.min_lr_ratio)
    values = [lr_factor(s, 300, cfg) for s in range(50, 301)]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_optimizer_steps_equal_the_one_tensor_at_a_time_adamw() -> None:
    """build_optimizer's multi-tensor AdamW gives torch's default CPU AdamW's (a loop over the
    tensors) weights and moments bit for bit, decayed and undecayed groups alike."""
    cfg = MINI_CPU.optim

    def model() -> torch.nn.Module:
        torch.manual_seed(0)
        return torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.LayerNorm(16),
                                   torch.nn.Linear(16, 3))

    fast, plain = model(), model()
    optimizer = build_optimizer([fast], cfg)
    reference = torch.optim.AdamW(
        [{"params": [p for p in plain.parameters() if p.dim() >= 2],
          "weight_decay": cfg.weight_decay},
         {"params": [p for p in plain.parameters() if p.dim() < 2], "weight_decay": 0.0}],
        lr=cfg.lr, betas=(float(cfg.betas[0]), float(cfg.betas[1])), foreach=False)
    generator = torch.Generator().manual_seed(1)
    for _ in range(4):
        inputs = torch.randn(32, 8, generator=generator)
        for network, step in ((fast, optimizer), (plain, reference)):
            step.zero_grad()
            network(inputs).square().mean().backward()
            step.step()
    for (name, value), expected in zip(fast.named_parameters(), plain.parameters()):
        assert torch.equal(value, expected), name
        for key in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(optimizer.state[value][key], reference.state[expected][key])


def test_base_training_loss_falls(mini_cache, tmp_path) -> None:
    result = run("base", 40, mini_cache, tmp_path, None, "optim.lr=3e-3")
    log = read_log(result.log)
    assert list(log["step"]) == list(range(1, 41))
    assert log["loss"][-8:].mean() < 0.75 * log["loss"][:8].mean()
    checkpoint = load_checkpoint(result.checkpoint)
    assert checkpoint["stage"] == "base" and checkpoint["step"] == 40
    assert checkpoint["scaffold"] is None
    assert not any(name.startswith("memory.") for name in checkpoint["planner"])
    assert (tmp_path / "config.json").is_file()


def test_smm_init_loads_every_base_tensor_and_keeps_memory_fresh(theta_init) -> None:
    checkpoint = load_checkpoint(theta_init)
    base = load_checkpoint(theta_init.parent.parent / "base" / "checkpoint.pt")
    record = checkpoint["extra"]["init"]
    assert record["loaded"] == len(base["planner"]) and record["stage"] == "base"
    assert record["fresh"] and all(name.startswith("memory.") for name in record["fresh"])
    for name, tensor in base["planner"].items():
        assert torch.equal(checkpoint["planner"][name], tensor), name
    assert checkpoint["planner"]["memory.alpha"].item() == pytest.approx(1e-3)


def test_memory_is_carried_per_row_and_reset_on_new_segments(mini_cache, theta_init,
                                                              tmp_path) -> None:
    run("smm", 6, mini_cache, tmp_path, theta_init, log_samples=True)
    with open(tmp_path / "train_samples.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 6 * 4
    previous: dict[str, str] = {}
    for row in rows:
        # Within a segment consecutive keyframes are continuous, so r_t = 1 iff not a new
        # segment; the first cycle of a segment never sees the previous segment's memory.
        assert row["history_valid"] == ("0" if row["reset"] == "1" else "1"), row
        if row["reset"] == "0":
            index = mini_cache.indices_of_tokens([row["sample_token"], previous[row["row"]]])
            assert index[0] == index[1] + 1
        previous[row["row"]] = row["sample_token"]


def test_killed_run_resumes_bit_for_bit(mini_cache, theta_init, tmp_path, monkeypatch) -> None:
    straight = run("msts", 6, mini_cache, tmp_path / "straight", theta_init,
                   "train.checkpoint_every=3")

    calls = {"n": 0}
    original = mini_cache.batch

    def dies_at_fifth_step(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt("killed")
        return original(*args, **kwargs)

    monkeypatch.setattr(mini_cache, "batch", dies_at_fifth_step)
    with pytest.raises(KeyboardInterrupt):
        run("msts", 6, mini_cache, tmp_path / "resumed", theta_init, "train.checkpoint_every=3")
    monkeypatch.setattr(mini_cache, "batch", original)
    assert load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")["step"] == 3
    assert len(read_log(tmp_path / "resumed" / "train_log.csv")["step"]) == 4  # 4 was logged

    resumed = run("msts", 6, mini_cache, tmp_path / "resumed", theta_init,
                  "train.checkpoint_every=3")
    assert resumed.resumed_from == 3 and resumed.step == 6
    a, b = weights(straight.checkpoint), weights(resumed.checkpoint)
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    log_a, log_b = read_log(straight.log), read_log(resumed.log)
    assert list(log_b["step"]) == list(range(1, 7))
    assert (log_a["loss"] == log_b["loss"]).all()


def test_resume_refuses_another_config_and_overwrites_nothing(mini_cache, theta_init,
                                                               tmp_path) -> None:
    run("smm", 2, mini_cache, tmp_path, theta_init)
    path = tmp_path / "checkpoint.pt"
    before = file_sha256(path)
    with pytest.raises(ValueError, match=r"another config.*optim\.lr"):
        run("smm", 2, mini_cache, tmp_path, theta_init, "optim.lr=0.5")
    with pytest.raises(ValueError, match="'smm' run"):
        run("msts", 2, mini_cache, tmp_path, theta_init)
    assert file_sha256(path) == before


def test_an_msts_checkpoint_without_its_scaffold_is_named(mini_cache, theta_init,
                                                          tmp_path) -> None:
    run("msts", 1, mini_cache, tmp_path, theta_init)
    path = tmp_path / "checkpoint.pt"
    checkpoint = load_checkpoint(path)
    checkpoint["scaffold"] = None
    save_checkpoint(path, checkpoint)
    with pytest.raises(CheckpointError, match=rf"cannot resume from {re.escape(str(path))}: an "
                                              r"msts run's checkpoint without 'scaffold'"):
        run("msts", 1, mini_cache, tmp_path, theta_init)


def test_corrupt_checkpoint_is_a_clear_error_and_stays(mini_cache, theta_init, tmp_path) -> None:
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        run("smm", 2, mini_cache, tmp_path, theta_init)
    assert path.read_bytes() == b"not a checkpoint"


def test_non_finite_loss_stops_with_step_and_tokens(mini_cache, theta_init, tmp_path) -> None:
    poisoned = load_checkpoint(theta_init)
    weight = next(name for name in poisoned["planner"] if name.startswith("plan_head")
                  and name.endswith("weight"))
    poisoned["planner"][weight] = torch.full_like(poisoned["planner"][weight], float("nan"))
    save_checkpoint(tmp_path / "poisoned.pt", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"step 1 .*sample tokens \['[0-9a-f]{32}'"):
        run("smm", 3, mini_cache, tmp_path / "out", tmp_path / "poisoned.pt")
    assert not (tmp_path / "out" / "checkpoint.pt").exists()


def test_stages_need_their_memory_and_an_init(mini_cache, tmp_path) -> None:
    with pytest.raises(ValueError, match="contradicts"):
        config_for_stage(MINI_CPU, "smm", ["model.memory=momentum"])
    with pytest.raises(ValueError, match="--init"):
        run("msts", 1, mini_cache, tmp_path)
    assert tiny("smm", 1, "model.history_frames=2").model.history_frames == 2
    assert tiny("base", 1).model.memory.value == "none"


def test_momentum_and_history_variants_train_from_the_base(mini_cache, theta_init,
                                                            tmp_path) -> None:
    base = theta_init.parent.parent / "base" / "checkpoint.pt"
    momentum = run("momentum", 2, mini_cache, tmp_path / "momentum", base)
    history = run("smm", 2, mini_cache, tmp_path / "h2", base, "model.history_frames=2")
    for result in (momentum, history):
        assert result.last_loss is not None and torch.isfinite(torch.tensor(result.last_loss))
    assert load_checkpoint(momentum.checkpoint)["config"]["model"]["memory"] == "momentum"


def test_retired_msts_endpoint_matches_smm_endpoint_and_merges(mini_cache, theta_init,
                                                               tmp_path) -> None:
    t0 = load_checkpoint(run("smm", 3, mini_cache, tmp_path / "t0", theta_init).checkpoint)
    t1 = load_checkpoint(run("msts", 3, mini_cache, tmp_path / "t1", theta_init).checkpoint)
    assert t1["scaffold"] and not any(k.startswith("scaffold") for k in t1["planner"])
    t1_off = retire(t1)
    assert "scaffold" not in t1_off or not t1_off["scaffold"]
    assert list(t1_off["planner"]) == list(t0["planner"])
    for name, tensor in t0["planner"].items():
        assert t1_off["planner"][name].shape == tensor.shape
        assert t1_off["planner"][name].dtype == tensor.dtype
        assert torch.equal(t1_off["planner"][name], t1["planner"][name])
    Planner.from_state_dict(from_dict(ModelConfig, t1_off["config"]["model"]), t1_off["planner"])

    midpoint, report = merge_state_dicts(t0["planner"], t1_off["planner"], 0.5)
    for name, tensor in t0["planner"].items():
        expected = (tensor.double() + t1_off["planner"][name].double()) / 2  # exact in fp64
        assert torch.equal(midpoint[name], expected.to(tensor.dtype)), name
    assert report.distance_merged_to_a == pytest.approx(report.distance_merged_to_b, rel=1e-4)
    for alpha, endpoint in ((0.0, t0), (1.0, t1_off)):
        merged, _ = merge_state_dicts(t0["planner"], t1_off["planner"], alpha)
        assert all(torch.equal(merged[k], endpoint["planner"][k]) for k in merged)

    base = load_checkpoint(theta_init.parent.parent / "base" / "checkpoint.pt")
    with pytest.raises(StateDictMismatchError, match="memory"):
        merge_state_dicts(base["planner"], t1_off["planner"])
