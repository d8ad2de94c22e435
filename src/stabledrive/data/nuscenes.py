"""nuScenes adapter: official tables (read by ``nuscenes-devkit``) -> 6 s planning records.

Every record is expressed in the sample's current LIDAR_TOP frame (x right, y forward, metres),
exactly as SPEC §2 defines:

* lidar pose ``global_from_lidar = global_from_ego @ ego_from_lidar``;
* GT ego future: the lidar origins of the next T keyframes of the scene, with a mask; past the
  scene end the last pose repeats (increment 0, mask 0); the command comes from the x of the last
  padded position ([right, left, straight], threshold 2 m);
* ego history: the lidar origins of up to Hh previous keyframes of the scene;
* agents: every annotation of the sample (category, l/w/h, yaw, backward-difference velocity,
  past centres) and, as training targets only, their future centres;
* future GT boxes: for step h, the boxes of the sample h keyframes ahead in its own lidar frame
  (devkit convention), moved into the current frame (centre by the full transform, yaw by the
  2x2 block), with their lidar-point counts — evaluation input only;
* map polyline chunks near the ego from a ``MapSource``.

The devkit is imported lazily, so nothing else in the package needs it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from numpy.typing import NDArray

from stabledrive.config import DataConfig
from stabledrive.data.maps import PLANNER_POLYLINE_KINDS, MapChunks, MapSource
from stabledrive.geometry import (devkit_yaw, invert_se3, quaternion_conjugate,
                                  quaternion_multiply, rotate_yaw,
                                  se3_from_translation_quaternion, transform_points)
from stabledrive.nuscenes_names import CATEGORIES

#: Index of the "unknown" category (a category not in ``CATEGORIES``).
UNKNOWN_CATEGORY = len(CATEGORIES)

#: The tables the adapter reads (the devkit loads all 13 of the schema).
REQUIRED_TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)

COMMAND_RIGHT, COMMAND_LEFT, COMMAND_STRAIGHT = 0, 1, 2


class DataError(ValueError):
    """Bad input data: the message names the file, table, token or field."""


def scene_id_from_token(token: str) -> int:
    """A stable non-negative int64 id for a scene token (first 15 hex digits, else a hash)."""
    try:
        return int(token[:15], 16)
    except ValueError:
        import hashlib

        return int.from_bytes(hashlib.blake2b(token.encode(), digest_size=8).digest(),
                              "little") & ((1 << 62) - 1)


def command_from_future(last_x_m: NDArray[np.float64], threshold_m: float) -> NDArray[np.int64]:
    """Command index (...,) from the x of the last padded future position [m].

    x >= threshold -> right (0); x <= -threshold -> left (1); else straight (2).
    """
    x = np.asarray(last_x_m)
    return np.where(x >= threshold_m, COMMAND_RIGHT,
                    np.where(x <= -threshold_m, COMMAND_LEFT, COMMAND_STRAIGHT)).astype(np.int64)


def load_nuscenes(dataroot: str | Path, version: str) -> Any:
    """Open a nuScenes dataroot with the official devkit, with one-line errors for bad input.

    Raises:
        DataError: missing dataroot/version folder/table, invalid JSON (naming the file).
    """
    root = Path(dataroot)
    if not root.is_dir():
        raise DataError(f"nuScenes dataroot not found: {root}")
    table_dir = root / version
    if not table_dir.is_dir():
        raise DataError(f"nuScenes version folder not found: {table_dir} (expected the tables "
                        f"of {version!r} there)")
    missing = [t for t in REQUIRED_TABLES if not (table_dir / f"{t}.json").is_file()]
    if missing:
        raise DataError(f"{table_dir}: missing table(s) {', '.join(t + '.json' for t in missing)}")
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as error:  # pragma: no cover - the devkit is a dependency
        raise DataError("reading nuScenes needs nuscenes-devkit: pip install nuscenes-devkit"
                        ) from error
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=False)
    except json.JSONDecodeError:
        raise DataError(_find_bad_json(table_dir)) from None
    except (KeyError, AssertionError) as error:
        raise DataError(f"{table_dir}: tables are inconsistent ({error!r})") from None


def _find_bad_json(table_dir: Path) -> str:
    for table in REQUIRED_TABLES:
        path = table_dir / f"{table}.json"
        try:
            json.loads(path.read_text())
        except json.JSONDecodeError as error:
            return f"{path}: invalid or truncated JSON ({error})"
    return f"{table_dir}: a table could not be parsed as JSON"


def split_scene_names(version: str, split: str) -> list[str]:
    """Scene names of an official split (``mini_train``, ``mini_val``, ``train``, ``val`` ...)."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    if split not in splits:
        raise DataError(f"unknown split {split!r}; known: {sorted(splits)}")
    return list(splits[split])


