"""K-means anchors for a fresh SparseDrive model, fitted on the GT of given cache samples.

Upstream reads four k-means ``.npy`` files made by ``tools/kmeans/kmeans_{det,map,motion,plan}.py``
(swc-17/SparseDrive) from the training infos; `fit_sparsedrive_anchors` makes the same four
tensors from a planning cache and installs them in a model. What upstream does, per anchor set:

- detection (``kmeans_det``): k-means of the centres (x, y, z) of every annotated box within
  55 m (BEV distance) of the lidar, in each sample's lidar frame; every anchor then gets log
  sizes (1, 1, 1) (boxes e = 2.72 m wide, long and high), sin yaw 1 and cos yaw 0 (heading +y)
  and zero velocity - the same for all anchors, not per cluster.
- map (``kmeans_map``): k-means of the mean vertex of every GT map element (pedestrian crossings,
  dividers and boundaries clipped to the 30 x 60 m ROI, no length filter) of every sample; each
  anchor is a straight 8 m segment along y at its centre: ``num_sample`` points from y - 4 to
  y + 4 m, x fixed.
- motion (``kmeans_motion``): per detection class, k-means of the agents' 12-step future
  positions relative to their current centre, rotated by minus their yaw (each agent's own frame,
  heading +x); only boxes within 55 m with a complete future.
- plan (``kmeans_plan``): per command [right, left, straight], k-means of the ego's future
  lidar-origin positions over the anchor steps, lidar frame, samples with a complete future.

Where ours differs:

- k-means is `stabledrive.models.anchors.kmeans` (k-means++ seeded by ``seed``, deterministic),
  not scikit-learn's; detection and map anchors are sorted by the distance of their centre from
  the lidar origin, so an index keeps its meaning across runs.
- A class (motion) or command (plan) with fewer distinct trajectories than modes keeps them and
  fills the other slots from the k-means over all classes (commands), the rule of
  `stabledrive.models.anchors.compute_anchors` (which fits both, sorting each set's modes by end
  point: second coordinate, then first). Upstream drops such a class, after which its array no
  longer lines up with the classes; on the full training split it never happens.
- The plan command is the cache's (the end point of ``data.horizon_steps`` against
  ``data.command_threshold_m``), the one the model is conditioned on; upstream's is taken at the
  3 s end point.
- A map element's centre is the mean of the map source's vertices (0.5 m apart after
  ``data.map_targets`` joins its chunks), upstream's the mean of the map expansion's raw vertices.
  With the bundled lanes (no pedestrian crossings) only dividers and boundaries exist.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.camera_types import DETECTION_CLASSES, detection_labels
from stabledrive.data.map_expansion import map_source_for_cache
from stabledrive.data.map_targets import ScenePolylines, clipped_pieces, scene_polylines
from stabledrive.data.maps import MapSource
from stabledrive.models.anchors import compute_anchors, kmeans
from stabledrive.models.sparsedrive.detection_blocks import BOX_DIMS, COS_YAW, SIN_YAW, W, H

if TYPE_CHECKING:
    from stabledrive.data.cache import PlanningCache
    from stabledrive.models.sparsedrive.model import SparseDrive

__all__ = ["DETECTION_RANGE_M", "MAP_ROI_M", "SPARSEDRIVE_MAP_KINDS", "agent_frame_futures",
           "box_centres", "detection_anchors", "fit_sparsedrive_anchors", "map_anchors",
           "map_element_centres"]

#: Boxes farther than this from the lidar (BEV) are left out of the detection and motion
#: k-means [m] (upstream ``DIS_THRESH``).
DETECTION_RANGE_M = 55.0
#: Every detection anchor's log sizes, and its (sin yaw, cos yaw) (upstream ``kmeans_det``).
ANCHOR_LOG_SIZE = 1.0
ANCHOR_SIN_COS_YAW = (1.0, 0.0)
#: The map GT's ROI (x, y) extent centred on the lidar [m] (upstream ``roi_size``).
MAP_ROI_M = (30.0, 60.0)
#: Length of the straight segment each map anchor starts as, along y [m].
MAP_ANCHOR_LENGTH_M = 8.0
#: The ``MapSource`` kinds that make upstream's map classes ped_crossing, divider (lane and road
#: dividers) and boundary.
SPARSEDRIVE_MAP_KINDS = ("ped_crossing", "lane_divider", "road_divider", "road_boundary")


def box_centres(cache: PlanningCache, indices: NDArray[np.int64],
                range_m: float = DETECTION_RANGE_M) -> NDArray[np.float64]:
    """Centres of every annotated box (any category) of the samples within ``range_m`` (BEV).

    Returns:
        (M, 3) float64 x, y, z [m], each in its sample's lidar frame.
    """
    rows = _agent_rows(cache, indices)
    a = cache.arrays
    centres = np.column_stack([a["agent_xy"][rows], a["agent_z"][rows]]).astype(np.float64)
    return centres[np.linalg.norm(centres[:, :2], axis=1) < range_m]


def detection_anchors(centres: NDArray[np.floating], num_anchor: int, seed: int) -> Tensor:
    """Detection anchors: k-means of box centres, upstream's fixed sizes, yaw and velocity.

    Args:
        centres: (M, 3) box centres [m] (`box_centres`), at least ``num_anchor`` distinct.
        num_anchor: A.
        seed: the k-means++ seed.

    Returns:
        (A, 11) float32 anchors (``detection_blocks`` layout), sorted by BEV distance.
    """
    points = np.asarray(centres, dtype=np.float64)
    distinct = len(np.unique(points, axis=0))
    if distinct < num_anchor:
        raise ValueError(f"detection anchors: {num_anchor} anchors (sparsedrive.det.num_anchor) "
                         f"need as many distinct GT box centres within {DETECTION_RANGE_M} m, "
                         f"the samples have {distinct}")
    clusters = _sorted_by_distance(kmeans(points, num_anchor, seed))
    anchors = np.zeros((num_anchor, BOX_DIMS))
    anchors[:, :3] = clusters
    anchors[:, W:H + 1] = ANCHOR_LOG_SIZE
    anchors[:, [SIN_YAW, COS_YAW]] = ANCHOR_SIN_COS_YAW
    return torch.from_numpy(anchors).to(torch.float32)


def map_element_centres(cache: PlanningCache, indices: NDArray[np.int64], source: MapSource,
                        kinds: Sequence[str] = SPARSEDRIVE_MAP_KINDS) -> NDArray[np.float64]:
    """The mean vertex of every map element piece inside each sample's ROI (`MAP_ROI_M`).

    Args:
        cache, indices: the samples.
        source: their scenes' map.
        kinds: ``MapSource`` kinds to take (``data.maps.POLYLINE_KINDS`` names).

    Returns:
        (G, 2) float64 BEV centres [m], each in its sample's lidar frame.
    """
    scenes: dict[str, ScenePolylines] = {}
    centres: list[NDArray[np.float64]] = []
    for index in np.asarray(indices, dtype=np.int64):
        scene = str(cache.arrays["scene_name"][index])
        if scene not in scenes:
            scenes[scene] = scene_polylines(source, scene)
        if not scenes[scene].lines:
            continue
        pieces, _ = clipped_pieces(scenes[scene], cache.arrays["lidar2global"][index], kinds,
                                   MAP_ROI_M, min_length_m=0.0)
        centres.extend(piece.mean(axis=0) for piece in pieces)
    return np.asarray(centres, dtype=np.float64).reshape(-1, 2)


def map_anchors(centres: NDArray[np.floating], num_anchor: int, num_sample: int,
                seed: int) -> Tensor:
    """Map anchors: straight `MAP_ANCHOR_LENGTH_M` segments along y at k-means centres.

    Args:
        centres: (G, 2) map element centres [m] (`map_element_centres`).
        num_anchor: A. num_sample: N points per anchor.
        seed: the k-means++ seed.

    Returns:
        (A, N * 2) float32 polylines, points (x, y) flattened point-major, sorted by the
        distance of their centre from the lidar origin.
    """
    points = np.asarray(centres, dtype=np.float64)
    distinct = len(np.unique(points, axis=0))
    if distinct < num_anchor:
        raise ValueError(f"map anchors: {num_anchor} anchors (sparsedrive.map.num_anchor) need "
                         f"as many distinct GT map element centres, the samples have "
                         f"{distinct}")
    clusters = _sorted_by_distance(kmeans(points, num_anchor, seed))
    along = np.linspace(-0.5 * MAP_ANCHOR_LENGTH_M, 0.5 * MAP_ANCHOR_LENGTH_M, num_sample)
    offsets = np.stack([np.zeros(num_sample), along], axis=-1)  # (N, 2)
    polylines = clusters[:, None, :] + offsets[None]  # (A, N, 2)
    return torch.from_numpy(polylines.reshape(num_anchor, num_sample * 2)).to(torch.float32)


def agent_frame_futures(cache: PlanningCache, indices: NDArray[np.int64], steps: int,
                        range_m: float = DETECTION_RANGE_M
                        ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Future trajectories of the detection-class agents, each in its own frame.

    Agents of the ten detection classes within ``range_m`` (BEV) whose first ``steps`` future
    positions all exist.

    Returns:
        trajectories: (M, steps, 2) float64 future centres minus the current one, rotated by
            minus the agent's yaw: x along its heading, y to its left [m].
        labels: (M,) int64 index into ``DETECTION_CLASSES``.
    """
    horizon = cache.arrays["agent_future_xy"].shape[1]
    if not 1 <= steps <= horizon:
        raise ValueError(f"motion anchors: {steps} steps (sparsedrive.motion.agent_steps) do "
                         f"not fit the cache's {horizon}-step agent futures "
                         "(data.horizon_steps)")
    a = cache.arrays
    rows = _agent_rows(cache, indices)
    labels, is_class = detection_labels(a["agent_category"][rows])
    keep = (is_class & a["agent_future_mask"][rows, :steps].all(axis=1)
            & (np.linalg.norm(a["agent_xy"][rows], axis=1) < range_m))
    rows, labels = rows[keep], labels[keep]
    relative = a["agent_future_xy"][rows, :steps] - a["agent_xy"][rows][:, None]  # (M, T, 2)
    cos = np.cos(a["agent_yaw"][rows])[:, None]
    sin = np.sin(a["agent_yaw"][rows])[:, None]
    along = cos * relative[..., 0] + sin * relative[..., 1]
    left = -sin * relative[..., 0] + cos * relative[..., 1]
    return np.stack([along, left], axis=-1).astype(np.float64), labels.astype(np.int64)


