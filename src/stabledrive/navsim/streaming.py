"""The camera agent's streaming training forward: memory carried across a log's frames.

In training (``StableDriveCameraAgent`` in train mode, features with the stream keys below, which
`navsim.stream_order.StreamDataset` adds), each batch row walks one segment of one log in time
order, a sample per step (`navsim.stream_order.StreamBatchSampler`), as the nuScenes loop's rows
walk a scene (`training.sparsedrive.loop`). The forward then runs one planning cycle per row on
the sample's *current* frame only, from the row's carried planner memory and heads' instances
(`RowStream`), and keeps the new ones detached for the next step. Validation and
``compute_trajectory`` keep the rebuild from the history frames (`camera_agent.plan_rows`).

A row starts a new stream (empty memory, no carried instances) where the stream says so
(``stream_reset``) and, as a guard, wherever its sample does not continue the row's last one:
another log, or a timestamp not one 0.5 s cycle later (± ``CYCLE_TOLERANCE_US``).

Frames and time of a stream:

* its "global" frame is the lidar frame of the stream's first sample; a sample's pose in it is
  chained from the previous one through the sample's own history: with one cycle between
  samples, history frame F-2 of sample k+1 is the current frame of sample k, so
  ``global_from_current(k+1) = global_from_current(k) @ inv(current_from_previous)`` with
  ``current_from_previous = current_from_frame[F-2]`` of sample k+1 (float64, the 2-D ego
  poses of the features);
* its clock is NAVSIM's 0.5 s grid from the stream's first sample (0, 0.5 s, 1 s, ...), the
  same spacing as the rebuild's history offsets at test time (`builders.camera_batch`), so
  training and test cycles see the same time steps.

So a stream over samples k..k+n gives the outputs of a rebuild that plays the same frames from
frame k (`tests/navsim/test_streaming.py`, to float tolerance: only the frame chaining differs).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from stabledrive.models.sparsedrive.model import SparseDriveState
from stabledrive.models.sparsedrive.planner import SparseDrivePlanner, SparseDrivePlanOutput
from stabledrive.navsim.agent import NAVSIM_STEP_S
from stabledrive.navsim.builders import CAMERA_FIELDS, camera_batch
from stabledrive.data.sparsedrive_targets import NUM_COMMANDS
from stabledrive.training.scaffold import MotionStageScaffold, ScaffoldOutput
from stabledrive.training.sparsedrive.loop import detached
from stabledrive.types import MemoryState

#: (B,) bool: the row starts a new stream at this sample (the sampler's reset).
STREAM_RESET_KEY = "stream_reset"
#: (B,) int64: a stable id of the sample's log (`stream_order.log_id`).
STREAM_LOG_KEY = "stream_log_id"
#: (B,) int64: the sample's current-frame timestamp [µs].
STREAM_TIMESTAMP_KEY = "stream_timestamp_us"
STREAM_KEYS = (STREAM_RESET_KEY, STREAM_LOG_KEY, STREAM_TIMESTAMP_KEY)

#: One planning cycle [µs] (NAVSIM's 2 Hz frames).
CYCLE_US = int(round(NAVSIM_STEP_S * 1e6))
#: How far consecutive samples of a stream may be from one cycle apart [µs] (nuScenes
#: keyframes and OpenScene frames jitter by a few tens of ms).
CYCLE_TOLERANCE_US = 100_000


@dataclass(frozen=True)
class RowStream:
    """What one batch row carries from step to step (all detached; never in a state_dict).

    Attributes:
        memory: the planner memory (B = 1).
        state: the heads' carried instances.
        global_from_current: (4, 4) float64 the sample's lidar frame -> the stream's first.
        time_us: the sample's time on the stream's 0.5 s grid [µs].
        log_id: the sample's log (`stream_order.log_id`).
        timestamp_us: the sample's own current-frame timestamp [µs].
    """

    memory: MemoryState
    state: SparseDriveState
    global_from_current: Tensor
    time_us: int
    log_id: int
    timestamp_us: int


def continues(stream: Optional[RowStream], log_id: int, timestamp_us: int, reset: bool) -> bool:
    """Whether a sample continues the row's stream: no reset, the same log, one cycle later."""
    if stream is None or reset or stream.log_id != log_id:
        return False
    return abs(timestamp_us - stream.timestamp_us - CYCLE_US) <= CYCLE_TOLERANCE_US


