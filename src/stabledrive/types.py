"""Typed containers that carry data between stabledrive's parts, and the dimension glossary.

Dimension glossary (used in every shape comment of the package):

    B   batch rows (one planning cycle of one scene segment each)
    A   agents (annotated boxes of the current sample), padded, with ``agent_mask``
    P   map polylines, padded, with ``map_mask``
    N   points per polyline
    Hh  history steps (index 0 = one keyframe back, 0.5 s)
    T   future steps (index 0 = one keyframe ahead, 0.5 s; T = 12 is 6 s)
    C   commands, order [right, left, straight]
    K   plan modes per command
    D   channels

Frame: every position, velocity and yaw is in the *current LIDAR_TOP frame* of the row's sample
(x lateral, right positive; y forward; metres; yaw counter-clockwise from +x, so straight ahead is
pi/2). Validity masks travel beside values; no sentinel numbers.

Planner inputs (``SceneBatch``) hold only the current and past. Ground truth (``Targets``) is built
separately and reaches only losses, the evaluator and command-branch selection.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, Sequence, TypeVar

import torch
from torch import Tensor

C = TypeVar("C", bound="TensorContainer")


class TensorContainer:
    """Generic ``to``/``collate``/``validate`` over the tensor fields of a frozen dataclass.

    Non-tensor fields (token tuples) are carried along unchanged by ``to`` and concatenated by
    ``collate``. Subclasses declare the expected shapes in ``_shapes``: field -> dims (names from
    the glossary, or ints), and dtypes in ``_dtypes``.
    """

    _shapes: dict[str, tuple[str | int, ...]] = {}
    _dtypes: dict[str, torch.dtype] = {}

    def to(self: C, device: torch.device | str) -> C:
        changes = {f.name: getattr(self, f.name).to(device)
                   for f in fields(self) if isinstance(getattr(self, f.name), Tensor)}  # type: ignore[arg-type]
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    @classmethod
    def collate(cls: type[C], items: Sequence[C]) -> C:
        """Concatenate containers along the batch dimension (all padded alike)."""
        if not items:
            raise ValueError(f"{cls.__name__}.collate: no items")
        values: dict[str, Any] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            parts = [getattr(item, f.name) for item in items]
            if isinstance(parts[0], Tensor):
                values[f.name] = torch.cat(parts, dim=0)
            else:
                values[f.name] = tuple(v for part in parts for v in part)
        return cls(**values)

    def validate(self) -> dict[str, int]:
        """Check dtypes, ranks, agreement of shared dims and finiteness of float tensors.

        Returns:
            The resolved size of every named dimension.

        Raises:
            ValueError naming the field, the expected shape and the shape found.
        """
        sizes: dict[str, int] = {}
        name = type(self).__name__
        for field_name, dims in self._shapes.items():
            value = getattr(self, field_name)
            if not isinstance(value, Tensor):
                raise ValueError(f"{name}.{field_name}: expected a tensor, got "
                                 f"{type(value).__name__}")
            expected_dtype = self._dtypes.get(field_name)
            if expected_dtype is not None and value.dtype != expected_dtype:
                raise ValueError(f"{name}.{field_name}: expected dtype {expected_dtype}, "
                                 f"got {value.dtype}")
            if value.dim() != len(dims):
                raise ValueError(f"{name}.{field_name}: expected shape {_fmt(dims)}, "
                                 f"got {tuple(value.shape)}")
            for dim, size in zip(dims, value.shape):
                if isinstance(dim, int):
                    if size != dim:
                        raise ValueError(f"{name}.{field_name}: expected shape {_fmt(dims)}, "
                                         f"got {tuple(value.shape)}")
                elif sizes.setdefault(dim, size) != size:
                    raise ValueError(f"{name}.{field_name}: dim {dim} is {size} but another "
                                     f"field has {dim}={sizes[dim]}")
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name}.{field_name}: contains NaN or inf")
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, tuple) and "B" in sizes and len(value) != sizes["B"]:
                raise ValueError(f"{name}.{f.name}: {len(value)} entries for B={sizes['B']}")
        return sizes


def _fmt(dims: tuple[str | int, ...]) -> str:
    return "(" + ", ".join(str(d) for d in dims) + ")"


@dataclass(frozen=True)
class SceneBatch(TensorContainer):
    """Planner inputs of one cycle: the current sample and its past, never the future.

    Attributes:
        sample_tokens: B nuScenes sample tokens.
        scene_ids: (B,) int64 stable integer id of the scene (``scene_id_from_token``).
        timestamps_us: (B,) int64 sample timestamp [µs].
        lidar2global: (B, 4, 4) float64 pose of the current LIDAR_TOP frame in the global frame.
        reset: (B,) bool caller's request to drop this row's memory before the cycle.
        ego_history_xy: (B, Hh, 2) float32 past lidar-origin positions [m]; index 0 is 0.5 s ago.
        ego_history_mask: (B, Hh) bool the past keyframe exists in the same scene.
        agent_xy: (B, A, 2) float32 box centres [m].
        agent_yaw: (B, A) float32 box yaw [rad].
        agent_size: (B, A, 3) float32 length, width, height [m].
        agent_velocity: (B, A, 2) float32 backward-difference velocity from the instance's
            previous annotation [m/s] (never the next one: that is the future).
        agent_velocity_mask: (B, A) bool the previous annotation exists.
        agent_category: (B, A) int64 index into ``stabledrive.data.nuscenes.CATEGORIES``.
        agent_history_xy: (B, A, Hh, 2) float32 the instance's past centres [m].
        agent_history_mask: (B, A, Hh) bool.
        agent_mask: (B, A) bool real agent (False = padding).
        map_points: (B, P, N, 2) float32 polyline points [m].
        map_kind: (B, P) int64 index into ``stabledrive.data.maps.POLYLINE_KINDS``.
        map_mask: (B, P) bool real polyline (False = padding or no map).
    """

    sample_tokens: tuple[str, ...]
    scene_ids: Tensor
    timestamps_us: Tensor
    lidar2global: Tensor
    reset: Tensor
    ego_history_xy: Tensor
    ego_history_mask: Tensor
    agent_xy: Tensor
    agent_yaw: Tensor
    agent_size: Tensor
    agent_velocity: Tensor
    agent_velocity_mask: Tensor
    agent_category: Tensor
    agent_history_xy: Tensor
    agent_history_mask: Tensor
    agent_mask: Tensor
    map_points: Tensor
    map_kind: Tensor
    map_mask: Tensor

    _shapes = {
        "scene_ids": ("B",), "timestamps_us": ("B",), "lidar2global": ("B", 4, 4),
        "reset": ("B",), "ego_history_xy": ("B", "Hh", 2), "ego_history_mask": ("B", "Hh"),
        "agent_xy": ("B", "A", 2), "agent_yaw": ("B", "A"), "agent_size": ("B", "A", 3),
        "agent_velocity": ("B", "A", 2), "agent_velocity_mask": ("B", "A"),
        "agent_category": ("B", "A"), "agent_history_xy": ("B", "A", "Hh", 2),
        "agent_history_mask": ("B", "A", "Hh"), "agent_mask": ("B", "A"),
        "map_points": ("B", "P", "N", 2), "map_kind": ("B", "P"), "map_mask": ("B", "P"),
    }
    _dtypes = {
        "scene_ids": torch.int64, "timestamps_us": torch.int64, "lidar2global": torch.float64,
        "reset": torch.bool, "ego_history_xy": torch.float32, "ego_history_mask": torch.bool,
        "agent_xy": torch.float32, "agent_yaw": torch.float32, "agent_size": torch.float32,
        "agent_velocity": torch.float32, "agent_velocity_mask": torch.bool,
        "agent_category": torch.int64, "agent_history_xy": torch.float32,
        "agent_history_mask": torch.bool, "agent_mask": torch.bool,
        "map_points": torch.float32, "map_kind": torch.int64, "map_mask": torch.bool,
    }

    @property
    def batch_size(self) -> int:
        return int(self.scene_ids.shape[0])


@dataclass(frozen=True)
class Targets(TensorContainer):
    """Ground truth of one cycle: for losses, the evaluator and command selection only.

    Attributes:
        ego_future_xy: (B, T, 2) float32 future lidar-origin positions [m]; past the scene end
            the last pose repeats.
        ego_future_increments: (B, T, 2) float32 per-step displacements [m] (cumsum = xy).
        ego_future_mask: (B, T) bool the keyframe h+1 steps ahead exists.
        command: (B, C) float32 one-hot [right, left, straight] from the last padded position.
        agent_future_xy: (B, A, T, 2) float32 agents' future centres [m], aligned with
            ``SceneBatch`` agents.
        agent_future_mask: (B, A, T) bool.
    """

    ego_future_xy: Tensor
    ego_future_increments: Tensor
    ego_future_mask: Tensor
    command: Tensor
    agent_future_xy: Tensor
    agent_future_mask: Tensor

    _shapes = {
        "ego_future_xy": ("B", "T", 2), "ego_future_increments": ("B", "T", 2),
        "ego_future_mask": ("B", "T"), "command": ("B", "C"),
        "agent_future_xy": ("B", "A", "T", 2), "agent_future_mask": ("B", "A", "T"),
    }
    _dtypes = {
        "ego_future_xy": torch.float32, "ego_future_increments": torch.float32,
        "ego_future_mask": torch.bool, "command": torch.float32,
        "agent_future_xy": torch.float32, "agent_future_mask": torch.bool,
    }


@dataclass(frozen=True)
class PlanOutput(TensorContainer):
    """Plans of one cycle in the current lidar frame (x right, y forward).

    Attributes:
        increments: (B, C, K, T, 2) float32 per-step displacements of every plan slot [m].
        positions: (B, C, K, T, 2) float32 their cumulative sums [m].
        logits: (B, C, K) float32 slot scores before sigmoid.
        selected: (B, T, 2) float32 the executed plan (command branch, collision-aware
            rescoring, argmax) [m].
        selected_mode: (B,) int64 the chosen mode k within the command branch.
        agent_increments: (B, A, M, T, 2) float32 agent forecasts per mode [m].
        agent_logits: (B, A, M) float32 agent mode scores before sigmoid.
        queries: (B, C, K, D) float32 the memory-enhanced plan queries q~ the heads read.
        previous_queries: (B, C, K, D) float32 the detached cached queries of the last cycle
            (zeros where there is no valid history); the scaffold's m^sp.
        history_valid: (B,) bool r_t, a valid previous cycle was used.
        history_weights: (B, Hm, C, K) float32 sigma(s^) of each cached cycle (Hm = history
            frames, most recent last; zeros where invalid), for plots.
    """

    increments: Tensor
    positions: Tensor
    logits: Tensor
    selected: Tensor
    selected_mode: Tensor
    agent_increments: Tensor
    agent_logits: Tensor
    queries: Tensor
    previous_queries: Tensor
    history_valid: Tensor
    history_weights: Tensor

    _shapes = {
        "increments": ("B", "C", "K", "T", 2), "positions": ("B", "C", "K", "T", 2),
        "logits": ("B", "C", "K"), "selected": ("B", "T", 2), "selected_mode": ("B",),
        "agent_increments": ("B", "A", "M", "T", 2), "agent_logits": ("B", "A", "M"),
        "queries": ("B", "C", "K", "D"), "previous_queries": ("B", "C", "K", "D"),
        "history_valid": ("B",), "history_weights": ("B", "Hm", "C", "K"),
    }


@dataclass(frozen=True)
class MemoryState(TensorContainer):
    """Cross-cycle planning memory, one entry per batch row; explicit, detached state.

    The caller owns it: ``planner(batch, memory, command) -> (output, new_memory)``. Rows are
    reset on a scene change, a time gap (not 0 < dt <= max gap), out-of-order timestamps, a
    missing previous cycle or ``batch.reset``. Ground truth never enters it.

    Attributes:
        queries: (B, Hm, C, K, D) float32 cached q~ of the last Hm cycles (most recent last).
        logits: (B, Hm, C, K) float32 their score logits.
        valid: (B, Hm) bool the cached cycle exists and is part of a continuous chain.
        scene_ids: (B,) int64 scene of the most recent cached cycle.
        timestamps_us: (B,) int64 its timestamp [µs].
        lidar2global: (B, 4, 4) float64 its lidar pose.
    """

    queries: Tensor
    logits: Tensor
    valid: Tensor
    scene_ids: Tensor
    timestamps_us: Tensor
    lidar2global: Tensor

    _shapes = {
        "queries": ("B", "Hm", "C", "K", "D"), "logits": ("B", "Hm", "C", "K"),
        "valid": ("B", "Hm"), "scene_ids": ("B",), "timestamps_us": ("B",),
        "lidar2global": ("B", 4, 4),
    }

    @classmethod
    def initial(cls, batch_size: int, history_frames: int, num_commands: int, num_modes: int,
                channels: int, device: torch.device | str = "cpu") -> "MemoryState":
        """An empty memory: every row invalid."""
        B, Hm, C, K, D = batch_size, history_frames, num_commands, num_modes, channels
        return cls(
            queries=torch.zeros(B, Hm, C, K, D, device=device),
            logits=torch.zeros(B, Hm, C, K, device=device),
            valid=torch.zeros(B, Hm, dtype=torch.bool, device=device),
            scene_ids=torch.full((B,), -1, dtype=torch.int64, device=device),
            timestamps_us=torch.zeros(B, dtype=torch.int64, device=device),
            lidar2global=torch.eye(4, dtype=torch.float64, device=device).expand(B, 4, 4).clone(),
        )

    def detach(self) -> "MemoryState":
        return dataclasses.replace(self, queries=self.queries.detach(),
                                   logits=self.logits.detach())

    def select_rows(self, rows: Tensor) -> "MemoryState":
        """The memory of the given rows (an index tensor), e.g. to regroup batch rows."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name)[rows]
                                            for f in fields(self)})
