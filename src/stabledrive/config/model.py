"""The deployable planner (SPEC §3), its memory and the training-only scaffold."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from stabledrive.config.base import check_positive


class MemoryKind(str, enum.Enum):
    """Which cross-cycle memory a planner uses."""

    NONE = "none"  # no memory: the base planner
    SMM = "smm"  # Selective Momentum Memory (paper Eq. 2-6)
    MOMENTUM = "momentum"  # MomAD-style momentum (paper Eq. 1), trained weights


class PlanPrior(str, enum.Enum):
    """What the plan head's per-step increments are a residual over."""

    ANCHOR = "anchor"  # the slot's anchor increments
    VELOCITY = "velocity"  # the ego's last keyframe displacement (an input), repeated


class Perception(str, enum.Enum):
    """Where the planner's scene tokens come from."""

    ORACLE = "oracle"  # the current GT boxes, their past and the map polylines (the default)
    CAMERA = "camera"  # the camera front end: detections, online map, ego instance (SPEC §9)



class NormStyle(str, enum.Enum):
    """Where LayerNorm sits in the scene-interaction blocks."""

    PRE = "pre"
    POST = "post"


@dataclass(frozen=True)
class MambaConfig:
    """Shape of a Mamba selective state-space block (names follow ``mamba_ssm.Mamba``)."""

    d_state: int = 16
    d_conv: int = 4
    expand: int = 2


@dataclass(frozen=True)
class ModelConfig:
    """The deployable planner (SPEC §3).

    Attributes:
        d_model: channel width D.
        num_heads: attention heads in the scene-interaction blocks.
        num_blocks: scene-interaction blocks.
        ffn_ratio: FFN hidden width / d_model.
        norm: pre- or post-norm blocks.
        dropout: dropout in attention/FFN (0 for deterministic small runs).
        num_commands: C (3: right, left, straight).
        num_modes: K plan modes per command.
        horizon_steps: T.
        history_steps: Hh ego/agent history steps the encoder reads.
        max_agents: nearest agents kept as keys.
        max_polylines: nearest polylines kept as keys.
        map_points_per_polyline: points per polyline (must match the data cache).
        num_agent_categories: size of the agent category vocabulary.
        agent_modes: forecast modes of the agent motion head.
        plan_prior: the plan head regresses increments as a residual over the slot's anchor, or
            over the ego's last keyframe displacement (constant velocity, from the history).
        memory: which cross-cycle memory the planner uses.
        history_frames: n cached cycles the memory reads (1, 2 or 4).
        memory_alpha_init: initial value of the learned SMM residual scale alpha_mem.
        mamba: the SMM Mamba block shape.
        ego_length_m, ego_width_m, ego_inflation: the swept ego box of collision-aware
            rescoring (4.08 x 1.73 m inflated by 1.1).
        rescoring_confidence: agents whose *detection* confidence is at or above this are
            obstacles of collision-aware rescoring (oracle perception: every valid agent).
        perception: ``oracle`` (scene tokens from the GT boxes and map, the default) or
            ``camera`` (from the camera front end's detections, map and ego instance).
        ego_history_input: camera perception only, an opt-in ablation (default off): the
            compact camera planner's ego token also reads the ego's recorded past poses, and
            ``plan_prior = velocity`` may use the last one. Past poses are the known open-loop
            shortcut; upstream SparseDrive's ego instance reads none, so with them L2 and
            collision are not comparable with SparseDrive / MomAD. The oracle planner always
            reads them (its scene is ground truth by definition); the SparseDrive-S camera
            planner never does (``StableDriveConfig`` refuses the flag there).
    """

    d_model: int = 256
    num_heads: int = 8
    num_blocks: int = 3
    ffn_ratio: int = 4
    norm: NormStyle = NormStyle.PRE
    dropout: float = 0.0
    num_commands: int = 3
    num_modes: int = 6
    horizon_steps: int = 12
    history_steps: int = 4
    max_agents: int = 50
    max_polylines: int = 10
    map_points_per_polyline: int = 10
    num_agent_categories: int = 24
    agent_modes: int = 6
    plan_prior: PlanPrior = PlanPrior.ANCHOR
    memory: MemoryKind = MemoryKind.SMM
    history_frames: int = 1
    memory_alpha_init: float = 1e-3
    mamba: MambaConfig = field(default_factory=MambaConfig)
    ego_length_m: float = 4.08
    ego_width_m: float = 1.73
    ego_inflation: float = 1.1
    rescoring_confidence: float = 0.5
    perception: Perception = Perception.ORACLE
    ego_history_input: bool = False

    def __post_init__(self) -> None:
        check_positive(self, "d_model", "num_heads", "num_blocks", "num_commands", "num_modes",
                        "horizon_steps", "max_agents", "max_polylines", "agent_modes")
        if self.d_model % self.num_heads:
            raise ValueError(f"ModelConfig.d_model ({self.d_model}) must be divisible by "
                             f"ModelConfig.num_heads ({self.num_heads})")
        if self.history_frames not in (1, 2, 4):
            raise ValueError(f"ModelConfig.history_frames must be 1, 2 or 4 "
                             f"(got {self.history_frames})")
        if self.memory == MemoryKind.NONE and self.history_frames != 1:
            raise ValueError("ModelConfig.history_frames > 1 needs ModelConfig.memory != 'none'")


@dataclass(frozen=True)
class ScaffoldConfig:
    """The training-only Motion-Stage Training Scaffold (paper Algorithm 1)."""

    d_model: int = 256
    num_phases: int = 4
    mamba: MambaConfig = field(default_factory=MambaConfig)
    step_s: float = 0.5

