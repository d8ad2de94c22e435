"""A thin online runner: play scenes cycle by cycle, the state carried per batch row.

``run_sequential`` plays any ``CyclePlanner`` (``models.protocol``; oracle or camera) over the
given time-ordered sample indices. It splits them into *streams* (maximal runs of consecutive
entries from one scene) and plays them on ``batch_rows`` rows at once: each row plays one stream
from its first cycle to its last, then takes the next waiting stream with its state reset.
Within a stream the planner's own reset rule (``history_validity``; the detector and map head
apply the same continuity rule to their instances) still applies, so a time gap or out-of-order
timestamps reset the row as they would online. The command of each sample (ground-truth derived,
evaluator-side) only picks the branch.

With camera perception every sample must have all six images; they come from the cache's
dataroot through the deterministic test-time pipeline (``data.camera_dataset.CameraDataset``),
and the run also keeps, per sample, what the perception evaluation needs (``PerceptionRecord``):
the ``max_boxes`` most confident boxes of the detector's final layer and the map head's
final-layer polylines, plus whether each head used its carried instances.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields
from typing import Any, Optional, cast

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.config import CameraInputConfig, ModelConfig, Perception
from stabledrive.data.cache import PlanningCache
from stabledrive.data.nuscenes import DataError
from stabledrive.models.perception_record import PerceptionRecord
from stabledrive.models.protocol import PerceptionCyclePlanner, CycleInputs, CyclePlanner, \
    put_state_rows, state_rows
from stabledrive.progress import progress_bar, progress_enabled
from stabledrive.types import PlanOutput, SceneBatch

__all__ = ["DEFAULT_MAX_BOXES", "PLAN_ARRAYS", "RunResult", "ScaffoldRefine",
           "checked_indices", "plan_arrays", "refined_positions", "run_sequential",
           "samples_with_images", "scene_streams", "stream_schedule"]

#: (output, batch) -> refined increments (B, C, K, T, 2) [m]; e.g. the MSTS scaffold (T1-on).
ScaffoldRefine = Callable[[PlanOutput, SceneBatch], Tensor]
#: Boxes kept per sample (SparseDrive's decoder keeps 300; the devkit allows 500).
DEFAULT_MAX_BOXES = 300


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
        perception: the camera run's perception outputs; None for an oracle run (and for a
            run rebuilt from its ``plan_arrays``).
    """

    indices: NDArray[np.int64]
    sample_tokens: NDArray[np.str_]
    plans: NDArray[np.float64]
    selected_mode: NDArray[np.int64]
    history_valid: NDArray[np.bool_]
    history_weights: NDArray[np.float32]
    positions: NDArray[np.float32]
    logits: NDArray[np.float32]
    perception: Optional[PerceptionRecord] = None


#: The fields of ``RunResult`` that are per-sample planning arrays (all but ``perception``).
PLAN_ARRAYS = tuple(f.name for f in fields(RunResult) if f.name != "perception")


def plan_arrays(result: RunResult) -> dict[str, np.ndarray]:
    """The planning arrays of a run by field name (``PLAN_ARRAYS``), e.g. to save it;
    ``RunResult(**plan_arrays(result))`` rebuilds it without perception."""
    return {name: getattr(result, name) for name in PLAN_ARRAYS}


def scene_streams(scene_ids: NDArray[np.int64]) -> list[NDArray[np.int64]]:
    """Positions (into ``scene_ids``) of each maximal run of consecutive equal scene ids."""
    ids = np.asarray(scene_ids)
    if len(ids) == 0:
        return []
    starts = np.concatenate([[0], np.nonzero(ids[1:] != ids[:-1])[0] + 1, [len(ids)]])
    # zip of shifted copies, not itertools.pairwise: the NAVSIM agent path runs on Python 3.9.
    return [np.arange(a, b) for a, b in zip(starts[:-1], starts[1:])]


