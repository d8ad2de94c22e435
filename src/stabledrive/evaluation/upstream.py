"""Selected plans from SparseDrive / MomAD result pickles, named by their infos pickle's tokens.

What the upstream files hold (SparseDrive ``swc-17/SparseDrive`` at ec0225d; MomAD
``modaxiansheng/MomAD`` at 4023721, whose ``open_loop/`` test path is the same code):

* **results** (``tools/test.py --out``, L283-285, and ``<work_dir>/results.pkl`` written by the
  dataset's ``evaluate``, L830-833; both ``mmcv.dump``, i.e. pickle protocol 2): a list with one
  entry per dataset sample, in dataset order. Entry i is ``{"img_bbox": {...}}``
  (``SparseDrive.simple_test``, L114-120) and its ``"final_planning"`` is a float tensor (T, 2)
  (``HierarchicalPlanningDecoder.decode``, L123-151): the best-scored mode of the GT command's
  branch, cumulative positions of the LIDAR_TOP origin at 0.5 s steps in the sample's LIDAR_TOP
  frame (x right, y forward, metres). T is the config's ``ego_fut_ts``: 6 for SparseDrive's
  configs and MomAD's 3 s ones, 12 for MomAD's ``*_6s`` configs. A multi-GPU run with mask
  results returns ``{"bbox_results": [...], ...}`` instead (``custom_multi_gpu_test``,
  L117-119); its list is used.
* **infos** (``tools/data_converter/nuscenes_converter*.py``, ``create_nuscenes_infos``
  L135-152): ``{"infos": [...], "metadata": {"version": ...}}``, one dict per sample in
  ``nusc.sample`` order with ``token``, ``timestamp`` [µs], ``gt_ego_fut_trajs`` (Tg, 2)
  per-step increments in the LIDAR_TOP frame and ``gt_ego_fut_masks`` (Tg,) (L364-409). The
  dataset sorts them by ``timestamp`` (``NuScenes3DDataset.load_annotations``, L280-287): that
  sorted list is the order of the results.
* **the x-flip**: the planning evaluators negate x of the plan and of the GT in place
  (``planning_eval*.py`` ``update``) and negate it back before the collision test
  (``evaluate_coll``). Both run after the results were written (``evaluate`` dumps first; so does
  ``tools/test.py``), so the files hold the un-flipped LIDAR_TOP frame and are read as they are.

The two formats share this structure; ``--format`` names the producer (recorded in reports).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.evaluation.safe_pickle import load_restricted
from stabledrive.outputs import open_output

if TYPE_CHECKING:  # torch (and the cache) load when results are read, not for the CLI's --help
    from stabledrive.data.cache import PlanningCache

UPSTREAM_FORMATS = ("sparsedrive", "momad")
#: Largest disagreement between an infos GT future and the cache's before the frames are called
#: different [m]; both come from the same poses, so they agree to float32 rounding.
GT_AGREEMENT_TOLERANCE_M = 0.01


class UpstreamFormatError(ValueError):
    """An upstream results/infos file that cannot be read as such; the message says why."""


@dataclass(frozen=True)
class UpstreamInfos:
    """The samples of an infos pickle, in dataset order (sorted by timestamp).

    Attributes:
        sample_tokens: (N,) str.
        timestamps_us: (N,) int64 [µs].
        gt_xy: (N, Tg, 2) float64 GT future positions (cumulative ``gt_ego_fut_trajs``) in each
            sample's LIDAR_TOP frame [m]; None when the infos carry no GT (a test split).
        gt_mask: (N, Tg) bool valid GT steps; None with gt_xy.
    """

    sample_tokens: NDArray[np.str_]
    timestamps_us: NDArray[np.int64]
    gt_xy: NDArray[np.float64] | None
    gt_mask: NDArray[np.bool_] | None


@dataclass(frozen=True)
class UpstreamPlans:
    """Selected plans of an upstream results pickle, named by sample token.

    Attributes:
        sample_tokens: (N,) str, dataset order.
        plans: (N, T, 2) float64 plan positions in each sample's LIDAR_TOP frame [m]
            (x right, y forward), T = the producing model's ``ego_fut_ts``.
        infos: the infos they were named by.
        source_format: "sparsedrive" or "momad".
    """

    sample_tokens: NDArray[np.str_]
    plans: NDArray[np.float64]
    infos: UpstreamInfos
    source_format: str


def read_infos(path: str | Path) -> UpstreamInfos:
    """The samples of an upstream infos pickle, sorted by timestamp as the dataset sorts them."""
    path = Path(path)
    data = load_restricted(path)
    if not isinstance(data, dict) or not isinstance(data.get("infos"), list):
        raise UpstreamFormatError(f"{path}: not an infos pickle (expected a dict with an "
                                  f"'infos' list, got {_describe(data)})")
    infos = data["infos"]
    if not infos:
        raise UpstreamFormatError(f"{path}: 'infos' is empty")
    for i, info in enumerate(infos):
        if not isinstance(info, dict) or not isinstance(info.get("token"), str) or \
                not isinstance(info.get("timestamp"), (int, np.integer)):
            raise UpstreamFormatError(f"{path}: infos[{i}] lacks a str 'token' and an int "
                                      f"'timestamp' (got {_describe(info)})")
    # Python's sort is stable, as the upstream ``sorted`` call.
    ordered = sorted(infos, key=lambda info: int(info["timestamp"]))
    tokens = np.asarray([info["token"] for info in ordered], dtype=str)
    unique, counts = np.unique(tokens, return_counts=True)
    if (counts > 1).any():
        raise UpstreamFormatError(f"{path}: duplicate sample token(s) "
                                  f"{unique[counts > 1][:5].tolist()}")
    timestamps = np.asarray([int(info["timestamp"]) for info in ordered], dtype=np.int64)
    gt_xy, gt_mask = _infos_gt(path, ordered)
    return UpstreamInfos(tokens, timestamps, gt_xy, gt_mask)


def _infos_gt(path: Path, ordered: list[dict[str, Any]]
              ) -> tuple[NDArray[np.float64] | None, NDArray[np.bool_] | None]:
    if not all("gt_ego_fut_trajs" in info and "gt_ego_fut_masks" in info for info in ordered):
        return None, None
    try:
        increments = np.stack([np.asarray(info["gt_ego_fut_trajs"], dtype=np.float64)
                               for info in ordered])
        mask = np.stack([np.asarray(info["gt_ego_fut_masks"]) > 0 for info in ordered])
    except ValueError as error:
        raise UpstreamFormatError(f"{path}: gt_ego_fut_trajs/gt_ego_fut_masks differ in shape "
                                  f"between samples ({error})") from None
    if increments.ndim != 3 or increments.shape[2] != 2 or mask.shape != increments.shape[:2]:
        raise UpstreamFormatError(f"{path}: gt_ego_fut_trajs must be (Tg, 2) and "
                                  f"gt_ego_fut_masks (Tg,), got {increments.shape[1:]} and "
                                  f"{mask.shape[1:]}")
    return np.cumsum(increments, axis=1), mask


def read_final_plans(path: str | Path, num_samples: int) -> NDArray[np.float64]:
    """``final_planning`` of every entry of an upstream results pickle -> (N, T, 2) float64."""
    import torch

    path = Path(path)
    results = load_restricted(path)
    if isinstance(results, dict) and isinstance(results.get("bbox_results"), list):
        results = results["bbox_results"]
    if not isinstance(results, (list, tuple)):
        raise UpstreamFormatError(f"{path}: not a results pickle (expected a list with one "
                                  f"dict per sample, got {_describe(results)})")
    if len(results) != num_samples:
        raise UpstreamFormatError(
            f"{path}: {len(results)} result entries but the infos name {num_samples} samples; "
            f"the results must come from a test run over exactly these infos (the config's "
            f"ann_file, load_interval 1)")
    plans: list[NDArray[np.float64]] = []
    for i, entry in enumerate(results):
        planning = entry.get("img_bbox") if isinstance(entry, dict) else None
        if not isinstance(planning, dict) or "final_planning" not in planning:
            keys = sorted(planning) if isinstance(planning, dict) else _describe(entry)
            raise UpstreamFormatError(f"{path}: entry {i} has no ['img_bbox']['final_planning'] "
                                      f"(has {keys}); was the model run with the motion/"
                                      f"planning head?")
        plan = planning["final_planning"]
        if isinstance(plan, torch.Tensor):
            plan = plan.detach().cpu().double().numpy()
        plan = np.asarray(plan)
        if plan.ndim != 2 or plan.shape[1] != 2 or plan.dtype.kind not in "fiu":
            raise UpstreamFormatError(f"{path}: entry {i} final_planning must be a (T, 2) "
                                      f"float array, got {plan.dtype} {plan.shape}")
        if plans and plan.shape != plans[0].shape:
            raise UpstreamFormatError(f"{path}: entry {i} final_planning has shape "
                                      f"{plan.shape}, entry 0 {plans[0].shape}")
        plans.append(plan.astype(np.float64))
    stacked = np.stack(plans)
    bad = ~np.isfinite(stacked).all(axis=(1, 2))
    if bad.any():
        raise UpstreamFormatError(f"{path}: {int(bad.sum())} final_planning entries with "
                                  f"NaN/inf, e.g. entry {int(np.flatnonzero(bad)[0])}")
    return stacked


def load_upstream_plans(results: str | Path, infos: str | Path, source_format: str
                        ) -> UpstreamPlans:
    """Plans of a SparseDrive/MomAD results pickle, named by the tokens of its infos pickle."""
    if source_format not in UPSTREAM_FORMATS:
        raise UpstreamFormatError(f"unknown upstream format {source_format!r}; known: "
                                  f"{list(UPSTREAM_FORMATS)}")
    read = read_infos(infos)
    plans = read_final_plans(results, len(read.sample_tokens))
    return UpstreamPlans(read.sample_tokens, plans, read, source_format)


def check_against_cache(upstream: UpstreamPlans, cache: PlanningCache) -> None:
    """Refuse infos whose GT futures disagree with the cache's: another frame or dataroot.

    Compares, for the tokens both hold, the GT positions over the steps both have (the infos'
    ``gt_ego_fut_trajs`` and the cache's ``ego_future_xy``, each valid step of both). Tokens the
    cache lacks are left to the caller (``select_plans`` names them). Infos without GT pass.
    """
    infos = upstream.infos
    if infos.gt_xy is None or infos.gt_mask is None:
        return
    rows = [(i, cache.token_index[t]) for i, t in enumerate(infos.sample_tokens.tolist())
            if t in cache.token_index]
    if not rows:
        return
    ours, theirs = (np.asarray(r, dtype=np.int64) for r in zip(*rows))
    steps = min(cache.data_config.horizon_steps, infos.gt_xy.shape[1])
    both = cache.arrays["ego_future_mask"][theirs, :steps] & infos.gt_mask[ours, :steps]
    gap = np.abs(cache.arrays["ego_future_xy"][theirs, :steps] - infos.gt_xy[ours, :steps])
    gap = np.where(both[..., None], gap, 0.0).max(axis=(1, 2))  # (R,) per sample
    worst = int(np.argmax(gap))
    if gap[worst] > GT_AGREEMENT_TOLERANCE_M:
        raise UpstreamFormatError(
            f"the infos' GT futures disagree with the cache's by up to {gap[worst]:.3f} m "
            f"(sample {infos.sample_tokens[ours[worst]]}): not built from the same nuScenes "
            f"data in the LIDAR_TOP frame, so these plans cannot be scored against this cache")


def check_upstream_plans(upstream: UpstreamPlans, source: str,
                         cache: PlanningCache | None = None) -> str:
    """The frame and plausibility check (`evaluation.sanity.check_plans`) of upstream plans
    against the GT their infos carry (over the steps both have), or, for infos without GT,
    against ``cache``'s GT of the tokens it holds. Returns what was checked, for the caller's
    message.

    Raises:
        ImplausiblePlansError: the plans look like another frame or hold implausible values
            (one line naming ``source``).
    """
    from stabledrive.evaluation.sanity import check_plans

    infos = upstream.infos
    if infos.gt_xy is not None and infos.gt_mask is not None:
        steps = min(upstream.plans.shape[1], infos.gt_xy.shape[1])
        check_plans(upstream.plans[:, :steps], infos.gt_xy[:, :steps], infos.gt_mask[:, :steps],
                    upstream.sample_tokens, source)
        return f"frame check passed against the infos' GT ({steps} steps)"
    if cache is None:
        return "frame check skipped: the infos carry no GT futures (give --cache)"
    rows = np.asarray([t in cache.token_index for t in upstream.sample_tokens.tolist()])
    if not rows.any():
        return "frame check skipped: no sample of the infos is in the cache"
    indices = cache.indices_of_tokens(upstream.sample_tokens[rows].tolist())
    steps = min(upstream.plans.shape[1], cache.data_config.horizon_steps)
    check_plans(upstream.plans[rows, :steps], cache.arrays["ego_future_xy"][indices, :steps],
                cache.arrays["ego_future_mask"][indices, :steps], upstream.sample_tokens[rows],
                source)
    return f"frame check passed against the cache's GT ({steps} steps)"


def write_plans_npz(path: str | Path, sample_tokens: NDArray[np.str_],
                    plans: NDArray[np.float64]) -> Path:
    """Write ``sample_tokens`` (N,) and ``plans`` (N, T, 2) as the predictions .npz ``eval``
    reads, through `stabledrive.outputs.open_output`."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: the plans file must end in .npz")
    with open_output(path, "wb") as handle:
        np.savez(handle, sample_tokens=np.asarray(sample_tokens, dtype=str),
                 plans=np.asarray(plans, dtype=np.float64))
    return path


def _describe(value: object) -> str:
    if isinstance(value, dict):
        return f"a dict with keys {sorted(map(str, value))[:8]}"
    return type(value).__name__