def default_splits(version: str) -> dict[str, list[str]]:
    """The splits a cache of ``version`` records: mini_train/mini_val or train/val/test."""
    if version == "v1.0-mini":
        names: tuple[str, ...] = ("mini_train", "mini_val")
    elif version == "v1.0-trainval":
        names = ("train", "val")
    elif version == "v1.0-test":
        names = ("test",)
    else:
        raise DataError(f"unknown nuScenes version {version!r}")
    return {name: split_scene_names(version, name) for name in names}


@dataclass
class _SceneFrames:
    """The ordered keyframes of one scene with their poses."""

    name: str
    token: str
    sample_tokens: list[str]
    timestamps_us: NDArray[np.int64]
    global_from_lidar: NDArray[np.float64]  # (S, 4, 4)
    global_from_lidar_quaternion: NDArray[np.float64]  # (S, 4) (w, x, y, z)


def _scene_frames(nusc: Any, scene: dict) -> _SceneFrames:
    tokens, stamps, poses, quaternions = [], [], [], []
    token = scene["first_sample_token"]
    while token:
        try:
            sample = nusc.get("sample", token)
        except KeyError:
            raise DataError(f"sample.json: sample {token} of {scene['name']} not found") from None
        lidar_token = sample["data"].get("LIDAR_TOP")
        if not lidar_token:
            raise DataError(f"sample {token} ({scene['name']}): no LIDAR_TOP sample_data "
                            f"(expected a LIDAR_TOP keyframe for every sample)")
        try:
            sd = nusc.get("sample_data", lidar_token)
            ego = nusc.get("ego_pose", sd["ego_pose_token"])
            calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        except KeyError as error:
            raise DataError(f"sample {token} ({scene['name']}): LIDAR_TOP record incomplete "
                            f"({error})") from None
        global_from_ego = se3_from_translation_quaternion(ego["translation"], ego["rotation"])
        ego_from_lidar = se3_from_translation_quaternion(calib["translation"], calib["rotation"])
        tokens.append(token)
        stamps.append(int(sample["timestamp"]))
        poses.append(global_from_ego @ ego_from_lidar)
        quaternions.append(quaternion_multiply(ego["rotation"], calib["rotation"]))
        token = sample["next"]
    stamps_arr = np.asarray(stamps, dtype=np.int64)
    bad = np.nonzero(np.diff(stamps_arr) <= 0)[0]
    if len(bad):
        i = int(bad[0])
        raise DataError(f"scene {scene['name']}: timestamps not increasing at sample "
                        f"{tokens[i + 1]} ({stamps_arr[i + 1]} µs after {stamps_arr[i]} µs)")
    return _SceneFrames(scene["name"], scene["token"], tokens, stamps_arr, np.stack(poses),
                        np.stack(quaternions))


def build_planning_arrays(nusc: Any, scene_names: Iterable[str], map_source: MapSource,
                          cfg: DataConfig,
                          progress: Callable[[Iterable], Iterable] | None = None
                          ) -> dict[str, NDArray]:
    """Planning records of every keyframe of the given scenes, as flat/ragged arrays.

    Returns a dict of arrays (the cache layout, documented in ``stabledrive.data.cache``).
    Samples are in scene order, then time order.
    """
    by_name = {s["name"]: s for s in nusc.scene}
    names = list(scene_names)
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise DataError(f"scene.json: scene(s) {unknown[:5]} not found "
                        f"({len(unknown)} missing)")
    category_index = {name: i for i, name in enumerate(CATEGORIES)}
    parts: list[dict[str, NDArray]] = []
    iterator: Iterable[str] = progress(names) if progress else names
    for name in iterator:
        frames = _scene_frames(nusc, by_name[name])
        chunks = map_source.chunks(name, cfg.map_chunk_length_m, cfg.map_points_per_polyline)
        chunks = chunks.only(PLANNER_POLYLINE_KINDS)  # the planner embeds these kinds only
        parts.append(_scene_records(nusc, frames, chunks, cfg, category_index))
    return _concatenate(parts, cfg)