def fit_sparsedrive_anchors(model: SparseDrive, cache: PlanningCache, indices: NDArray[np.int64],
                            seed: int, map_source: MapSource | None = None,
                            map_kinds: Sequence[str] = SPARSEDRIVE_MAP_KINDS) -> dict[str, str]:
    """Install k-means anchors fitted on the GT of ``indices`` in ``model``, in place.

    Sets ``head.det_head.instance_bank.anchor`` (A, 11), ``head.map_head.instance_bank.anchor``
    (A, N * 2) and, with a motion-planning head, its ``motion_anchor`` (classes, Km, Ta, 2) and
    ``plan_anchor`` (C, K, steps, 2) (`MotionPlanningHead.set_anchors`), as the module docstring
    says. The same inputs and seed give bit-identical anchors.

    Args:
        model: a SparseDrive model (any sizes; stage 1 has no motion / plan anchors).
        cache: the planning cache of the samples.
        indices: (S,) sample indices to fit on (the training split).
        seed: the k-means++ seed of every set.
        map_source: the scenes' map (default: the cache's, ``map_source_for_cache``).
        map_kinds: the map kinds the map head learns (default: upstream's classes).

    Returns:
        One line per anchor set (``detection``, ``map``, ``motion``, ``plan``) saying what it
        was fitted on, for the run record.

    Raises:
        ValueError: fewer distinct GT elements than anchors or modes (names the setting), or
            more anchor steps than the cache's horizon.
    """
    config = model.config
    samples = np.asarray(indices, dtype=np.int64)
    descriptions: dict[str, str] = {}

    centres = box_centres(cache, samples)
    _copy(model.head.det_head.instance_bank.anchor,
          detection_anchors(centres, config.det.num_anchor, seed))
    descriptions["detection"] = (
        f"{config.det.num_anchor} k-means centres (seed {seed}) of {len(centres)} GT box centres "
        f"within {DETECTION_RANGE_M:g} m of {len(samples)} samples; log sizes "
        f"{ANCHOR_LOG_SIZE:g}, sin yaw {ANCHOR_SIN_COS_YAW[0]:g}, cos yaw "
        f"{ANCHOR_SIN_COS_YAW[1]:g}, zero velocity (kmeans_det)")

    source = map_source_for_cache(cache) if map_source is None else map_source
    element_centres = map_element_centres(cache, samples, source, map_kinds)
    _copy(model.head.map_head.instance_bank.anchor,
          map_anchors(element_centres, config.map.num_anchor, config.map.num_sample, seed))
    descriptions["map"] = (
        f"{config.map.num_anchor} {MAP_ANCHOR_LENGTH_M:g} m segments along y at k-means centres "
        f"(seed {seed}) of {len(element_centres)} GT map element centres "
        f"({', '.join(map_kinds)}) of {len(samples)} samples (kmeans_map)")

    if not hasattr(model.head, "motion_plan_head"):
        return descriptions
    motion = config.motion
    trajectories, labels = agent_frame_futures(cache, samples, motion.agent_steps)
    counts = np.bincount(labels, minlength=motion.num_agent_classes)
    motion_anchor = compute_anchors(trajectories, labels, motion.agent_modes, seed,
                                    motion.num_agent_classes)
    ego = samples[cache.complete_future(samples, motion.plan_anchor_steps)]
    plan_anchor = compute_anchors(cache.arrays["ego_future_xy"][ego, :motion.plan_anchor_steps],
                                  cache.arrays["command"][ego].astype(np.int64),
                                  motion.ego_modes, seed, motion.num_commands)
    model.head.motion_plan_head.set_anchors(motion_anchor, plan_anchor)
    filled = [f"{DETECTION_CLASSES[c] if c < len(DETECTION_CLASSES) else c} ({counts[c]})"
              for c in range(motion.num_agent_classes)
              if len(np.unique(trajectories[labels == c].reshape(-1, motion.agent_steps * 2),
                               axis=0)) < motion.agent_modes]
    descriptions["motion"] = (
        f"{motion.agent_modes} k-means modes (seed {seed}) per class of {len(labels)} GT agent "
        f"futures ({motion.agent_steps} steps, agent frame, within {DETECTION_RANGE_M:g} m); "
        f"filled from all classes: {', '.join(filled) or 'none'} (kmeans_motion)")
    commands = np.bincount(cache.arrays["command"][ego], minlength=motion.num_commands)
    descriptions["plan"] = (
        f"{motion.ego_modes} k-means modes (seed {seed}) per command of {len(ego)} complete GT "
        f"ego futures ({motion.plan_anchor_steps} steps, lidar frame; right/left/straight "
        f"{'/'.join(str(int(n)) for n in commands)}) (kmeans_plan)")
    return descriptions


def _agent_rows(cache: PlanningCache, indices: NDArray[np.int64]) -> NDArray[np.int64]:
    """The cache's agent rows of the given samples, in sample order."""
    offsets = cache.offsets["agent_counts"]
    rows = [np.arange(offsets[i], offsets[i + 1]) for i in np.asarray(indices, dtype=np.int64)]
    return np.concatenate(rows + [np.zeros(0, dtype=np.int64)]).astype(np.int64)


def _sorted_by_distance(centres: NDArray[np.float64]) -> NDArray[np.float64]:
    """(A, F) cluster centres ordered by the BEV distance of (x, y) from the origin."""
    return centres[np.argsort(np.linalg.norm(centres[:, :2], axis=1), kind="stable")]


def _copy(parameter: Tensor, value: Tensor) -> None:
    """``value`` into an anchor parameter of the same shape (under no_grad)."""
    if tuple(parameter.shape) != tuple(value.shape):
        raise ValueError(f"anchor shape {tuple(value.shape)} does not fit the model's "
                         f"{tuple(parameter.shape)}")
    with torch.no_grad():
        parameter.copy_(value.to(parameter.dtype))
