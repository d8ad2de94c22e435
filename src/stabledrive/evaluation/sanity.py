"""Refuse predictions in another frame or with implausible values before they are scored.

A plan in the wrong frame still yields a normal-looking report (x/y swapped: L2 22.5 m instead of
7.25 m), so ``eval`` checks user predictions against the GT of the same samples first:

* plausibility: every position finite and within :data:`MAX_OFFSET_6S_M` of the ego, scaled to
  the horizon; a plan that starts far away but moves by plausible steps is named as global
  coordinates;
* frame: per sample, the plan against the GT and the GT under each frame mistake of
  :data:`FRAME_MISTAKES` (x/y swapped, mirrored, rotated). A sample "looks like" a mistake when
  the mistaken GT is much closer to the plan than the GT itself; a file where most samples
  that can tell the two apart look like the same mistake is refused;
* mirror: per sample, the sign of the plan's lateral (x) and forward (y) offset after
  :data:`SIGN_STEP` steps against the GT's, where both are clearly off zero. A mirrored plan
  that is no close copy of the GT (e.g. one going straight along the GT's first steps) escapes
  the distance test but not this one: a file where nearly all of the samples that can tell
  (:data:`MIRRORED_SHARE` of at least :data:`MIN_SIGN_SAMPLES`) go the other way is refused.
  Laterally, GT turns to both sides must disagree (:data:`MIN_SIDE_SAMPLES` each, most of each
  side): where the GT turns one way only, a planner biased to the other side would look
  mirrored, so such a split decides nothing.

A poor planner is not refused: a plan is only called mistaken when it fits a transformed GT
better by :data:`MATCH_RATIO`, which random, straight or stationary plans do not, and a random
plan's signs agree with the GT's about half the time. The check is vectorised numpy over the
(N, T, 2) arrays: far below 1 % of an evaluation's time. Plans that a stabledrive checkpoint
produced are written in the lidar frame by the runner itself; ``eval --checkpoint`` runs the
check only as a warning (a diverged model is still scored, and shown as such).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Largest |x| or |y| a 6 s plan may reach [m] (33 m/s); scaled linearly to other horizons.
MAX_OFFSET_6S_M = 200.0
#: Largest step between consecutive plan positions (0.5 s) of a plan read as global [m].
MAX_STEP_M = 25.0
#: Farther than this a plan is not global coordinates either (UTM northings are ~1e6 m) [m].
MAX_GLOBAL_M = 1e7
#: A sample tells a mistake apart when the mistaken GT is this far from the GT (mean) [m].
MIN_DISTINGUISHABLE_M = 2.0
#: A sample looks mistaken when its plan is this many times closer to the mistaken GT.
MATCH_RATIO = 0.5
#: Fewer distinguishing samples than this decide nothing.
MIN_SAMPLES = 5
#: The fraction of distinguishing samples that must look mistaken to refuse the file.
MAJORITY = 0.5
#: Frame mistakes as the 2x2 matrix taking the GT's (x, y) to what the plan would hold.
FRAME_MISTAKES: dict[str, NDArray[np.float64]] = {
    "x and y swapped": np.array([[0.0, 1.0], [1.0, 0.0]]),
    "rotated 90 deg clockwise (an x-forward, y-left ego frame such as NAVSIM's?)":
        np.array([[0.0, 1.0], [-1.0, 0.0]]),
    "rotated 90 deg counter-clockwise": np.array([[0.0, -1.0], [1.0, 0.0]]),
    "x mirrored (the upstream evaluators' x-flip applied?)": np.array([[-1.0, 0.0], [0.0, 1.0]]),
    "y mirrored (backward)": np.array([[1.0, 0.0], [0.0, -1.0]]),
    "rotated 180 deg": np.array([[-1.0, 0.0], [0.0, -1.0]]),
    "x and y swapped and negated": np.array([[0.0, -1.0], [-1.0, 0.0]]),
}
#: The step whose offset signs are compared (1 s: the plan has left the ego, noise is small).
SIGN_STEP = 2
#: An offset counts as a side (left/right, forward/backward) beyond this [m].
MIN_SIGN_OFFSET_M = 0.2
#: Fewer samples with both offsets beyond MIN_SIGN_OFFSET_M decide nothing (a random plan's
#: signs match the GT's half the time; 9 of 10 or more by chance: about 1 %).
MIN_SIGN_SAMPLES = 10
#: The share of those samples going the other way that refuses the file.
MIRRORED_SHARE = 0.9
#: Lateral test: samples each side (GT to the left, to the right) must have, and the share of
#: each side that must go the other way (a lateral bias disagrees with one side only).
MIN_SIDE_SAMPLES = 3
MIRRORED_SIDE_SHARE = 0.75
#: The mirror each axis's sign test names (keys of FRAME_MISTAKES): x lateral, y forward.
SIGN_MISTAKES = ("x mirrored (the upstream evaluators' x-flip applied?)", "y mirrored (backward)")
NO_SANITY_HINT = "`stabledrive eval --no-sanity` scores them anyway"
FRAME_HINT = ("plans must be positions in each sample's LIDAR_TOP frame (x right, y forward, "
              "metres)")


class ImplausiblePlansError(ValueError):
    """Predictions that look like another frame or hold implausible values (a user error)."""


def implausible_cause(plans: NDArray[np.float64], horizon_steps: int
                      ) -> tuple[NDArray[np.bool_], str] | None:
    """Samples (N,) bool whose plans (N, T, 2) [m] are non-finite or too far, and the likely
    cause ("global coordinates" when they start far but move by plausible steps); None if all
    are plausible."""
    limit = MAX_OFFSET_6S_M * horizon_steps / 12
    finite = np.isfinite(plans).all(axis=(1, 2))
    far = ~finite | (np.abs(np.where(np.isfinite(plans), plans, 0.0)) > limit).any(axis=(1, 2))
    if not far.any():
        return None
    steps = np.linalg.norm(np.diff(plans[far], axis=1), axis=-1)  # (F, T-1)
    starts = np.linalg.norm(plans[far, 0], axis=-1)  # (F,)
    global_like = np.isfinite(steps).all(axis=1) & (steps <= MAX_STEP_M).all(axis=1) & \
        (starts > limit) & (starts < MAX_GLOBAL_M)
    if global_like.mean() > MAJORITY:
        return far, (f"they start {np.median(starts):.0f} m from the ego and move by plausible "
                     f"steps: global coordinates?")
    if not finite.all():
        return far, "non-finite values (NaN/inf)"
    return far, (f"|x| or |y| beyond {limit:g} m in {horizon_steps / 2:g} s (up to "
                 f"{np.abs(plans[far]).max():.3g} m): not positions in metres?")


def frame_mistake(plans: NDArray[np.float64], gt_xy: NDArray[np.float64],
                  gt_mask: NDArray[np.bool_]) -> tuple[str, int, int] | None:
    """The frame mistake most samples look like: (name, looking like it, able to tell), or None.

    Args:
        plans: (N, T, 2) plan positions [m], the frame to check.
        gt_xy: (N, T, 2) GT positions in each sample's LIDAR_TOP frame [m].
        gt_mask: (N, T) bool valid GT steps.
    """
    weights = gt_mask / np.maximum(gt_mask.sum(axis=1, keepdims=True), 1)  # (N, T)

    def mean_distance(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        return (np.linalg.norm(a - b, axis=-1) * weights).sum(axis=-1)  # (..., N)

    matrices = np.stack(list(FRAME_MISTAKES.values()))  # (M, 2, 2)
    # (M, N, T, 2): x' = A x per point; matmul, not einsum (ten times slower here)
    mistaken = gt_xy[None] @ matrices.transpose(0, 2, 1)[:, None]
    to_gt = mean_distance(plans, gt_xy)  # (N,)
    to_mistaken = mean_distance(plans[None], mistaken)  # (M, N)
    telling = mean_distance(gt_xy[None], mistaken) >= MIN_DISTINGUISHABLE_M  # (M, N)
    looking = telling & (to_mistaken < MATCH_RATIO * to_gt[None])  # (M, N)
    counts, able = looking.sum(axis=1), telling.sum(axis=1)  # (M,)
    share = np.where(able >= MIN_SAMPLES, counts / np.maximum(able, 1), 0.0)
    worst = int(np.argmax(share))
    if share[worst] <= MAJORITY:
        return None
    return list(FRAME_MISTAKES)[worst], int(counts[worst]), int(able[worst])


def mirrored_sign(plans: NDArray[np.float64], gt_xy: NDArray[np.float64],
                  gt_mask: NDArray[np.bool_]) -> tuple[str, int, int] | None:
    """The mirror most samples' offset signs show: (name, going the other way, able to tell),
    or None.

    Args:
        plans: (N, T, 2) plan positions [m], the frame to check.
        gt_xy: (N, T, 2) GT positions in each sample's LIDAR_TOP frame [m].
        gt_mask: (N, T) bool valid GT steps.
    """
    step = min(SIGN_STEP, gt_xy.shape[1]) - 1
    for axis, name in enumerate(SIGN_MISTAKES):
        gt, plan = gt_xy[:, step, axis], plans[:, step, axis]  # (N,)
        telling = gt_mask[:, step] & (np.abs(gt) > MIN_SIGN_OFFSET_M) & \
            (np.abs(plan) > MIN_SIGN_OFFSET_M)
        other_way = telling & (np.sign(gt) != np.sign(plan))
        opposite, able = int(other_way.sum()), int(telling.sum())
        if able < MIN_SIGN_SAMPLES or opposite < MIRRORED_SHARE * able:
            continue
        if axis == 0:  # lateral: both sides must disagree, or it may be a bias
            sides = [telling & (gt < 0), telling & (gt > 0)]  # (N,) each
            if any(side.sum() < MIN_SIDE_SAMPLES or
                   other_way[side].sum() < MIRRORED_SIDE_SHARE * side.sum() for side in sides):
                continue
        return name, opposite, able
    return None


def check_plans(plans: NDArray[np.float64], gt_xy: NDArray[np.float64],
                gt_mask: NDArray[np.bool_], sample_tokens: NDArray[np.str_], source: str,
                hint: str = NO_SANITY_HINT) -> None:
    """Refuse plans (N, Tp >= T, 2) that look like another frame or are implausible against the
    GT ``gt_xy`` (N, T, 2) / ``gt_mask`` (N, T) of the same samples (horizon T).

    Raises:
        ImplausiblePlansError: one line naming ``source``, the likely cause and ``hint`` (by
            default: the flag that scores the file anyway).
    """
    horizon = gt_xy.shape[1]
    plans = plans[:, :horizon]
    implausible = implausible_cause(plans, horizon)
    if implausible is not None:
        rows, cause = implausible
        raise ImplausiblePlansError(
            f"{source}: {int(rows.sum())} of {len(rows)} plans are implausible, e.g. "
            f"{sample_tokens[rows][0]}: {cause}; {FRAME_HINT} ({hint})")
    mistake = frame_mistake(plans, gt_xy, gt_mask)
    if mistake is not None:
        name, looking, able = mistake
        raise ImplausiblePlansError(
            f"{source}: {looking} of {able} samples that can tell look like the GT {name}; "
            f"{FRAME_HINT} ({hint})")
    mirrored = mirrored_sign(plans, gt_xy, gt_mask)
    if mirrored is not None:
        name, opposite, able = mirrored
        axis = "right or left" if name == SIGN_MISTAKES[0] else "forward or backward"
        raise ImplausiblePlansError(
            f"{source}: {opposite} of {able} samples whose GT goes clearly {axis} in the "
            f"first {SIGN_STEP / 2:g} s go the other way in the plan: {name}; {FRAME_HINT} "
            f"({hint})")