def _scene_records(nusc: Any, frames: _SceneFrames, chunks: MapChunks, cfg: DataConfig,
                   category_index: dict[str, int]) -> dict[str, NDArray]:
    S, T, Hh = len(frames.sample_tokens), cfg.horizon_steps, cfg.history_steps
    pose = frames.global_from_lidar  # (S, 4, 4)
    lidar_from_global = invert_se3(pose)
    # current_from_other[i, j] = inv(pose_i) @ pose_j: all pairs of the scene (S is ~40).
    current_from_other = lidar_from_global[:, None] @ pose[None, :]  # (S, S, 4, 4)
    origin_in_current = current_from_other[..., :2, 3]  # (S, S, 2): lidar origin j in frame i

    idx = np.arange(S)
    steps = np.arange(1, T + 1)
    future_j = idx[:, None] + steps[None, :]  # (S, T)
    future_mask = future_j < S
    future_j_clamped = np.minimum(future_j, S - 1)  # repeat the last pose past the scene end
    future_xy = origin_in_current[idx[:, None], future_j_clamped]  # (S, T, 2)
    increments = np.diff(np.concatenate([np.zeros((S, 1, 2)), future_xy], axis=1), axis=1)
    command = command_from_future(future_xy[:, -1, 0], cfg.command_threshold_m)

    past_j = idx[:, None] - np.arange(1, Hh + 1)[None, :]  # (S, Hh)
    history_mask = past_j >= 0
    history_xy = origin_in_current[idx[:, None], np.maximum(past_j, 0)]
    history_xy = np.where(history_mask[..., None], history_xy, 0.0)

    dt = np.diff(frames.timestamps_us) * 1e-6
    continuous = np.zeros(S, dtype=bool)
    continuous[1:] = (dt > 0) & (dt <= cfg.max_continuity_gap_s)

    # Per-scene instance tables: instance -> per-frame presence, global box.
    boxes = _scene_boxes(nusc, frames, category_index)
    agent = _agent_records(boxes, frames, current_from_other, lidar_from_global, T, Hh)

    # Future GT boxes in the current frame: the boxes of sample j = i+h in frame j (devkit
    # convention: centre and yaw of the devkit Box in that lidar frame), then moved by
    # current_from_future (centre by the full transform, yaw by the 2x2 block).
    fut_rows, fut_counts = [], np.zeros((S, T), dtype=np.int64)
    for i in range(S):
        for h in range(T):
            j = i + h + 1
            if j >= S:
                continue
            own = boxes.own_frame[j]
            m = current_from_other[i, j]
            centre = transform_points(m, own[:, :3][None])[0]
            yaw = rotate_yaw(m, own[:, 6])
            fut_rows.append(np.column_stack([centre[:, :2], own[:, 3], own[:, 4], yaw,
                                             own[:, 7]]))
            fut_counts[i, h] = len(own)
    fut = np.concatenate(fut_rows) if fut_rows else np.zeros((0, 6))

    map_points, map_kind, map_counts = _map_records(chunks, lidar_from_global, cfg)

    return {
        "sample_token": np.asarray(frames.sample_tokens, dtype="U32"),
        "scene_token": np.asarray([frames.token] * S, dtype="U32"),
        "scene_name": np.asarray([frames.name] * S, dtype="U32"),
        "scene_id": np.full(S, scene_id_from_token(frames.token), dtype=np.int64),
        "index_in_scene": idx.astype(np.int32),
        "timestamp_us": frames.timestamps_us,
        "lidar2global": pose,
        "continuous": continuous,
        "ego_future_xy": future_xy,
        "ego_future_increments": increments,
        "ego_future_mask": future_mask,
        "command": command.astype(np.int8),
        "ego_history_xy": history_xy,
        "ego_history_mask": history_mask,
        **agent,
        "fut_box_counts": fut_counts.reshape(-1),
        "fut_boxes": fut[:, :5].astype(np.float64),
        "fut_box_num_lidar_pts": fut[:, 5].astype(np.int64),
        "map_counts": map_counts,
        "map_points": map_points,
        "map_kind": map_kind,
    }


