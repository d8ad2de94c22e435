"""The planner, its memory lifecycle and the sequential runner, on the bundled real data."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

from stabledrive.config import MemoryKind, ModelConfig, NormStyle, replace
from stabledrive.data.cache import PlanningCache
from stabledrive.models.anchors import training_anchors
from stabledrive.models.memory import history_validity
from stabledrive.models.planner import OracleCyclePlanner, Planner
from stabledrive.models.runner import RunResult, run_sequential, scene_streams
from stabledrive.types import MemoryState, PlanOutput

NONE, SMM, MOMENTUM = MemoryKind.NONE, MemoryKind.SMM, MemoryKind.MOMENTUM
MEMORY_OUTPUT_FIELDS = ("history_weights",)  # differ by design between memory variants


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threads only add scheduling noise on a shared CPU
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def anchors(mini_cache: PlanningCache) -> torch.Tensor:
    return training_anchors(mini_cache, mini_cache.split_indices("mini_train"), 6, seed=0)


@pytest.fixture(scope="module")
def scene_a(mini_cache: PlanningCache) -> np.ndarray:
    return mini_cache.scene_indices(["scene-0103"])


@pytest.fixture(scope="module")
def scene_b(mini_cache: PlanningCache) -> np.ndarray:
    return mini_cache.scene_indices(["scene-0916"])


def _config(memory: MemoryKind, history_frames: int = 1) -> ModelConfig:
    return ModelConfig(d_model=32, num_heads=4, num_blocks=2, ffn_ratio=2, max_agents=16,
                       max_polylines=8, memory=memory, history_frames=history_frames)


def _planner(anchors: torch.Tensor, memory: MemoryKind, history_frames: int = 1,
             seed: int = 0) -> Planner:
    torch.manual_seed(seed)
    return Planner(_config(memory, history_frames), anchors).eval()


def _run(planner: Planner, *args: Any, **kwargs: Any) -> RunResult:
    """``run_sequential`` of the oracle planner, behind the planning-cycle protocol."""
    return run_sequential(OracleCyclePlanner(planner), *args, **kwargs)


def _shared_weights(source: Planner, target: Planner) -> None:
    """Copy every tensor of ``source`` that ``target`` has (all but the memory module)."""
    result = target.load_state_dict(source.state_dict(), strict=False)
    assert not result.missing_keys
    assert all(k.startswith("memory.") for k in result.unexpected_keys)


def _batch(cache: PlanningCache, indices, cfg: ModelConfig, reset=None):
    return cache.batch(np.asarray(indices), cfg.max_agents, cfg.max_polylines, reset=reset)


def _run_cycles(planner: Planner, cache: PlanningCache, cycles: list[np.ndarray],
                memory: MemoryState | None = None) -> tuple[list[PlanOutput], MemoryState]:
    """Feed cycles (each a (B,) index array) one by one, carrying the memory."""
    outputs = []
    memory = planner.initial_memory(len(cycles[0])) if memory is None else memory
    with torch.no_grad():
        for indices in cycles:
            batch, targets = _batch(cache, indices, planner.cfg)
            output, memory = planner(batch, memory, targets.command)
            outputs.append(output)
    return outputs, memory


def _assert_outputs_equal(a: PlanOutput, b: PlanOutput, skip: tuple[str, ...] = ()) -> None:
    for f in dataclasses.fields(PlanOutput):
        if f.name not in skip:
            assert torch.equal(getattr(a, f.name), getattr(b, f.name)), f.name


def _two_scene_cycles(scene_a: np.ndarray, scene_b: np.ndarray, k: int) -> list[np.ndarray]:
    return [np.array([scene_a[i], scene_b[i]]) for i in range(k)]


# -- memory identity ---------------------------------------------------------------------------


@pytest.mark.parametrize("memory,frames", [(SMM, 1), (SMM, 4), (MOMENTUM, 1), (MOMENTUM, 2)])
def test_no_history_is_bit_identical_to_the_no_memory_planner(mini_cache, anchors, scene_a,
                                                              scene_b, memory, frames) -> None:
    with_memory = _planner(anchors, memory, frames)
    base = _planner(anchors, NONE, seed=1)
    _shared_weights(with_memory, base)
    cycles = [np.concatenate([scene_a[:2], scene_b[:2]])]
    (out_memory,), new_memory = _run_cycles(with_memory, mini_cache, cycles)
    (out_base,), new_base = _run_cycles(base, mini_cache, cycles)
    assert not out_memory.history_valid.any() and not out_memory.history_weights.any()
    _assert_outputs_equal(out_memory, out_base, skip=MEMORY_OUTPUT_FIELDS)  # Hm differs
    assert torch.equal(new_memory.queries[:, -1], new_base.queries[:, -1])
    assert torch.equal(new_memory.logits[:, -1], new_base.logits[:, -1])


@pytest.mark.parametrize("memory", [SMM, MOMENTUM])
def test_rows_without_history_are_bit_identical_in_a_mixed_batch(mini_cache, anchors, scene_a,
                                                                 memory) -> None:
    planner = _planner(anchors, memory)
    base = _planner(anchors, NONE)
    _shared_weights(planner, base)
    if memory == MOMENTUM:  # leave the zero-initialised output projection: memory must act
        torch.nn.init.normal_(planner.memory.attention.out.weight)
    _, memory_state = _run_cycles(planner, mini_cache, [scene_a[:4]])
    batch, targets = _batch(mini_cache, scene_a[1:5], planner.cfg,
                            reset=[False, False, True, True])
    with torch.no_grad():
        out, _ = planner(batch, memory_state, targets.command)
        out_base, _ = base(batch, base.initial_memory(4), targets.command)
    assert out.history_valid.tolist() == [True, True, False, False]
    for name in ("queries", "increments", "logits", "selected"):
        ours, theirs = getattr(out, name), getattr(out_base, name)
        assert torch.equal(ours[2:], theirs[2:]), name
        assert not torch.equal(ours[:2], theirs[:2]), name  # the memory does act on valid rows


def test_smm_at_initialisation_stays_within_1e3_of_the_base(mini_cache, anchors,
                                                           scene_a) -> None:
    planner = _planner(anchors, SMM)
    assert planner.memory.alpha.item() == pytest.approx(1e-3)
    base = _planner(anchors, NONE)
    _shared_weights(planner, base)
    cycles = [scene_a[i:i + 4] for i in range(3)]
    outs, _ = _run_cycles(planner, mini_cache, cycles)
    outs_base, _ = _run_cycles(base, mini_cache, cycles)
    assert outs[-1].history_valid.all()
    for name in ("queries", "increments", "positions"):
        ours, theirs = getattr(outs[-1], name), getattr(outs_base[-1], name)
        assert not torch.equal(ours, theirs)
        assert ((ours - theirs).norm() / theirs.norm()).item() <= 1e-3, name
    # Logits sit near zero at initialisation, so compare them on an absolute scale.
    assert (outs[-1].logits - outs_base[-1].logits).abs().max().item() <= 1e-2


def test_momentum_at_initialisation_equals_the_base(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, MOMENTUM)
    base = _planner(anchors, NONE)
    _shared_weights(planner, base)
    cycles = [scene_a[i:i + 4] for i in range(3)]
    outs, _ = _run_cycles(planner, mini_cache, cycles)
    outs_base, _ = _run_cycles(base, mini_cache, cycles)
    assert outs[-1].history_valid.all() and outs[-1].history_weights.gt(0).all()
    _assert_outputs_equal(outs[-1], outs_base[-1], skip=MEMORY_OUTPUT_FIELDS)


# -- the cache lifecycle -----------------------------------------------------------------------


def test_history_validity_rules(mini_cache, anchors, scene_a, scene_b) -> None:
    planner = _planner(anchors, SMM)
    _, memory = _run_cycles(planner, mini_cache, [scene_a[:1]])
    batch, _ = _batch(mini_cache, scene_a[1:2], planner.cfg)
    then = memory.timestamps_us

    def valid(**changes) -> bool:
        return bool(history_validity(memory, dataclasses.replace(batch, **changes))[0])

    assert valid()
    assert valid(timestamps_us=then + 1_000_000)  # dt = 1.0 s is still continuous
    assert not valid(timestamps_us=then + 1_000_001)  # time gap
    assert not valid(timestamps_us=then)  # dt = 0
    assert not valid(timestamps_us=then - 500_000)  # out of order
    assert not valid(scene_ids=batch.scene_ids + 1)  # scene change
    assert not valid(reset=torch.tensor([True]))
    empty = planner.initial_memory(1)
    assert not bool(history_validity(empty, batch)[0])
    with pytest.raises(ValueError, match="rows"):
        history_validity(planner.initial_memory(2), batch)


def test_memory_written_detached_with_the_batch_identity(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, SMM, history_frames=2).train()
    batch, targets = _batch(mini_cache, scene_a[:3], planner.cfg)
    output, memory = planner(batch, planner.initial_memory(3), targets.command)
    assert output.queries.requires_grad and not memory.queries.requires_grad
    assert torch.equal(memory.queries[:, -1], output.queries.detach())
    assert torch.equal(memory.logits[:, -1], output.logits.detach())
    assert memory.valid.tolist() == [[False, True]] * 3
    assert torch.equal(memory.scene_ids, batch.scene_ids)
    assert torch.equal(memory.timestamps_us, batch.timestamps_us)
    assert torch.equal(memory.lidar2global, batch.lidar2global)
    memory.validate()


def test_reset_clears_the_whole_row_before_the_update(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, SMM, history_frames=4)
    _, memory = _run_cycles(planner, mini_cache, [scene_a[i:i + 2] for i in range(3)])
    assert memory.valid.tolist() == [[False, True, True, True]] * 2
    batch, targets = _batch(mini_cache, scene_a[3:5], planner.cfg, reset=[True, False])
    with torch.no_grad():
        output, new_memory = planner(batch, memory, targets.command)
    assert output.history_valid.tolist() == [False, True]
    assert new_memory.valid.tolist() == [[False, False, False, True], [True, True, True, True]]
    assert not output.previous_queries[0].any() and output.previous_queries[1].any()
    assert not output.history_weights[0].any()
    assert (new_memory.queries[0, :3] == 0).all()


def test_ground_truth_never_enters_memory_or_outputs(mini_cache, anchors, scene_a) -> None:
    arrays = dict(mini_cache.arrays)
    rng = np.random.default_rng(0)
    for name in ("ego_future_xy", "ego_future_increments", "agent_future_xy", "fut_boxes"):
        arrays[name] = arrays[name] + rng.normal(0, 5.0, arrays[name].shape)
    for name in ("ego_future_mask", "agent_future_mask"):
        arrays[name] = ~arrays[name]
    perturbed = PlanningCache(mini_cache.root, mini_cache.manifest, arrays)
    planner = _planner(anchors, SMM, history_frames=2)
    torch.nn.init.constant_(planner.memory.alpha, 0.5)  # make the memory matter
    cycles = [scene_a[i:i + 3] for i in range(4)]
    outs, memory = _run_cycles(planner, mini_cache, cycles)
    outs_perturbed, memory_perturbed = _run_cycles(planner, perturbed, cycles)
    _, targets = _batch(mini_cache, cycles[0], planner.cfg)
    _, targets_perturbed = _batch(perturbed, cycles[0], planner.cfg)
    assert not torch.equal(targets.ego_future_xy, targets_perturbed.ego_future_xy)
    for ours, theirs in zip(outs, outs_perturbed):
        _assert_outputs_equal(ours, theirs)
    for f in dataclasses.fields(MemoryState):
        assert torch.equal(getattr(memory, f.name), getattr(memory_perturbed, f.name)), f.name
    run = _run(planner, mini_cache, scene_a[:6], batch_rows=2, progress=False)
    run_perturbed = _run(planner, perturbed, scene_a[:6], batch_rows=2, progress=False)
    for f in dataclasses.fields(run):
        np.testing.assert_array_equal(getattr(run, f.name), getattr(run_perturbed, f.name))


@pytest.mark.parametrize("memory", [SMM, MOMENTUM])
def test_command_changes_only_the_selection(mini_cache, anchors, scene_a, memory) -> None:
    planner = _planner(anchors, memory)
    _, state = _run_cycles(planner, mini_cache, [scene_a[:3]])
    batch, _ = _batch(mini_cache, scene_a[1:4], planner.cfg)
    right = torch.tensor([[1.0, 0.0, 0.0]] * 3)
    left = torch.tensor([[0.0, 1.0, 0.0]] * 3)
    with torch.no_grad():
        out_right, memory_right = planner(batch, state, right)
        out_left, memory_left = planner(batch, state, left)
    _assert_outputs_equal(out_right, out_left, skip=("selected", "selected_mode"))
    assert not torch.equal(out_right.selected, out_left.selected)
    for f in dataclasses.fields(MemoryState):
        assert torch.equal(getattr(memory_right, f.name), getattr(memory_left, f.name))


# -- n-frame history ---------------------------------------------------------------------------


@pytest.mark.parametrize("frames", [2, 4])
def test_n_frame_history_grows_with_the_scene(mini_cache, anchors, scene_a, frames) -> None:
    planner = _planner(anchors, SMM, history_frames=frames)
    run = _run(planner, mini_cache, scene_a[:7], batch_rows=1, progress=False)
    cycles_read = (run.history_weights.reshape(7, frames, -1) > 0).all(-1).sum(-1)
    assert cycles_read.tolist() == [min(j, frames) for j in range(7)]
    assert run.history_valid.tolist() == [False] + [True] * 6
    assert run.history_weights.shape == (7, frames, 3, 6)


def test_smm_rows_read_exactly_their_own_valid_cycles(mini_cache, anchors, scene_a) -> None:
    """In one batch, a row with v valid cycles gets q + alpha LN(Mamba([h..., q])[-1]) on its
    own (v + 1)-token sequence: no padding token enters the scan."""
    planner = _planner(anchors, SMM, history_frames=4)
    smm = planner.memory
    torch.nn.init.constant_(smm.alpha, 0.5)
    _, state = _run_cycles(planner, mini_cache, [scene_a[i:i + 3] for i in range(4)])
    lengths = [1, 2, 4]
    valid = torch.tensor([[j >= 4 - v for j in range(4)] for v in lengths])
    state = dataclasses.replace(state, valid=valid)
    queries = torch.randn(3, 3, 6, 32)
    with torch.no_grad():
        readout = smm(queries, state, torch.ones(3, dtype=torch.bool))
        for row, v in enumerate(lengths):
            weights = torch.sigmoid(state.logits[row, 4 - v:])  # (v, C, K)
            history = weights[..., None] * state.queries[row, 4 - v:]  # (v, C, K, D)
            tokens = torch.cat([history, queries[row, None]], 0)  # (v + 1, C, K, D)
            tokens = tokens.permute(1, 2, 0, 3).reshape(18, v + 1, 32)
            expected = queries[row] + smm.alpha * smm.norm(smm.mamba(tokens)[:, -1].view(3, 6, 32))
            torch.testing.assert_close(readout.queries[row], expected, rtol=1e-6, atol=1e-6)
            assert readout.history_weights[row, :4 - v].eq(0).all()
            assert readout.history_weights[row, 4 - v:].gt(0).all()


@pytest.mark.parametrize("frames", [1, 2])
def test_smm_steady_state_equals_the_full_mamba_sequence(mini_cache, anchors, scene_a,
                                                         frames) -> None:
    """Every row reading all its cycles (SMM's fast path, last-token Mamba output) gives
    q + alpha LN(Mamba([h..., q])[-1]) of the whole-sequence forward, up to float rounding."""
    planner = _planner(anchors, SMM, history_frames=frames)
    smm = planner.memory
    torch.nn.init.constant_(smm.alpha, 0.5)
    _, state = _run_cycles(planner, mini_cache, [scene_a[i:i + 3] for i in range(frames)])
    assert state.valid.all()
    queries = torch.randn(3, 3, 6, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        readout = smm(queries, state, torch.ones(3, dtype=torch.bool))
        history = torch.sigmoid(state.logits)[..., None] * state.queries  # (B, Hm, C, K, D)
        tokens = torch.cat([history, queries[:, None]], 1)  # (B, Hm + 1, C, K, D)
        tokens = tokens.permute(0, 2, 3, 1, 4).reshape(3 * 18, frames + 1, 32)
        last = smm.mamba(tokens)[:, -1].view(3, 3, 6, 32)
        expected = queries + smm.alpha * smm.norm(last)
    torch.testing.assert_close(readout.queries, expected, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(readout.queries, queries, atol=1e-2)
    torch.testing.assert_close(readout.history_weights, torch.sigmoid(state.logits), rtol=0,
                               atol=0)


@pytest.mark.parametrize("memory", [SMM, MOMENTUM])
def test_shortened_history_equals_the_shorter_planner(mini_cache, anchors, scene_a,
                                                      memory) -> None:
    """A 4-frame planner with v valid cycles computes what a v-frame planner computes (up to
    float rounding: kernels see tensors of other sizes)."""
    long = _planner(anchors, memory, history_frames=4)
    if memory == MOMENTUM:
        torch.nn.init.normal_(long.memory.attention.out.weight)
    else:
        torch.nn.init.constant_(long.memory.alpha, 0.5)
    for frames in (1, 2):
        short = _planner(anchors, memory, history_frames=frames)
        short.load_state_dict(long.state_dict(), strict=True)
        cycles = [scene_a[i:i + 3] for i in range(frames + 1)]
        _, state = _run_cycles(short, mini_cache, cycles[:-1])
        assert state.valid.all()
        pad = 4 - frames
        padded = dataclasses.replace(
            state,
            queries=torch.cat([torch.zeros_like(state.queries[:, :1]).repeat(1, pad, 1, 1, 1),
                               state.queries], 1),
            logits=torch.cat([torch.zeros_like(state.logits[:, :1]).repeat(1, pad, 1, 1),
                              state.logits], 1),
            valid=torch.cat([torch.zeros_like(state.valid[:, :1]).repeat(1, pad),
                             state.valid], 1))
        (out_short,), _ = _run_cycles(short, mini_cache, cycles[-1:], state)
        (out_long,), _ = _run_cycles(long, mini_cache, cycles[-1:], padded)
        (out_none,), _ = _run_cycles(long, mini_cache, cycles[-1:])
        assert out_long.history_valid.all()
        assert not torch.allclose(out_long.queries, out_none.queries, atol=1e-3)
        for f in dataclasses.fields(PlanOutput):
            if f.name not in MEMORY_OUTPUT_FIELDS:
                torch.testing.assert_close(getattr(out_long, f.name), getattr(out_short, f.name),
                                           rtol=1e-5, atol=1e-5, msg=f.name)
        torch.testing.assert_close(out_long.history_weights[:, pad:], out_short.history_weights)
        assert not out_long.history_weights[:, :pad].any()


# -- the runner --------------------------------------------------------------------------------


@pytest.mark.parametrize("memory,frames", [(SMM, 1), (SMM, 2), (MOMENTUM, 1)])
def test_runner_equals_feeding_cycles_by_hand(mini_cache, anchors, scene_a, scene_b, memory,
                                              frames) -> None:
    planner = _planner(anchors, memory, frames)
    if memory == SMM:  # make the memory matter
        torch.nn.init.constant_(planner.memory.alpha, 0.5)
    else:
        torch.nn.init.normal_(planner.memory.attention.out.weight)
    k = 5
    indices = np.concatenate([scene_a[:k], scene_b[:k]])
    run = _run(planner, mini_cache, indices, batch_rows=2, progress=False)
    outs, _ = _run_cycles(planner, mini_cache, _two_scene_cycles(scene_a, scene_b, k))
    by_hand = torch.stack([o.selected for o in outs], 1)  # (2 scenes, k, T, 2)
    np.testing.assert_array_equal(run.plans, by_hand.reshape(2 * k, 12, 2).double().numpy())
    positions = torch.stack([o.positions for o in outs], 1).reshape(2 * k, 3, 6, 12, 2)
    np.testing.assert_array_equal(run.positions, positions.numpy())
    assert run.history_valid.tolist() == ([False] + [True] * (k - 1)) * 2
    assert run.plans.dtype == np.float64
    np.testing.assert_array_equal(run.sample_tokens, mini_cache.arrays["sample_token"][indices])
    # One row at a time: each scene by hand from an empty memory (other batch size: allclose).
    single = _run(planner, mini_cache, indices, batch_rows=1, progress=False)
    np.testing.assert_allclose(single.plans, run.plans, atol=1e-5)
    assert single.history_valid.tolist() == run.history_valid.tolist()


def test_runner_resets_at_scene_changes_and_time_gaps(mini_cache, anchors, scene_a,
                                                      scene_b) -> None:
    planner = _planner(anchors, SMM)
    torch.nn.init.constant_(planner.memory.alpha, 0.5)
    gap = scene_a[[0, 1, 2, 5, 6]]  # 2 -> 5 is a 1.5 s gap
    backwards = scene_a[[8, 7]]  # out of order
    indices = np.concatenate([gap, scene_b[:3], backwards])
    run = _run(planner, mini_cache, indices, batch_rows=1, progress=False)
    assert run.history_valid.tolist() == [False, True, True, False, True,
                                          False, True, True, False, False]
    alone = _run(planner, mini_cache, scene_b[:3], batch_rows=1, progress=False)
    np.testing.assert_array_equal(run.plans[5:8], alone.plans)
    assert [len(s) for s in scene_streams(mini_cache.arrays["scene_id"][indices])] == [5, 3, 2]


def test_runner_with_a_scaffold_reselects_on_refined_plans(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, SMM)
    indices = scene_a[:4]
    plain = _run(planner, mini_cache, indices, batch_rows=2, progress=False)
    same = _run(planner, mini_cache, indices, batch_rows=2, progress=False,
                          scaffold_refine=lambda output, batch: output.increments)
    for f in dataclasses.fields(plain):
        np.testing.assert_array_equal(getattr(plain, f.name), getattr(same, f.name))
    stopped = _run(planner, mini_cache, indices, batch_rows=2, progress=False,
                             scaffold_refine=lambda output, batch: 0 * output.increments)
    assert not stopped.plans.any() and not stopped.positions.any()
    np.testing.assert_array_equal(stopped.logits, plain.logits)
    assert planner.training is False


def test_runner_restores_train_mode_and_rejects_bad_indices(mini_cache, anchors,
                                                            scene_a) -> None:
    planner = _planner(anchors, NONE).train()
    _run(planner, mini_cache, scene_a[:2], progress=False)
    assert planner.training
    with pytest.raises(ValueError, match="indices"):
        _run(planner, mini_cache, [mini_cache.num_samples], progress=False)
    with pytest.raises(ValueError, match="batch_rows"):
        _run(planner, mini_cache, scene_a[:2], batch_rows=0, progress=False)


# -- robustness and the state dict -------------------------------------------------------------


@pytest.mark.parametrize("memory", [NONE, SMM, MOMENTUM])
def test_no_nan_without_map_or_agents_forward_and_backward(mini_cache, anchors, scene_a,
                                                           memory) -> None:
    planner = _planner(anchors, memory).train()
    _, state = _run_cycles(planner, mini_cache, [scene_a[:2]])
    batch, targets = _batch(mini_cache, scene_a[1:3], planner.cfg)
    empty = dataclasses.replace(
        batch, map_mask=torch.zeros_like(batch.map_mask),
        map_points=torch.zeros_like(batch.map_points),
        agent_mask=torch.zeros_like(batch.agent_mask), agent_xy=torch.zeros_like(batch.agent_xy),
        agent_size=torch.zeros_like(batch.agent_size))
    empty.validate()
    output, new_state = planner(empty, state, targets.command)
    output.validate()
    new_state.validate()
    assert output.history_valid.all()  # r_t follows the one reset rule for every variant
    loss = output.positions.square().mean() + output.logits.mean() \
        + output.agent_increments.square().mean() + output.agent_logits.mean()
    loss.backward()
    for name, parameter in planner.named_parameters():
        assert parameter.grad is None or bool(torch.isfinite(parameter.grad).all()), name


def test_smm_keeps_every_parameter_in_the_graph_without_history(mini_cache, anchors,
                                                                scene_a) -> None:
    planner = _planner(anchors, SMM).train()
    batch, targets = _batch(mini_cache, scene_a[:2], planner.cfg)
    output, _ = planner(batch, planner.initial_memory(2), targets.command)
    (output.positions.sum() + output.logits.sum()).backward()
    for name, parameter in planner.memory.named_parameters():
        assert parameter.grad is not None and not parameter.grad.any(), name


def test_state_dict_holds_anchors_and_round_trips(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, SMM)
    state = planner.state_dict()
    assert torch.equal(state["anchors"], anchors)
    assert not any("scaffold" in key for key in state)
    rebuilt = Planner.from_state_dict(planner.cfg, state).eval()
    cycles = [scene_a[:2], scene_a[1:3]]
    for ours, theirs in zip(_run_cycles(planner, mini_cache, cycles)[0],
                            _run_cycles(rebuilt, mini_cache, cycles)[0]):
        _assert_outputs_equal(ours, theirs)
    base_keys = set(_planner(anchors, NONE).state_dict())
    for memory in (SMM, MOMENTUM):
        keys = set(_planner(anchors, memory).state_dict())
        assert base_keys < keys and all(k.startswith("memory.") for k in keys - base_keys)


def test_bad_inputs_are_clear_errors(mini_cache, anchors, scene_a) -> None:
    with pytest.raises(ValueError, match="anchors"):
        Planner(_config(SMM), anchors[:, :4])
    planner = _planner(anchors, SMM, history_frames=2)
    batch, targets = _batch(mini_cache, scene_a[:2], planner.cfg)
    wrong = MemoryState.initial(2, 1, 3, 6, 32)
    with pytest.raises(ValueError, match="MemoryState.queries"):
        planner(batch, wrong, targets.command)
    with pytest.raises(ValueError, match="one-hot"):
        planner(batch, planner.initial_memory(2), targets.command * 0.5)
    bad = dataclasses.replace(batch, agent_category=batch.agent_category + 100)
    with pytest.raises(ValueError, match="agent_category"):
        planner(bad, planner.initial_memory(2), targets.command)


def test_post_norm_planner_runs(mini_cache, anchors, scene_a) -> None:
    torch.manual_seed(0)
    planner = Planner(replace(_config(SMM), norm=NormStyle.POST), anchors).eval()
    outs, memory = _run_cycles(planner, mini_cache, [scene_a[:2], scene_a[1:3]])
    outs[-1].validate()
    memory.validate()
    assert outs[-1].history_valid.all()


def test_velocity_prior_starts_from_constant_velocity(mini_cache, anchors):
    """With the velocity prior and a zero residual, every slot is the constant-velocity plan."""
    from stabledrive.config import PlanPrior
    from stabledrive.evaluation.evaluate import reference_plans

    cfg = replace(_config(MemoryKind.NONE), plan_prior=PlanPrior.VELOCITY)
    planner = Planner(cfg, anchors).eval()
    last = planner.plan_head.regression[-1]  # the MLP's output layer
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    idx = mini_cache.split_indices("mini_val")[:6]  # includes a scene's first frame
    batch, targets = _batch(mini_cache, idx, cfg)
    with torch.no_grad():
        output, _ = planner(batch, planner.initial_memory(len(idx)), targets.command)
    expected = torch.as_tensor(reference_plans(mini_cache, idx, "constant-velocity"),
                               dtype=torch.float32)
    torch.testing.assert_close(output.positions, expected[:, None, None].expand_as(
        output.positions), atol=1e-5, rtol=0)


def test_memory_holds_the_enhanced_query_not_the_raw_one(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, SMM)
    with torch.no_grad():
        planner.memory.alpha.fill_(0.5)  # a large residual: q~ and q differ clearly
    first, second = scene_a[:2], scene_a[1:3]
    batch, targets = _batch(mini_cache, first, planner.cfg)
    with torch.no_grad():
        _, memory = planner(batch, planner.initial_memory(2), targets.command)
        batch, targets = _batch(mini_cache, second, planner.cfg)
        output, memory = planner(batch, memory, targets.command)
        # The same cycle without history: q~ = q exactly, i.e. the raw query.
        raw, _ = planner(batch, planner.initial_memory(2), targets.command)
    assert output.history_valid.all()
    assert (output.queries - raw.queries).abs().max() > 0.1
    assert torch.equal(memory.queries[:, -1], output.queries)


def test_rescoring_uses_detection_confidence(mini_cache, anchors, scene_a) -> None:
    planner = _planner(anchors, NONE)
    batch, targets = _batch(mini_cache, scene_a[:6], planner.cfg)
    with torch.no_grad():
        output, _ = planner(batch, planner.initial_memory(6), targets.command)
        # The nearest real agent's top-1 forecast becomes every plan of the branch but mode 0,
        # which is 500 m to the side: oracle perception must block the others.
        top = output.agent_logits.argmax(-1)  # (B, A)
        nearest = torch.where(batch.agent_mask, batch.agent_xy.norm(dim=-1),
                              torch.full_like(batch.agent_xy[..., 0], 1e9)).argmin(-1)  # (B,)
        rows = torch.arange(6)
        forecast = batch.agent_xy[rows, nearest][:, None] + output.agent_increments[
            rows, nearest, top[rows, nearest]].cumsum(-2)  # (B, T, 2)
        positions = forecast[:, None, None].expand_as(output.positions).clone()
        positions[:, :, 0] = torch.tensor([500.0, 0.0])
        logits = output.logits.clone()
        logits[:, :, 0] = -10.0  # mode 0 would never win on its score
        oracle, oracle_mode = planner.select(positions, logits, targets.command, batch,
                                             output.agent_increments, output.agent_logits)
        _, mode = planner.select(
            positions, logits, targets.command, batch, output.agent_increments,
            output.agent_logits, detection_confidence=torch.full(batch.agent_mask.shape, 0.4))
        # Through forward: the confidence reaches the selection; none confident = argmax.
        seen = []
        select = planner.select
        planner.select = lambda *args: seen.append(args[-1]) or select(*args)  # type: ignore
        confidence = torch.zeros(batch.agent_mask.shape)
        blind, _ = planner(batch, planner.initial_memory(6), targets.command,
                           detection_confidence=confidence)
        del planner.select
    assert len(seen) == 1 and seen[0] is confidence
    branch = targets.command.argmax(-1)
    assert torch.equal(blind.selected_mode, output.logits[rows, branch].argmax(-1))
    assert oracle_mode.tolist() == [0] * 6 and (oracle[..., 0] == 500.0).all()
    assert (mode != 0).all()  # nothing reaches the 0.5 detection threshold: plain argmax


def test_runner_reselection_on_refined_plans_changes_the_mode(mini_cache, anchors,
                                                             scene_a) -> None:
    """A refinement that drives every mode but mode 0 into the nearest agent's forecast: the
    re-selection on the refined plans must pick mode 0."""
    planner = _planner(anchors, SMM)
    indices = scene_a[:6]

    def refine(output: PlanOutput, batch) -> torch.Tensor:
        top = output.agent_logits.argmax(-1)  # (B, A)
        nearest = torch.where(batch.agent_mask, batch.agent_xy.norm(dim=-1),
                              torch.full_like(batch.agent_xy[..., 0], 1e9)).argmin(-1)
        rows = torch.arange(batch.batch_size)
        forecast = batch.agent_xy[rows, nearest][:, None] + output.agent_increments[
            rows, nearest, top[rows, nearest]].cumsum(-2)  # (B, T, 2)
        positions = forecast[:, None, None].expand_as(output.positions).clone()
        positions[:, :, 0] = torch.tensor([500.0, 0.0])
        return torch.diff(positions, dim=-2, prepend=torch.zeros_like(positions[..., :1, :]))

    plain = _run(planner, mini_cache, indices, batch_rows=2, progress=False)
    refined = _run(planner, mini_cache, indices, batch_rows=2, progress=False,
                             scaffold_refine=refine)
    assert (plain.selected_mode != 0).any()
    assert (refined.selected_mode == 0).all()
    np.testing.assert_allclose(refined.plans[:, -1], np.tile([500.0, 0.0], (6, 1)), atol=1e-3)
