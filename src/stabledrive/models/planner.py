"""The deployable planner: scene encoder, plan queries, interaction, memory, heads, selection.

``planner(batch, memory, command) -> (output, new_memory)``: one planning cycle of B rows. The
memory is explicit state the caller owns (``Planner.initial_memory``); the forward takes no
targets. ``command`` (ground-truth derived, evaluator-side) only picks the branch in selection:
increments, logits, queries and the new memory do not depend on it.

``OracleCyclePlanner`` puts it behind the planning-cycle protocol (``models.protocol``): its
state is the ``MemoryState``, its inputs the batch and the command.

State-dict layout: ``anchors`` (C, K, T, 2) buffer, ``encoder.*``, ``query_embedding.*``,
``interaction.<i>.*``, ``plan_head.*``, ``agent_head.*``, ``memory.*`` (empty for the no-memory
planner). No scaffold tensor ever lives here.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from stabledrive.checkpoint import CheckpointError, check_state_dict_fits
from stabledrive.config import ModelConfig, Perception, PlanPrior
from stabledrive.models.memory import (build_memory, clear_invalid_rows, history_validity,
                                       write_memory)
from stabledrive.models.planning_head import (AgentMotionHead, InteractionBlock, PlanHead,
                                              PlanQueryEmbedding)
from stabledrive.models.protocol import CycleInputs, CycleOutput, Device
from stabledrive.models.scene_encoder import SceneEncoder, SceneTokens
from stabledrive.models.selection import forecast_agent_boxes, select_plan
from stabledrive.types import MemoryState, PlanOutput, SceneBatch


class Planner(nn.Module):
    """Multi-mode planner with an optional cross-cycle memory (SPEC §3).

    Args:
        cfg: the model config (``cfg.memory`` picks none / smm / momentum).
        anchors: (C, K, T, 2) float anchor positions [m] (``compute_anchors``); kept as the
            buffer ``anchors``.
    """

    anchors: Tensor  # (C, K, T, 2) buffer

    def __init__(self, cfg: ModelConfig, anchors: Tensor, encoder: nn.Module | None = None
                 ) -> None:
        super().__init__()
        if (encoder is None) != (cfg.perception == Perception.ORACLE):
            raise ValueError(f"Planner: model.perception={cfg.perception.value} needs "
                             + ("no encoder argument (the oracle SceneEncoder is built)"
                                if encoder is not None else
                                "the camera scene encoder (CameraPlanner builds it)"))
        expected = (cfg.num_commands, cfg.num_modes, cfg.horizon_steps, 2)
        if tuple(anchors.shape) != expected:
            raise ValueError(f"anchors: expected shape (C, K, T, 2) = {expected}, got "
                             f"{tuple(anchors.shape)}")
        if not bool(torch.isfinite(anchors).all()):
            raise ValueError("anchors: contains NaN or inf")
        self.cfg = cfg
        self.register_buffer("anchors", anchors.detach().to(torch.float32).clone())
        # The oracle encoder reads SceneBatch; a camera encoder is given (camera_encoder).
        self.encoder = SceneEncoder(cfg) if encoder is None else encoder
        self.query_embedding = PlanQueryEmbedding(cfg)
        self.interaction = nn.ModuleList(InteractionBlock(cfg) for _ in range(cfg.num_blocks))
        self.plan_head = PlanHead(cfg)
        self.agent_head = AgentMotionHead(cfg)
        # Built last: one seed gives every memory variant the same shared weights.
        self.memory = build_memory(cfg)

    @classmethod
    def from_state_dict(cls, cfg: ModelConfig, state_dict: Mapping[str, Tensor],
                        source: str = "planner state dict") -> Planner:
        """A planner with the anchors and weights of ``state_dict`` (loaded ``strict=True``).

        Raises:
            CheckpointError: no anchors, or tensors that do not fit the planner of ``cfg``
                (one line starting with ``source``, e.g. the checkpoint's path:
                `check_state_dict_fits`).
        """
        if "anchors" not in state_dict:
            raise CheckpointError(f"{source}: no 'anchors' entry")
        planner = cls(cfg, state_dict["anchors"])
        check_state_dict_fits(planner.state_dict(), state_dict, source)
        planner.load_state_dict(state_dict, strict=True)
        return planner

    def initial_memory(self, batch_size: int, device: torch.device | str | None = None
                       ) -> MemoryState:
        """An empty memory of ``batch_size`` rows (every row invalid)."""
        cfg = self.cfg
        return MemoryState.initial(batch_size, cfg.history_frames, cfg.num_commands,
                                   cfg.num_modes, cfg.d_model,
                                   device=self.anchors.device if device is None else device)

    def forward(self, batch: SceneBatch, memory: MemoryState, command: Tensor,
                detection_confidence: Tensor | None = None) -> tuple[PlanOutput, MemoryState]:
        """One planning cycle.

        Args:
            batch: this cycle's inputs (B rows).
            memory: the state the previous cycle returned (or ``initial_memory(B)``).
            command: (B, C) one-hot [right, left, straight]; selects the branch only.
            detection_confidence: (B, A) the perception's confidence in each agent, for
                collision-aware rescoring; None = oracle perception (confidence 1).

        Returns:
            The cycle's ``PlanOutput`` and the memory for the next cycle (detached).
        """
        if not isinstance(self.encoder, SceneEncoder):
            raise ValueError("Planner.forward: a camera planner plans from the camera scene "
                             "encoder's tokens; call Planner.plan (see CameraPlanner)")
        return self.plan(self.encoder(batch), batch, memory, command, detection_confidence)

    def plan(self, scene: SceneTokens, batch: SceneBatch, memory: MemoryState, command: Tensor,
             detection_confidence: Tensor | None = None) -> tuple[PlanOutput, MemoryState]:
        """One planning cycle from encoded scene tokens (``forward`` after the encoder).

        Args:
            scene: this cycle's ``SceneTokens`` (oracle or camera encoder).
            batch: this cycle's inputs; with camera perception the *perceived* batch
                (``CameraScene.batch``: its agents are the detections the tokens came from).
            memory, command: as in ``forward``.
            detection_confidence: (B, A) detection confidence of each agent (camera
                perception); None = every valid agent is certain (oracle).

        Returns:
            As ``forward``.
        """
        cfg = self.cfg
        B, C, K, D = batch.batch_size, cfg.num_commands, cfg.num_modes, cfg.d_model
        self._check_memory(memory, B)
        history_valid = history_validity(memory, batch)  # (B,) r_t
        memory = clear_invalid_rows(memory, history_valid)

        queries = self.query_embedding(self.anchors, scene.ego)  # (B, C*K, D)
        for block in self.interaction:
            queries = block(queries, scene)
        readout = self.memory(queries.view(B, C, K, D), memory, history_valid)
        ego_step = None
        if cfg.plan_prior == PlanPrior.VELOCITY:
            # The last keyframe displacement, from the ego history (the past only).
            has_previous = batch.ego_history_mask[:, :1].to(batch.ego_history_xy.dtype)
            ego_step = -batch.ego_history_xy[:, 0] * has_previous  # (B, 2)
        increments, logits = self.plan_head(readout.queries, self.anchors, ego_step)
        positions = increments.cumsum(dim=-2)
        agent_increments, agent_logits = self.agent_head(
            scene.agents, batch.agent_velocity, batch.agent_velocity_mask)
        selected, selected_mode = self.select(positions, logits, command, batch,
                                              agent_increments, agent_logits,
                                              detection_confidence)
        previous = torch.where(history_valid[:, None, None, None], memory.queries[:, -1],
                               torch.zeros_like(memory.queries[:, -1]))
        output = PlanOutput(
            increments=increments, positions=positions, logits=logits, selected=selected,
            selected_mode=selected_mode, agent_increments=agent_increments,
            agent_logits=agent_logits, queries=readout.queries, previous_queries=previous,
            history_valid=history_valid, history_weights=readout.history_weights,
        )
        return output, write_memory(memory, readout.queries, logits, batch)

    def select(self, positions: Tensor, logits: Tensor, command: Tensor, batch: SceneBatch,
               agent_increments: Tensor, agent_logits: Tensor,
               detection_confidence: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Command branch, collision-aware rescoring against the forecast agents, argmax.

        Args:
            positions: (B, C, K, T, 2) plan positions [m] (coarse, or refined by the scaffold).
            logits: (B, C, K) slot scores.
            command: (B, C) one-hot.
            batch: this cycle's inputs (current agent centres, yaw, size, mask).
            agent_increments: (B, A, M, T, 2) and agent_logits (B, A, M) of the motion head.
            detection_confidence: (B, A) detection confidence (camera perception): only agents
                at or above ``rescoring_confidence`` are obstacles. None: every valid agent
                (oracle perception, confidence 1).

        Returns:
            selected (B, T, 2) [m] and selected_mode (B,) int64.
        """
        cfg = self.cfg
        boxes = forecast_agent_boxes(batch.agent_xy, batch.agent_yaw, batch.agent_size,
                                     batch.agent_mask, agent_increments, agent_logits,
                                     detection_confidence=detection_confidence,
                                     confidence_threshold=cfg.rescoring_confidence)
        return select_plan(positions, logits, command, boxes, ego_length_m=cfg.ego_length_m,
                           ego_width_m=cfg.ego_width_m, ego_inflation=cfg.ego_inflation)

    def _check_memory(self, memory: MemoryState, batch_size: int) -> None:
        cfg = self.cfg
        expected = (batch_size, cfg.history_frames, cfg.num_commands, cfg.num_modes, cfg.d_model)
        if tuple(memory.queries.shape) != expected:
            raise ValueError(f"MemoryState.queries: expected (B, Hm, C, K, D) = {expected}, got "
                             f"{tuple(memory.queries.shape)} (build it with "
                             f"Planner.initial_memory)")


class OracleCyclePlanner:
    """The oracle ``Planner`` behind the planning-cycle protocol (``models.protocol``).

    The state is the planner's ``MemoryState``; ``step`` reads ``inputs.batch`` (GT agents and
    map) and ``inputs.command``.
    """

    perception = Perception.ORACLE

    def __init__(self, model: Planner) -> None:
        if model.cfg.perception != Perception.ORACLE:
            raise ValueError("OracleCyclePlanner: needs an oracle planner (model.perception="
                             f"oracle, got {model.cfg.perception.value})")
        self.model = model
        self.model_config = model.cfg

    def initial_state(self, batch_size: int, device: Device = None) -> MemoryState:
        return self.model.initial_memory(batch_size, device)

    def step(self, inputs: CycleInputs, state: MemoryState) -> tuple[CycleOutput, MemoryState]:
        plan, memory = self.model(inputs.batch, state, inputs.command)
        return CycleOutput(plan=plan, batch=inputs.batch), memory

    def reselect(self, output: CycleOutput, positions: Tensor, command: Tensor
                 ) -> tuple[Tensor, Tensor]:
        plan = output.plan
        return self.model.select(positions, plan.logits, command, output.batch,
                                 plan.agent_increments, plan.agent_logits)