@dataclass
class _SceneBoxes:
    """Annotations of one scene, indexed by frame and by instance."""

    # Per frame j: (A_j, 8) own-lidar-frame boxes [x, y, z, length, width, height, yaw, pts].
    own_frame: list[NDArray[np.float64]]
    # Per frame j: the instance index of each box, category, global centre, lidar points.
    instance: list[NDArray[np.int64]]
    category: list[NDArray[np.int64]]
    instance_tokens: list[str]
    # Instance tables (I, S, 3) global centres and (I, S) presence.
    centre_global: NDArray[np.float64]
    present: NDArray[np.bool_]


def _scene_boxes(nusc: Any, frames: _SceneFrames, category_index: dict[str, int]) -> _SceneBoxes:
    S = len(frames.sample_tokens)
    instance_of: dict[str, int] = {}
    per_frame_rows: list[list] = []
    lidar_from_global = invert_se3(frames.global_from_lidar)
    own_frame, instances, categories = [], [], []
    for j, token in enumerate(frames.sample_tokens):
        rows = []
        for ann_token in nusc.get("sample", token)["anns"]:
            try:
                ann = nusc.get("sample_annotation", ann_token)
            except KeyError:
                raise DataError(f"sample {token}: annotation {ann_token} not in "
                                f"sample_annotation.json") from None
            inst = instance_of.setdefault(ann["instance_token"], len(instance_of))
            category = nusc.get("instance", ann["instance_token"])["category_token"]
            cat_name = nusc.get("category", category)["name"]
            rows.append((inst, category_index.get(cat_name, UNKNOWN_CATEGORY),
                         *ann["translation"], *ann["size"], *ann["rotation"],
                         int(ann["num_lidar_pts"])))
        per_frame_rows.append(rows)
        table = np.asarray(rows, dtype=np.float64).reshape(-1, 13)
        centre_g = table[:, 2:5]
        width, length, height = table[:, 5], table[:, 6], table[:, 7]  # nuScenes size is w, l, h
        # The devkit Box in the lidar frame: q = conj(q_global_from_lidar) * q_global_from_box.
        lidar_quaternion = quaternion_multiply(
            quaternion_conjugate(frames.global_from_lidar_quaternion[j])[None], table[:, 8:12])
        m = lidar_from_global[j]
        centre = transform_points(m, centre_g[None])[0]
        yaw = devkit_yaw(lidar_quaternion)
        own_frame.append(np.column_stack([centre, length, width, height, yaw, table[:, 12]]))
        instances.append(table[:, 0].astype(np.int64))
        categories.append(table[:, 1].astype(np.int64))
    num_instances = len(instance_of)
    centre_global = np.zeros((num_instances, S, 3))
    present = np.zeros((num_instances, S), dtype=bool)
    for j, rows in enumerate(per_frame_rows):
        for row in rows:
            centre_global[row[0], j] = row[2:5]
            present[row[0], j] = True
    tokens = [""] * num_instances
    for token, index in instance_of.items():
        tokens[index] = token
    return _SceneBoxes(own_frame, instances, categories, tokens, centre_global, present)