def row_features(features: Dict[str, Tensor], row: int, cameras: Sequence[int]
                 ) -> Dict[str, Tensor]:
    """Row ``row`` of batched features (B = 1), its camera axes cut to ``cameras``.

    Raises:
        ValueError: one of ``cameras`` has no image in some history frame of the row.
    """
    selected = {key: value[row:row + 1] for key, value in features.items()}
    present = selected["camera_mask"][:, :, list(cameras)]  # (1, F, V')
    if not bool(present.all()):
        missing = [CAMERA_FIELDS[cameras[v]] for v in range(len(cameras))
                   if not bool(present[..., v].all())]
        raise ValueError(f"camera_mask: the agent's cameras {missing} have no image in some "
                         "frames (leave them out of the agent's cameras)")
    for key in ("camera_images", "camera_lidar2img", "camera_mask"):
        selected[key] = selected[key][:, :, list(cameras)]
    return selected


def scaffold_refinement(scaffold: Optional[MotionStageScaffold], output: SparseDrivePlanOutput,
                        command: Tensor) -> Optional[ScaffoldOutput]:
    """The msts scaffold's refinement of a cycle's plans (None without a scaffold)."""
    if scaffold is None:
        return None
    plan = output.plan
    return scaffold(plan.queries, plan.increments, plan.previous_queries, plan.history_valid,
                    command=command)


def stream_cycles(model: SparseDrivePlanner, scaffold: Optional[MotionStageScaffold],
                  features: Dict[str, Tensor], cameras: Sequence[int],
                  streams: Sequence[Optional[RowStream]]
                  ) -> Tuple[List[Tuple[SparseDrivePlanOutput, Optional[ScaffoldOutput]]],
                             List[RowStream]]:
    """One cycle per row on its current frame from the row's carried stream (module docstring).

    Args:
        model: the planner (train mode).
        scaffold: the msts scaffold, or None.
        features: batched features with the stream keys (F >= 2 history frames).
        cameras: the camera rows the model reads (`camera_agent.camera_rows`).
        streams: each row's stream of the previous step (None: none yet).

    Returns:
        Per row the cycle's outputs (with gradients) and the scaffold's refinement, and the
        rows' new streams (detached).

    Raises:
        ValueError: a stream key is missing, fewer than 2 history frames, or ``streams`` has
            another number of rows than the batch.
    """
    missing = [key for key in STREAM_KEYS if key not in features]
    if missing:
        raise ValueError(f"features: no {missing} (the streaming forward needs "
                         "stream_order.StreamDataset's keys)")
    images = features["camera_images"]
    B, F = int(images.shape[0]), int(images.shape[1])
    if F < 2:
        raise ValueError(f"camera_images: {F} history frame; the streaming forward chains "
                         "each sample's pose through its previous frame (num_history_frames "
                         ">= 2)")
    if len(streams) != B:
        raise ValueError(f"streams: {len(streams)} rows carried, the batch has {B} (every "
                         "step must have the sampler's batch size)")
    device = images.device
    cycles: List[Tuple[SparseDrivePlanOutput, Optional[ScaffoldOutput]]] = []
    carried: List[RowStream] = []
    for row in range(B):
        selected = row_features(features, row, cameras)
        log = int(features[STREAM_LOG_KEY][row])
        timestamp = int(features[STREAM_TIMESTAMP_KEY][row])
        stream = streams[row]
        if stream is not None and continues(stream, log, timestamp,
                                            bool(features[STREAM_RESET_KEY][row])):
            # (4, 4) the previous sample's current lidar frame -> this sample's
            current_from_previous = selected["current_from_frame"][0, F - 2].to(torch.float64)
            global_from_current = (stream.global_from_current
                                   @ torch.linalg.inv(current_from_previous.cpu()))
            time_us, memory, state = stream.time_us + CYCLE_US, stream.memory, stream.state
            reset = False
        else:
            global_from_current = torch.eye(4, dtype=torch.float64)
            time_us, state, reset = 0, None, True
            memory = model.initial_memory(1, device)
        camera = dataclasses.replace(
            camera_batch(selected, F - 1, (f"row{row}",), torch.tensor([log])),
            timestamps_us=torch.tensor([time_us], dtype=torch.int64),
            lidar2global=global_from_current[None],
            reset=torch.tensor([reset]))
        camera.validate()
        command = torch.nn.functional.one_hot(selected["command"][:, F - 1],
                                              NUM_COMMANDS).to(images.dtype)
        output, new_state, new_memory = model(camera.to(device), command, state, memory)
        cycles.append((output, scaffold_refinement(scaffold, output, command)))
        carried.append(RowStream(new_memory.detach(), detached(new_state), global_from_current,
                                 time_us, log, timestamp))
    return cycles, carried