def samples_with_images(cache: PlanningCache, indices: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(N,) whether each of the cache samples ``indices`` has all six camera images
    (all False for a cache built without camera fields)."""
    if "camera_present" not in cache.arrays:
        return np.zeros(len(indices), dtype=bool)
    return np.asarray(cache.arrays["camera_present"][indices]).all(axis=1)


def _has_left(slot: NDArray[np.int64] | None) -> bool:
    return slot is not None and len(slot) > 0


def run_sequential(planner: CyclePlanner[Any], cache: PlanningCache,
                   indices: Sequence[int] | NDArray[np.int64], batch_rows: int = 8,
                   scaffold_refine: ScaffoldRefine | None = None,
                   device: torch.device | str = "cpu", progress: bool = True,
                   camera_items: Any = None, max_boxes: int = DEFAULT_MAX_BOXES) -> RunResult:
    """Run a planner online over time-ordered samples, its state carried within each scene.

    Args:
        planner: the planner (its module moved to ``device``; run in eval mode under
            ``torch.no_grad``, its previous train/eval mode restored afterwards).
        cache: the planning cache the indices refer to (with camera fields for a camera
            planner).
        indices: (N,) sample indices, time-ordered within each scene (``split_indices``); for
            a camera planner all with six images.
        batch_rows: streams played in parallel.
        scaffold_refine: optional ``(output, batch) -> refined increments (B, C, K, T, 2)``;
            when given, selection is re-run on the refined positions (the T1-on variant).
        device: where the planner runs.
        progress: show a progress bar over samples.
        camera_items: camera planner only: where the camera items come from
            (``camera_items[index]`` -> ``CameraItem``); default ``CameraDataset(cache,
            perception.images, train=False)``. A caller running several planners on the same
            frames passes one that keeps its decoded items.
        max_boxes: camera planner only: boxes kept per sample for the detection evaluation.

    Returns:
        ``RunResult`` in the order of ``indices`` (with ``perception`` for a camera planner).

    Raises:
        DataError: a camera planner, and the cache has no camera fields or a sample lacks an
            image.
    """
    cfg = planner.model_config
    idx = checked_indices(cache, indices, cfg, batch_rows)
    result = empty_result(cache, idx, cfg)
    collate = None
    record: PerceptionRecord | None = None
    if planner.perception == Perception.CAMERA:
        from stabledrive.data.camera_dataset import collate_camera_items

        collate = collate_camera_items
        camera_planner = cast(PerceptionCyclePlanner, planner)
        camera_items = _camera_items(camera_planner.camera_inputs, cache, idx, camera_items)
        record = camera_planner.empty_perception_record(len(idx), max_boxes)
    model = planner.model
    was_training = model.training
    model.to(device).eval()
    state = planner.initial_state(batch_rows, device=device)
    bar = _progress_bar(len(idx), progress)
    try:
        with torch.no_grad():
            for rows, where, starting in stream_schedule(cache.arrays["scene_id"][idx],
                                                         batch_rows):
                batch, targets = cache.batch(idx[where], cfg.max_agents, cfg.max_polylines,
                                             reset=starting)
                camera = None
                if collate is not None:
                    camera, _ = collate([camera_items[int(i)] for i in idx[where]])
                    camera = camera.to(device)
                command = targets.command.to(device)
                inputs = CycleInputs(batch.to(device), command, camera)
                row_index = torch.as_tensor(rows, device=device)
                output, new_state = planner.step(inputs, state_rows(state, row_index))
                state = put_state_rows(state, row_index, new_state)
                plan = output.plan
                positions, selected, mode = plan.positions, plan.selected, plan.selected_mode
                if scaffold_refine is not None:
                    # The batch and detection confidence the planner selected among.
                    positions = refined_positions(scaffold_refine, plan, output.batch)
                    selected, mode = planner.reselect(output, positions, command)
                record_cycle(result, where, plan, positions, selected, mode)
                if record is not None:
                    camera_planner.record_perception(record, where, output)
                if bar is not None:
                    bar.update(len(rows))
    finally:
        if bar is not None:
            bar.close()
        model.train(was_training)
    if record is None:
        return result
    return RunResult(**plan_arrays(result), perception=record)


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


def _camera_items(images: CameraInputConfig, cache: PlanningCache, idx: NDArray[np.int64],
                  camera_items: Any) -> Any:
    """The camera items of a camera run, after checking every sample has its six images."""
    have = samples_with_images(cache, idx)
    if not have.all():
        missing = cache.arrays["sample_token"][idx[~have]]
        raise DataError(f"{cache.root}: {len(missing)} of the {len(idx)} samples to run have "
                        f"no complete set of six camera images (e.g. {missing[0]}); the camera "
                        f"planner needs them")
    if camera_items is not None:
        return camera_items
    from stabledrive.data.camera_dataset import CameraDataset

    return CameraDataset(cache, images, train=False)


