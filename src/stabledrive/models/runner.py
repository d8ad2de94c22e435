"""A thin online runner: play scenes cycle by cycle, the memory carried per batch row.

``run_sequential`` splits the given time-ordered sample indices into *streams* (maximal runs of
consecutive entries from one scene) and plays them on ``batch_rows`` rows at once: each row
plays one stream from its first cycle to its last, then takes the next waiting stream with its
memory reset. Within a stream the planner's own reset rule (``history_validity``) still applies,
so a time gap or out-of-order timestamps reset the row as they would online. The command of each
sample (ground-truth derived, evaluator-side) only picks the branch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.config import ModelConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.models.planner import Planner
from stabledrive.progress import progress_bar, progress_enabled
from stabledrive.types import MemoryState, PlanOutput, SceneBatch

#: (output, batch) -> refined increments (B, C, K, T, 2) [m]; e.g. the MSTS scaffold (T1-on).
ScaffoldRefine = Callable[[PlanOutput, SceneBatch], Tensor]


@dataclass(frozen=True)
class RunResult:
    """Per-sample outputs of a sequential run, in the order of the given indices.

    Attributes:
        indices: (N,) int64 cache sample indices.
        sample_tokens: (N,) str.
        plans: (N, T, 2) float64 selected plans in each sample's current lidar frame [m].
        selected_mode: (N,) int64 chosen mode within the command branch.
        history_valid: (N,) bool r_t of the cycle.
        history_weights: (N, Hm, C, K) float32 sigma(s^) of the cached cycles read.
        positions: (N, C, K, T, 2) float32 every slot's positions (refined if a scaffold ran).
        logits: (N, C, K) float32 slot scores.
    """

    indices: NDArray[np.int64]
    sample_tokens: NDArray[np.str_]
    plans: NDArray[np.float64]
    selected_mode: NDArray[np.int64]
    history_valid: NDArray[np.bool_]
    history_weights: NDArray[np.float32]
    positions: NDArray[np.float32]
    logits: NDArray[np.float32]


def scene_streams(scene_ids: NDArray[np.int64]) -> list[NDArray[np.int64]]:
    """Positions (into ``scene_ids``) of each maximal run of consecutive equal scene ids."""
    ids = np.asarray(scene_ids)
    if len(ids) == 0:
        return []
    starts = np.concatenate([[0], np.nonzero(ids[1:] != ids[:-1])[0] + 1, [len(ids)]])
    # zip of shifted copies, not itertools.pairwise: the NAVSIM agent path runs on Python 3.9.
    return [np.arange(a, b) for a, b in zip(starts[:-1], starts[1:])]


def put_rows(full: MemoryState, rows: Tensor, part: MemoryState) -> MemoryState:
    """``full`` with its ``rows`` replaced by ``part`` (a new state; inputs untouched)."""
    changes = {}
    for f in dataclasses.fields(full):
        value = getattr(full, f.name).clone()
        value[rows] = getattr(part, f.name)
        changes[f.name] = value
    return dataclasses.replace(full, **changes)


def _has_left(slot: NDArray[np.int64] | None) -> bool:
    return slot is not None and len(slot) > 0


def run_sequential(planner: Planner, cache: PlanningCache,
                   indices: Sequence[int] | NDArray[np.int64], batch_rows: int = 8,
                   scaffold_refine: ScaffoldRefine | None = None,
                   device: torch.device | str = "cpu", progress: bool = True) -> RunResult:
    """Run the planner online over time-ordered samples, memory carried within each scene.

    Args:
        planner: the planner (moved to ``device``; run in eval mode under ``torch.no_grad``,
            its previous train/eval mode restored afterwards).
        cache: the planning cache the indices refer to.
        indices: (N,) sample indices, time-ordered within each scene (``split_indices``).
        batch_rows: streams played in parallel.
        scaffold_refine: optional ``(output, batch) -> refined increments (B, C, K, T, 2)``;
            when given, selection is re-run on the refined positions (the T1-on variant).
        device: where the planner runs.
        progress: show a progress bar over samples.

    Returns:
        ``RunResult`` in the order of ``indices``.
    """
    cfg = planner.cfg
    idx = checked_indices(cache, indices, cfg, batch_rows)
    result = empty_result(cache, idx, cfg)
    was_training = planner.training
    planner.to(device).eval()
    memory = planner.initial_memory(batch_rows, device=device)
    bar = _progress_bar(len(idx), progress)
    try:
        with torch.no_grad():
            for rows, where_in_indices, starting in stream_schedule(
                    cache.arrays["scene_id"][idx], batch_rows):
                batch, targets = cache.batch(idx[where_in_indices], cfg.max_agents,
                                             cfg.max_polylines, reset=starting)
                batch, command = batch.to(device), targets.command.to(device)
                row_index = torch.as_tensor(rows, device=device)
                output, new_memory = planner(batch, memory.select_rows(row_index), command)
                memory = put_rows(memory, row_index, new_memory)
                positions, selected, mode = output.positions, output.selected, \
                    output.selected_mode
                if scaffold_refine is not None:
                    positions = refined_positions(scaffold_refine, output, batch)
                    selected, mode = planner.select(positions, output.logits, command, batch,
                                                    output.agent_increments,
                                                    output.agent_logits)
                record_cycle(result, where_in_indices, output, positions, selected, mode)
                if bar is not None:
                    bar.update(len(rows))
    finally:
        if bar is not None:
            bar.close()
        planner.train(was_training)
    return result


def checked_indices(cache: PlanningCache, indices: Sequence[int] | NDArray[np.int64],
                    cfg: ModelConfig, batch_rows: int) -> NDArray[np.int64]:
    """``indices`` as an (N,) int64 array, after checking them, ``batch_rows`` and that the
    cache's horizon and polyline points are the planner's."""
    if batch_rows < 1:
        raise ValueError(f"run_sequential: batch_rows must be >= 1, got {batch_rows}")
    idx = np.asarray(indices, dtype=np.int64)
    if idx.ndim != 1:
        raise ValueError(f"run_sequential: indices must be (N,), got shape {idx.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= cache.num_samples):
        raise ValueError(f"run_sequential: indices must lie in [0, {cache.num_samples})")
    for field in ("horizon_steps", "map_points_per_polyline"):
        if getattr(cache.data_config, field) != getattr(cfg, field):
            raise ValueError(f"run_sequential: the cache has {field}="
                             f"{getattr(cache.data_config, field)}, the planner "
                             f"{getattr(cfg, field)}")
    return idx


def empty_result(cache: PlanningCache, idx: NDArray[np.int64], cfg: ModelConfig) -> RunResult:
    """A ``RunResult`` of zeros for the samples ``idx`` (filled by ``record_cycle``)."""
    N, T = len(idx), cfg.horizon_steps
    C, K, Hm = cfg.num_commands, cfg.num_modes, cfg.history_frames
    return RunResult(
        indices=idx.copy(),
        sample_tokens=cache.arrays["sample_token"][idx].astype(str),
        plans=np.zeros((N, T, 2), np.float64),
        selected_mode=np.zeros(N, np.int64),
        history_valid=np.zeros(N, bool),
        history_weights=np.zeros((N, Hm, C, K), np.float32),
        positions=np.zeros((N, C, K, T, 2), np.float32),
        logits=np.zeros((N, C, K), np.float32),
    )


def stream_schedule(scene_ids: NDArray[np.int64], batch_rows: int
                    ) -> Iterator[tuple[list[int], NDArray[np.int64], list[bool]]]:
    """The cycles of ``run_sequential``'s row schedule (module docstring).

    Yields, per cycle: the rows that play, the position (into ``scene_ids``) of the sample
    each plays, and whether each row starts a new stream there (its reset flag).
    """
    waiting = scene_streams(scene_ids)[::-1]  # pop() takes the first
    slots: list[NDArray[np.int64] | None] = [None] * batch_rows  # positions left per row
    while True:
        starting = []
        for row in range(batch_rows):
            if not _has_left(slots[row]) and waiting:
                slots[row] = waiting.pop()
                starting.append(row)
        left = {r: slot for r, slot in enumerate(slots) if slot is not None and len(slot)}
        rows = list(left)
        if not rows:
            return
        where = np.asarray([left[r][0] for r in rows], dtype=np.int64)
        for r in rows:
            slots[r] = left[r][1:]
        yield rows, where, [r in starting for r in rows]


def refined_positions(scaffold_refine: ScaffoldRefine, output: PlanOutput, batch: SceneBatch
                      ) -> Tensor:
    """(B, C, K, T, 2) positions [m] of the scaffold's refined increments (T1-on)."""
    refined = scaffold_refine(output, batch)
    if refined.shape != output.increments.shape:
        raise ValueError(f"scaffold_refine: expected increments of shape "
                         f"{tuple(output.increments.shape)}, got {tuple(refined.shape)}")
    return refined.cumsum(dim=-2)


def record_cycle(result: RunResult, where: NDArray[np.int64], output: PlanOutput,
                 positions: Tensor, selected: Tensor, mode: Tensor) -> None:
    """Write one cycle's outputs into the rows ``where`` of ``result`` (in place)."""
    result.plans[where] = selected.cpu().double().numpy()
    result.selected_mode[where] = mode.cpu().numpy()
    result.history_valid[where] = output.history_valid.cpu().numpy()
    result.history_weights[where] = output.history_weights.cpu().numpy()
    result.positions[where] = positions.cpu().numpy()
    result.logits[where] = output.logits.cpu().numpy()


def _progress_bar(total: int, enabled: bool) -> Any:
    """A tqdm bar over samples (only on a terminal), or None."""
    if not progress_enabled(enabled):
        return None
    return progress_bar(total=total, desc="planner cycles", unit="sample")