def _agent_records(boxes: _SceneBoxes, frames: _SceneFrames, current_from_other: NDArray,
                   lidar_from_global: NDArray, T: int, Hh: int) -> dict[str, NDArray]:
    S = len(frames.sample_tokens)
    out: dict[str, list] = {k: [] for k in (
        "agent_counts", "agent_xy", "agent_yaw", "agent_size", "agent_velocity",
        "agent_velocity_mask", "agent_category", "agent_num_lidar_pts", "agent_instance",
        "agent_history_xy", "agent_history_mask", "agent_future_xy", "agent_future_mask")}
    for i in range(S):
        own = boxes.own_frame[i]
        inst = boxes.instance[i]
        out["agent_counts"].append(len(own))
        out["agent_xy"].append(own[:, :2])
        out["agent_yaw"].append(own[:, 6])
        out["agent_size"].append(own[:, 3:6])
        out["agent_num_lidar_pts"].append(own[:, 7].astype(np.int64))
        out["agent_category"].append(boxes.category[i])
        out["agent_instance"].append(np.asarray([boxes.instance_tokens[k] for k in inst],
                                                dtype="U32"))
        m = lidar_from_global[i]

        def track(offsets: NDArray[np.int64], i: int = i, inst: NDArray = inst,
                  m: NDArray = m) -> tuple[NDArray, NDArray]:
            j = i + offsets  # (L,)
            inside = (j >= 0) & (j < S)
            jc = np.clip(j, 0, S - 1)
            mask = boxes.present[inst][:, jc] & inside[None]  # (A, L)
            xy = transform_points(m, boxes.centre_global[inst][:, jc])[..., :2]  # (A, L, 2)
            return np.where(mask[..., None], xy, 0.0), mask

        hist_xy, hist_mask = track(-np.arange(1, Hh + 1))
        fut_xy, fut_mask = track(np.arange(1, T + 1))
        out["agent_history_xy"].append(hist_xy)
        out["agent_history_mask"].append(hist_mask)
        out["agent_future_xy"].append(fut_xy)
        out["agent_future_mask"].append(fut_mask)
        # Backward difference to the previous keyframe (never the next one: the future).
        if i > 0:
            dt = (frames.timestamps_us[i] - frames.timestamps_us[i - 1]) * 1e-6
            prev_mask = boxes.present[inst, i - 1]
            displacement_g = boxes.centre_global[inst, i] - boxes.centre_global[inst, i - 1]
            velocity = (displacement_g[:, :2] @ m[:2, :2].T) / dt
        else:
            prev_mask = np.zeros(len(inst), dtype=bool)
            velocity = np.zeros((len(inst), 2))
        out["agent_velocity"].append(np.where(prev_mask[:, None], velocity, 0.0))
        out["agent_velocity_mask"].append(prev_mask)
    result: dict[str, NDArray] = {"agent_counts": np.asarray(out.pop("agent_counts"),
                                                             dtype=np.int64)}
    for key, values in out.items():
        result[key] = np.concatenate(values)
    return result


def _map_records(chunks: MapChunks, lidar_from_global: NDArray, cfg: DataConfig
                 ) -> tuple[NDArray, NDArray, NDArray]:
    S = len(lidar_from_global)
    N = cfg.map_points_per_polyline
    if len(chunks.kind) == 0:
        return np.zeros((0, N, 2), np.float32), np.zeros((0,), np.int8), np.zeros(S, np.int64)
    flat = chunks.points.reshape(1, -1, 2)  # (1, Q*N, 2)
    points, kinds, counts = [], [], []
    for i in range(S):
        local = transform_points(lidar_from_global[i], flat)[0].reshape(-1, N, 2)  # (Q, N, 2)
        distance = np.linalg.norm(local, axis=-1).min(axis=-1)  # (Q,)
        keep = np.nonzero(distance <= cfg.map_radius_m)[0]
        keep = keep[np.argsort(distance[keep], kind="stable")][: cfg.max_cached_polylines]
        points.append(local[keep].astype(np.float32))
        kinds.append(chunks.kind[keep].astype(np.int8))
        counts.append(len(keep))
    return np.concatenate(points), np.concatenate(kinds), np.asarray(counts, dtype=np.int64)


def _concatenate(parts: list[dict[str, NDArray]], cfg: DataConfig) -> dict[str, NDArray]:
    if not parts:
        raise DataError("no scenes to convert")
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def missing_files(dataroot: str | Path, relative_paths: Iterable[str]) -> list[str]:
    """The ``relative_paths`` (e.g. a cache's ``camera_image_path`` of present cameras) that
    name no file under ``dataroot``, in their order: images the tables list but the disk lacks."""
    root = Path(dataroot)
    return [path for path in relative_paths if not (root / path).is_file()]


def dataroot_from_env(default: str | os.PathLike | None = None) -> Path:
    """The bundled data root: ``$STABLEDRIVE_DATAROOT``, else ``default``, else
    ``../shared/data/nuscenes-mini-kf`` beside the repository root (resolved from this file, then
    from the working directory)."""
    env = os.environ.get("STABLEDRIVE_DATAROOT")
    if env:
        return Path(env)
    if default is not None:
        return Path(default)
    relative = Path("shared") / "data" / "nuscenes-mini-kf"
    repo_root = Path(__file__).resolve().parents[3]
    for candidate in (repo_root.parent / relative, Path.cwd().parent / relative):
        if candidate.is_dir():
            return candidate
    return repo_root.parent / relative
