"""Evaluate selected plans of a split with the MomAD 6 s protocol (SPEC §5), plus aligned TPC.

This module wires the pure metric functions of ``stabledrive.metrics`` to the cache's evaluation
arrays, checks user predictions, and computes the summary written to ``metrics.json``. It holds no
table printing (see ``stabledrive.evaluation.reports``).

Protocol choices, each named here once:

* the horizon (``EvalConfig.horizon_steps``): 12 steps (6 s, MomAD) by default, or fewer (6 steps
  = SparseDrive's 3 s protocol) cut from a longer cache; plans longer than it are cut too;
* evaluated samples: those with a complete GT future over that horizon (``complete_future``),
  so the 3 s set is larger than the 6 s one, in cache order (scene order, time order inside a
  scene); every per-sample rule (static-yaw test, GT-collision exclusion) sees the cut plan;
* L2 and collision per step over the evaluated samples; collision rate = collisions / evaluated
  samples;
* MomAD-compatible TPC: previous *evaluated* sample in global timestamp order over the whole
  evaluated set (upstream sorts the infos by timestamp), no reset at scene boundaries, the
  earliest against an all-zero plan (``tpc_momad``); the cache's scene order plays no part;
* aligned TPC: the continuous predecessor of the same scene moved into the current frame and
  shifted one step (``tpc_aligned``);
* a subset (LT-nuScenes): the planner runs over all frames of the kept scenes, metrics are
  averaged over the scored targets only, and TPC (both styles) over the scored targets whose
  preceding cycle is in the same scene.
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.config import EvalConfig, to_dict
from stabledrive.evaluation.sanity import NO_SANITY_HINT, check_plans
from stabledrive.metrics import (collision_per_step, cumulative_mean, l2_per_step,
                                 momad_cumulative, paper_horizons, tpc_aligned, tpc_momad)
from stabledrive.metrics.aggregate import MOMAD_AVERAGE_HORIZONS_S, STEPS_PER_SECOND

if TYPE_CHECKING:  # the cache imports torch; the CLI's --help must not
    from stabledrive.data.cache import EvalArrays, PlanningCache

STEP_S = 1.0 / STEPS_PER_SECOND

REFERENCE_PLANNERS = ("gt", "constant-velocity", "stationary")


class PredictionError(ValueError):
    """A predictions file that cannot be evaluated; the message says what is wrong."""


@dataclass(frozen=True)
class PerSample:
    """Per-sample metric values of the evaluated samples (N of them, cache order).

    Attributes:
        sample_tokens: (N,) str.
        scene_names: (N,) str.
        l2_m: (N, T) float64 [m].
        collision: (N, T) bool plan collides and the GT trajectory does not.
        gt_collision: (N, T) bool the GT trajectory's box collides (excluded steps).
        tpc_momad_m: (N, T) float64 [m].
        tpc_aligned_m: (N, Ta) float64 [m]; tpc_aligned_mask (N, Ta) bool; Ta = T when the
            plans reach one step past the horizon, else T-1.
        scored: (N,) bool counted in the L2/collision means (all, or a subset's targets).
        tpc_scored: (N,) bool counted in the TPC means.
    """

    sample_tokens: NDArray[np.str_]
    scene_names: NDArray[np.str_]
    l2_m: NDArray[np.float64]
    collision: NDArray[np.bool_]
    gt_collision: NDArray[np.bool_]
    tpc_momad_m: NDArray[np.float64]
    tpc_aligned_m: NDArray[np.float64]
    tpc_aligned_mask: NDArray[np.bool_]
    scored: NDArray[np.bool_]
    tpc_scored: NDArray[np.bool_]


def evaluated_indices(cache: PlanningCache, split_indices: NDArray[np.int64],
                      horizon_steps: int | None = None) -> NDArray[np.int64]:
    """The samples of a split that the protocol evaluates: a complete GT future over the
    horizon (default: the cache's, 12 steps = 6 s)."""
    keep = cache.complete_future(split_indices, horizon_steps)
    if not keep.any():
        steps = horizon_steps or cache.data_config.horizon_steps
        raise PredictionError(f"{cache.root}: no sample of this split has a complete "
                              f"{steps}-step future")
    return split_indices[keep]


def reference_plans(cache: PlanningCache, indices: NDArray[np.int64], name: str
                    ) -> NDArray[np.float64]:
    """Plans (N, T, 2) [m] of a reference planner that needs no training.

    * ``gt``: the GT future (a sanity check: L2 = 0, collision 0);
    * ``constant-velocity``: the displacement from the previous keyframe's lidar origin to the
      current one (in the current frame) repeated h times; zeros without a previous keyframe;
    * ``stationary``: all zeros.
    """
    a = cache.arrays
    T = cache.data_config.horizon_steps
    if name == "gt":
        return a["ego_future_xy"][indices].astype(np.float64)
    if name == "stationary":
        return np.zeros((len(indices), T, 2))
    if name == "constant-velocity":
        has_previous = a["ego_history_mask"][indices, 0]
        step = np.where(has_previous[:, None], -a["ego_history_xy"][indices, 0], 0.0)  # (N, 2)
        return step[:, None, :] * np.arange(1, T + 1)[None, :, None]
    raise PredictionError(f"unknown reference planner {name!r}; known: {REFERENCE_PLANNERS}")


def load_predictions(path: Path, cache: PlanningCache, indices: NDArray[np.int64],
                     horizon_steps: int | None = None, sanity: bool = True
                     ) -> NDArray[np.float64]:
    """Plans (N, Tp, 2) for ``indices`` from a user predictions ``.npz``.

    The file holds ``sample_tokens`` (M,) strings and ``plans`` (M, Tp, 2) floats (selected plan
    positions in each sample's current lidar frame, metres), Tp at least the evaluated horizon
    (default: the cache's); the evaluation cuts longer plans. See :func:`select_plans`; with
    ``sanity`` the plans must also pass :func:`check_plans_against_cache`.
    """
    path = Path(path)
    if not path.is_file():
        raise PredictionError(f"predictions file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            files = set(data.files)
            missing_keys = {"sample_tokens", "plans"} - files
            if missing_keys:
                raise PredictionError(f"{path}: missing array(s) {sorted(missing_keys)} "
                                      f"(has {sorted(files)})")
            tokens = data["sample_tokens"]
            plans = data["plans"]
    except PredictionError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        # np.load: an empty file -> EOFError, a truncated zip -> BadZipFile, a damaged member
        # -> zlib.error or ValueError.
        what = "empty file" if path.stat().st_size == 0 else f"{type(error).__name__}: {error}"
        raise PredictionError(f"{path}: not a readable .npz of plans (truncated or corrupt? "
                              f"{what})") from None
    selected = select_plans(tokens, plans, cache, indices, str(path), horizon_steps)
    if sanity:
        check_plans_against_cache(selected, cache, indices, str(path), horizon_steps)
    return selected


def check_plans_against_cache(plans: NDArray[np.float64], cache: PlanningCache,
                              indices: NDArray[np.int64], source: str,
                              horizon_steps: int | None = None,
                              hint: str = NO_SANITY_HINT) -> None:
    """Refuse plans (N, Tp, 2) of the samples ``indices`` that look like another frame or are
    implausible against the cache's GT over the horizon (``stabledrive.evaluation.sanity``;
    ``hint`` ends the message)."""
    T = horizon_steps or cache.data_config.horizon_steps
    a = cache.arrays
    check_plans(plans, a["ego_future_xy"][indices, :T], a["ego_future_mask"][indices, :T],
                a["sample_token"][indices].astype(str), source, hint)


def select_plans(tokens: NDArray, plans: NDArray, cache: PlanningCache,
                 indices: NDArray[np.int64], source: str, horizon_steps: int | None = None
                 ) -> NDArray[np.float64]:
    """The rows of ``plans`` (M, Tp, 2) named by ``tokens`` (M,) for the samples ``indices``.

    Every evaluated sample must be present exactly once; tokens not in the cache are an error;
    samples of the cache that are not evaluated (no complete future, other split) are ignored.
    Tp must reach the horizon (default: the cache's); ``source`` names the input in errors.
    """
    T = horizon_steps or cache.data_config.horizon_steps
    if tokens.ndim != 1 or tokens.dtype.kind not in "US":
        raise PredictionError(f"{source}: sample_tokens must be a (N,) string array, got "
                              f"{tokens.dtype} {tokens.shape}")
    if plans.ndim != 3 or plans.shape[2] != 2 or len(plans) != len(tokens):
        raise PredictionError(f"{source}: plans must have shape ({len(tokens)}, T, 2), got "
                              f"{plans.shape}")
    if plans.shape[1] < T:
        hint = (f"; evaluate them at {plans.shape[1] // 2} s (`eval --horizon-s "
                f"{plans.shape[1] // 2}`)" if plans.shape[1] >= 6 else "")
        raise PredictionError(f"{source}: plans have {plans.shape[1]} steps, the {T / 2:g} s "
                              f"protocol needs {T}{hint}")
    if plans.dtype.kind not in "fi":
        raise PredictionError(f"{source}: plans must be floats, got {plans.dtype}")
    tokens = tokens.astype(str)
    bad = ~np.isfinite(plans).all(axis=(1, 2))
    if bad.any():
        raise PredictionError(f"{source}: {int(bad.sum())} plan(s) with NaN/inf, e.g. "
                              f"{tokens[bad][:5].tolist()}")
    unique, counts = np.unique(tokens, return_counts=True)
    duplicates = unique[counts > 1]
    if len(duplicates):
        raise PredictionError(f"{source}: {len(duplicates)} duplicate sample token(s), e.g. "
                              f"{duplicates[:5].tolist()}")
    unknown = [t for t in tokens if t not in cache.token_index]
    if unknown:
        raise PredictionError(f"{source}: {len(unknown)} sample token(s) not in cache "
                              f"{cache.root}, e.g. {unknown[:5]}")
    position = {t: i for i, t in enumerate(tokens)}
    wanted = cache.arrays["sample_token"][indices].astype(str)
    missing = [t for t in wanted if t not in position]
    if missing:
        raise PredictionError(f"{source}: {len(missing)} evaluated sample(s) have no plan, e.g. "
                              f"{missing[:5]}")
    return plans[[position[t] for t in wanted]].astype(np.float64)


def compute_per_sample(arrays: EvalArrays, plans: NDArray[np.float64], cfg: EvalConfig,
                       scene_names: NDArray[np.str_], scored: NDArray[np.bool_] | None = None,
                       tpc_needs_predecessor: bool = False) -> PerSample:
    """All per-sample values of the protocol for plans (N, Tp, 2) of ``arrays``' samples.

    The horizon T is ``arrays``' (``gt_xy`` (N, T, 2)); plans must reach it. L2, collision and
    MomAD TPC see the first T steps only (so the static-yaw test and the GT-collision exclusion
    run on the cut plan, as SparseDrive's 3 s evaluator does); the aligned TPC also uses step
    T+1 of the previous plan when the plans have it.
    """
    N, T = arrays.gt_xy.shape[:2]
    if plans.ndim != 3 or plans.shape[0] != N or plans.shape[1] < T or plans.shape[2] != 2:
        raise PredictionError(f"plans: expected shape ({N}, >= {T}, 2), got {plans.shape}")
    full, plans = plans, plans[:, :T]
    l2, _ = l2_per_step(plans, arrays.gt_xy, arrays.gt_mask)
    collision, gt_collision, _ = collision_per_step(
        plans, arrays.gt_xy, arrays.box_offsets, arrays.boxes, arrays.box_num_lidar_pts,
        min_lidar_points=cfg.min_lidar_points, gt_mask=arrays.gt_mask,
        ego_length_m=cfg.ego_length_m, ego_width_m=cfg.ego_width_m,
        forward_shift_m=cfg.forward_shift_m, stationary_threshold_m=cfg.stationary_threshold_m)
    tpc = tpc_momad(plans, arrays.timestamps_us)
    aligned, aligned_mask = tpc_aligned(full[:, :T + 1], arrays.lidar2global, arrays.continuous)
    scored = np.ones(N, dtype=bool) if scored is None else np.asarray(scored, dtype=bool)
    tpc_scored = scored & arrays.continuous if tpc_needs_predecessor else scored.copy()
    return PerSample(arrays.sample_tokens.astype(str), np.asarray(scene_names).astype(str), l2,
                     collision, gt_collision, tpc, aligned, aligned_mask, scored, tpc_scored)


def summarize(per: PerSample) -> dict[str, Any]:
    """Per-step means with the sample count behind each, and both reporting styles."""
    rows, tpc_rows = per.scored, per.tpc_scored
    aligned_rows = per.tpc_aligned_mask & tpc_rows[:, None]

    def mean(values: NDArray, mask: NDArray) -> tuple[list[float], list[int]]:
        counts = mask.sum(axis=0)
        sums = np.where(mask, values, 0).astype(np.float64).sum(axis=0)
        return (np.divide(sums, np.maximum(counts, 1)).tolist(), counts.astype(int).tolist())

    T = per.l2_m.shape[1]
    step_rows = np.broadcast_to(rows[:, None], (len(rows), T))
    l2, l2_n = mean(per.l2_m, step_rows)
    col, col_n = mean(per.collision, step_rows)
    tpc, tpc_n = mean(per.tpc_momad_m, np.broadcast_to(tpc_rows[:, None], per.tpc_momad_m.shape))
    aligned, aligned_n = mean(per.tpc_aligned_m, aligned_rows)
    per_step = {"l2_m": l2, "collision_rate": col, "tpc_momad_m": tpc, "tpc_aligned_m": aligned}
    counts = {"l2_m": l2_n, "collision_rate": col_n, "tpc_momad_m": tpc_n,
              "tpc_aligned_m": aligned_n}
    styles: dict[str, dict[str, Any]] = {"momad_cumulative": {}, "paper_per_horizon": {}}
    for key, values in per_step.items():
        series = np.asarray(values)
        if key == "tpc_aligned_m":
            # Step h of the aligned TPC compares horizon h with the previous plan's h+1: T-1
            # steps from T-step plans (whole seconds 1..5 at 6 s, 1..2 at 3 s), T steps when the
            # plans reach one step further (12-step plans scored at 3 s).
            series = series[: 2 * (len(series) // 2)]
        styles["momad_cumulative"][key] = _momad_or_partial(series)
        styles["paper_per_horizon"][key] = paper_horizons(series)
    return {
        "horizon_steps": T,
        "horizon_s": T * STEP_S,
        "num_samples": int(rows.sum()),
        "num_evaluated_frames": int(len(rows)),
        "num_tpc_samples": int(tpc_rows.sum()),
        "num_tpc_aligned_samples": int(aligned_rows[:, 0].sum()) if aligned_rows.size else 0,
        "num_gt_collision_steps_excluded": int((per.gt_collision & rows[:, None]).sum()),
        "per_step": per_step,
        "per_step_counts": counts,
        "reporting": styles,
        "reporting_notes": {
            "momad_cumulative": "MomAD/ST-P3 style: value at T s = mean of per-step means over "
                                "steps 1..2T; avg = mean of the 1, 2, 3 s values",
            "paper_per_horizon": "StableDrive paper style: per-step mean at each whole second; "
                                 "avg = mean of all whole-second horizons",
            "collision_rate": "fraction of evaluated samples (multiply by 100 for %)",
            "tpc_aligned_m": "ours: previous plan of the same scene moved into the current frame "
                             "and shifted one step; T-1 steps, or T when the plans reach "
                             "step T+1; a MomAD avg needs 3 s of them (else null)",
        },
    }


def _momad_or_partial(series: NDArray[np.float64]) -> dict[str, float | None]:
    """:func:`momad_cumulative`, or its whole seconds with ``avg`` None below 3 s of steps."""
    if len(series) >= STEPS_PER_SECOND * max(MOMAD_AVERAGE_HORIZONS_S):
        return dict(momad_cumulative(series))
    cumulative = cumulative_mean(series)
    seconds = range(1, len(series) // STEPS_PER_SECOND + 1)
    report: dict[str, float | None] = {
        f"{second}s": float(cumulative[second * STEPS_PER_SECOND - 1]) for second in seconds}
    report["avg"] = None
    return report


def evaluate(cache: PlanningCache, indices: NDArray[np.int64], plans: NDArray[np.float64],
             cfg: EvalConfig, scored: NDArray[np.bool_] | None = None,
             tpc_needs_predecessor: bool = False) -> tuple[PerSample, dict[str, Any]]:
    """Evaluate plans (N, Tp >= T, 2) of the evaluated samples ``indices`` over the horizon T =
    ``cfg.horizon_steps``; returns values + summary."""
    arrays = cache.eval_arrays(indices, cfg.horizon_steps)
    per = compute_per_sample(arrays, plans, cfg, cache.arrays["scene_name"][indices], scored,
                             tpc_needs_predecessor)
    summary = summarize(per)
    summary["eval_config"] = to_dict(cfg)
    summary["cache_key"] = cache.manifest["cache_key"]
    return per, summary

