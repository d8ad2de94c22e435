"""The evaluation protocol (SPEC §5), LT-nuScenes curation (SPEC §6) and the budgets of
``stabledrive reproduce``."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EvalConfig:
    """The MomAD 6 s evaluation protocol (SPEC §5); ``horizon_steps`` 6 = SparseDrive's 3 s."""

    horizon_steps: int = 12
    ego_length_m: float = 4.084
    ego_width_m: float = 1.85
    forward_shift_m: float = 0.5
    stationary_threshold_m: float = 0.5
    min_lidar_points: int = 1


@dataclass(frozen=True)
class LTConfig:
    """LT-nuScenes curation thresholds (SPEC §6), paper values by default.

    Two fields are ours (the paper names no value): ``reversal_max_gap_s``, the longest
    cruising stretch allowed between the two sustained runs of an acceleration<->deceleration
    reversal [s]; ``stop_restart_min_s``, how long the new speed state of a stop or restart must
    hold within the horizon [s] (0.5 s = one step: the paper's unqualified stop/restart).
    """

    step_s: float = 0.5
    stationary_speed_mps: float = 0.5
    accel_threshold_mps2: float = 0.5
    sustained_s: float = 1.0
    turn_heading_deg: float = 15.0
    turn_min_displacement_m: float = 2.0
    lane_change_lateral_m: float = 1.5
    lane_change_min_forward_m: float = 5.0
    early_onset_s: tuple[float, float] = (0.5, 2.0)
    middle_onset_s: tuple[float, float] = (2.5, 3.5)
    far_onset_s: tuple[float, float] = (4.0, 6.0)
    reversal_max_gap_s: float = 0.5
    stop_restart_min_s: float = 0.5


@dataclass(frozen=True)
class ReproduceConfig:
    """Step budgets and scope of ``stabledrive reproduce`` (the full protocol, SPEC §4).

    Attributes:
        base_steps: optimiser steps of the base planner (no memory, from scratch).
        smm_init_steps: steps of the SMM initialisation theta_init, trained from the base; T0
            and T1 of every history length start from it (0 = the untrained initialisation,
            base weights plus a fresh memory: a shortcut the reports label as such).
        branch_steps: the matched budget B of every branch from theta_init / the base (SMM-only
            T0, SMM+MSTS T1, no-memory, momentum; per history length).
        history_frames: the history lengths n whose full pipeline (SMM-init -> T0, T1 ->
            retire -> midpoint) every fold trains: the history study (paper Table VIII). The
            first is 1, the main pipeline, then any of 2, 4; (1,) trains the main pipeline
            alone (no study, no ``history_length`` table). A camera run trains n = 1 only.
        seeds: extra training seeds of the seed study (empty = none): the main fold's n = 1
            variants (`reproduce.seed_spread.SEED_VARIANTS`) are trained again from scratch with
            ``train.seed`` = each of them, and ``tables/seed_spread`` reports the spread over
            all seeds (``train.seed`` first) beside the scene-bootstrap intervals.
        cv_folds: scene-level cross-validation folds over all scenes (0 = none).
        cv_base_steps, cv_smm_init_steps, cv_branch_steps: the budgets inside each fold.
        alphas: the merge coefficients of the analysis-only alpha sweep (the deployed alpha
            stays ``midpoint_alpha``).
        midpoint_alpha: the fixed midpoint coefficient, decided before evaluation.
        train_split, eval_split: the main comparison's splits.
        cost_repeats: timed cycles per variant in the inference-cost report.
        bootstrap_resamples, bootstrap_seed: the paired scene bootstrap of the tables'
            differences (seeded, so reruns give the same intervals).
        perception_steps: camera planner only (``model.perception=camera``): steps of the
            perception stage (detector + map head) the camera base starts from (0 = the base
            trains its front end from scratch). The SparseDrive planner has no such stage.
        init_from: SparseDrive planner only (``perception.architecture=sparsedrive``): the
            checkpoint its base stage starts from (``ckpt import --from sparsedrive`` of the
            official Stage-2 file; ``reproduce --init-from``); empty = from scratch, anchors
            fitted on the fold's training scenes.
    """

    base_steps: int = 400
    smm_init_steps: int = 200
    branch_steps: int = 300
    history_frames: tuple[int, ...] = (1, 2, 4)
    seeds: tuple[int, ...] = ()
    cv_folds: int = 5
    cv_base_steps: int = 300
    cv_smm_init_steps: int = 100
    cv_branch_steps: int = 200
    alphas: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    midpoint_alpha: float = 0.5
    train_split: str = "mini_train"
    eval_split: str = "mini_val"
    cost_repeats: int = 50
    bootstrap_resamples: int = 2000
    bootstrap_seed: int = 0
    perception_steps: int = 0
    init_from: str = ""

    def __post_init__(self) -> None:
        if not 0.0 <= self.midpoint_alpha <= 1.0:
            raise ValueError(f"ReproduceConfig.midpoint_alpha must be in [0, 1] "
                             f"(got {self.midpoint_alpha})")
        frames = tuple(self.history_frames)
        if frames not in ((1,), (1, 2), (1, 4), (1, 2, 4)):
            raise ValueError(f"ReproduceConfig.history_frames must be 1 (the main pipeline) "
                             f"followed by any of the tables' history lengths 2, 4 in order: "
                             f"[1], [1, 2], [1, 4] or [1, 2, 4] (got {list(frames)})")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"ReproduceConfig.seeds must not repeat a seed (got "
                             f"{list(self.seeds)})")
        if self.cv_folds == 1 or self.cv_folds < 0:
            raise ValueError(f"ReproduceConfig.cv_folds must be 0 or >= 2 (got {self.cv_folds})")
        if self.smm_init_steps < 0 or self.cv_smm_init_steps < 0:
            raise ValueError("ReproduceConfig.smm_init_steps and cv_smm_init_steps must be >= 0 "
                             f"(got {self.smm_init_steps}, {self.cv_smm_init_steps})")
        if self.bootstrap_resamples < 1:
            raise ValueError(f"ReproduceConfig.bootstrap_resamples must be >= 1 "
                             f"(got {self.bootstrap_resamples})")
        if self.perception_steps < 0:
            raise ValueError(f"ReproduceConfig.perception_steps must be >= 0 "
                             f"(got {self.perception_steps})")
