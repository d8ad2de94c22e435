"""The converted planning cache: build once from nuScenes tables, load batches fast.

Layout of a cache directory (an explicit root, printed by ``data build``)::

    CACHE/manifest.json   builder version, cache key, settings, splits, counts, source hashes
    CACHE/samples.npz     flat / ragged arrays (no pickles: loaded with allow_pickle=False)

``samples.npz`` holds, for the Ns samples (scene order, then time order):

    sample_token, scene_token, scene_name (Ns,) str; scene_id (Ns,) int64;
    index_in_scene (Ns,) int32; timestamp_us (Ns,) int64; lidar2global (Ns, 4, 4) float64;
    continuous (Ns,) bool; ego_future_xy / ego_future_increments (Ns, T, 2) float64;
    ego_future_mask (Ns, T) bool; command (Ns,) int8 [0 right, 1 left, 2 straight];
    ego_history_xy (Ns, Hh, 2) float64; ego_history_mask (Ns, Hh) bool;
    agent_counts (Ns,) int64 and, over the Na agents of all samples, agent_xy (Na, 2),
    agent_yaw (Na,), agent_size (Na, 3) [length, width, height], agent_velocity (Na, 2),
    agent_velocity_mask, agent_category, agent_num_lidar_pts, agent_instance,
    agent_history_xy (Na, Hh, 2) / _mask, agent_future_xy (Na, T, 2) / _mask;
    fut_box_counts (Ns*T,) int64 and fut_boxes (Nb, 5) float64 [x, y, length, width, yaw],
    fut_box_num_lidar_pts (Nb,) int64: the future GT boxes of (sample, step) in the current frame;
    map_counts (Ns,) int64 and map_points (Np, N, 2) float32, map_kind (Np,) int8;
    for camera perception (``stabledrive.data.cameras``): per agent agent_z (Na,) [m],
    agent_box_velocity (Na, 2) / _mask (the devkit's velocity: a target only),
    agent_num_points (Na,) lidar + radar; per sample and camera (V = 6) camera_present (Ns, V),
    camera_image_path (Ns, V) str, camera_image_size (Ns, V, 2), camera_timestamp_us (Ns, V),
    camera_intrinsics (Ns, V, 3, 3), camera_lidar2cam / camera_lidar2img (Ns, V, 4, 4) float64.
    Pixels are never cached.

The cache key hashes the builder version, the data settings, the nuScenes version and the scene
list; opening a cache with other settings is an error. A build writes into a temporary sibling
folder and renames it into place with the manifest already inside, so an interrupted build never
leaves a cache that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from numpy.typing import NDArray

from stabledrive.config import DataConfig, from_dict, to_dict
from stabledrive.data.cameras import camera_arrays, detection_box_arrays
from stabledrive.data.map_expansion import default_map_source
from stabledrive.data.maps import MapSource
from stabledrive.data.nuscenes import (REQUIRED_TABLES, DataError, build_planning_arrays,
                                       default_splits, load_nuscenes)
from stabledrive.outputs import output_folder
from stabledrive.progress import progress_bar, progress_enabled
from stabledrive.types import SceneBatch, Targets

BUILDER_VERSION = "stabledrive-planning-cache/2"  # 2: camera and 3-D box fields
MANIFEST = "manifest.json"
logger = logging.getLogger(__name__)
SAMPLES = "samples.npz"

#: Per-sample arrays whose ragged rows are counted by the named counts array.
RAGGED = {
    "agent_counts": ("agent_xy", "agent_yaw", "agent_size", "agent_velocity",
                     "agent_velocity_mask", "agent_category", "agent_num_lidar_pts",
                     "agent_instance", "agent_history_xy", "agent_history_mask",
                     "agent_future_xy", "agent_future_mask", "agent_z", "agent_box_velocity",
                     "agent_box_velocity_mask", "agent_num_points"),
    "fut_box_counts": ("fut_boxes", "fut_box_num_lidar_pts"),
    "map_counts": ("map_points", "map_kind"),
}


#: Manifest fields every reader relies on, and the JSON type each must have.
MANIFEST_FIELDS: dict[str, type] = {"cache_key": str, "version": str, "dataroot": str,
                                    "data_config": dict, "scenes": list, "splits": dict}
#: Arrays every reader relies on (besides the ragged ones of RAGGED).
REQUIRED_ARRAYS = ("sample_token", "scene_name", "ego_future_xy", "ego_future_mask",
                   "ego_history_xy", "ego_history_mask")


def check_manifest(manifest: dict[str, Any], path: Path) -> None:
    """Refuse a cache manifest with a missing or mistyped field, or a ``data_config`` that is
    not this version's `DataConfig` (one line naming ``path`` and the field)."""
    for name, kind in MANIFEST_FIELDS.items():
        if not isinstance(manifest.get(name), kind):
            found = ("missing" if name not in manifest else
                     f"a {type(manifest[name]).__name__}")
            raise DataError(f"{path}: field {name!r} must be a JSON {_JSON_NAMES[kind]}, found "
                            f"{found}; rebuild with `stabledrive data build`")
    try:
        from_dict(DataConfig, manifest["data_config"])
    except (ValueError, TypeError) as error:
        raise DataError(f"{path}: data_config: {error}; rebuild with `stabledrive data build`"
                        ) from None


def check_arrays(arrays: dict[str, NDArray], path: Path) -> None:
    """Refuse cache arrays with a required array missing or rows that disagree: each ragged
    array of `RAGGED` has as many rows as its counts sum to, every other per-sample array one
    row per sample (one line naming ``path`` and the array)."""
    ragged = {name for names in RAGGED.values() for name in names}
    missing = [name for name in (*REQUIRED_ARRAYS, *RAGGED, *sorted(ragged))
               if name not in arrays]
    if missing:
        raise DataError(f"{path}: missing cache array(s) {missing[:5]}; rebuild with "
                        f"`stabledrive data build`")
    for counts, names in RAGGED.items():
        rows = int(arrays[counts].sum())
        for name in names:
            if len(arrays[name]) != rows:
                raise DataError(f"{path}: {name} has {len(arrays[name])} rows but {counts} "
                                f"sums to {rows}; rebuild with `stabledrive data build`")
    num_samples = len(arrays["sample_token"])
    for name, values in arrays.items():
        if name not in ragged and name not in RAGGED and len(values) != num_samples:
            raise DataError(f"{path}: {name} has {len(values)} rows for {num_samples} samples; "
                            f"rebuild with `stabledrive data build`")


_JSON_NAMES: dict[type, str] = {str: "string", dict: "object", list: "array"}


def cache_key(cfg: DataConfig, version: str, scenes: Sequence[str],
              maps: dict[str, str | None] | None = None) -> str:
    """Hash of what decides the cache content: builder version, settings, data version, scenes
    and the map each scene's polylines come from (``MapSource.map_name``; caches built before
    maps were recorded have none, and keep their key)."""
    content = {"builder": BUILDER_VERSION, "data": to_dict(cfg), "version": version,
               "scenes": list(scenes)}
    if maps is not None:
        content["maps"] = maps
    blob = json.dumps(content, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_cache(dataroot: str | Path, version: str, out: str | Path,
                cfg: DataConfig = DataConfig(), map_source: MapSource | None = None,
                force: bool = False, show_progress: bool = True) -> Path:
    """Convert a nuScenes dataroot into a planning cache at ``out`` (see the module docstring).

    If ``out`` already holds a complete cache with the same key it is kept (returned as is);
    with another key it is an error unless ``force``.
    """
    out = Path(out)
    splits = default_splits(version)
    nusc = load_nuscenes(dataroot, version)
    known = {s["name"] for s in nusc.scene}
    # Scenes of the official splits present in this dataroot, then any others (a custom root).
    scenes = [n for names in splits.values() for n in names if n in known]
    scenes += sorted(known - set(scenes))
    if map_source is None:
        map_source = default_map_source(nusc, dataroot)
    map_names = {n: map_source.map_name(n) for n in scenes}
    key = cache_key(cfg, version, scenes, map_names)
    if (out / MANIFEST).is_file() and not force:
        existing = json.loads((out / MANIFEST).read_text())
        if existing.get("cache_key") == key:
            return out
        raise DataError(f"{out}: holds a cache with key {existing.get('cache_key')} built with "
                        f"other settings (this build has key {key}); pass --force to replace it")
    progress = None
    if progress_enabled(show_progress):

        def progress(items):  # noqa: ANN001, ANN202 - a thin tqdm wrapper
            return progress_bar(iterable=items, desc="data build (scenes)", unit="scene")
    start = time.perf_counter()
    arrays = build_planning_arrays(nusc, scenes, map_source, cfg, progress)
    tokens = [str(t) for t in arrays["sample_token"]]
    arrays.update(camera_arrays(nusc, tokens))
    arrays.update(detection_box_arrays(nusc, tokens, arrays["lidar2global"]))
    seconds = time.perf_counter() - start
    without = [n for n in scenes if map_names[n] is None]
    if without:
        logger.warning("data build: %d of %d scenes have no map (neither maps/expansion/"
                       "<location>.json nor maps/lanes_<scene>.json under %s): %s; the planner "
                       "sees no map there and pdm-lite's map terms are unavailable",
                       len(without), len(scenes), dataroot, ", ".join(without[:5])
                       + (" ..." if len(without) > 5 else ""))
    present = {name: [n for n in names if n in known] for name, names in splits.items()}
    manifest = {
        "builder_version": BUILDER_VERSION,
        "cache_key": key,
        "version": version,
        "dataroot": str(Path(dataroot).resolve()),
        "data_config": to_dict(cfg),
        "scenes": scenes,
        "splits": present,
        "scenes_with_map": [n for n in scenes if map_names[n] is not None],
        "map_sources": map_names,
        "scene_locations": {s["name"]: nusc.get("log", s["log_token"])["location"]
                            for s in nusc.scene},
        "num_samples": int(len(arrays["sample_token"])),
        "num_agents": int(len(arrays["agent_xy"])),
        "num_future_boxes": int(len(arrays["fut_boxes"])),
        "num_samples_with_all_cameras": int(arrays["camera_present"].all(axis=1).sum()),
        "build_seconds": round(seconds, 3),
        "source_sha256": _source_hashes(Path(dataroot), version),
        "complete": True,
    }
    with output_folder(out) as building:
        with open(building / SAMPLES, "wb") as f:
            np.savez(f, **arrays)
        (building / MANIFEST).write_text(json.dumps(manifest, indent=2))
    return out


def _source_hashes(dataroot: Path, version: str) -> dict[str, str]:
    out = {}
    for table in REQUIRED_TABLES:
        path = dataroot / version / f"{table}.json"
        out[f"{version}/{table}.json"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


@dataclass(frozen=True)
class EvalArrays:
    """Evaluation inputs of a set of samples, in the given order (numpy, float64).

    Attributes:
        sample_tokens: (N,) str.
        scene_ids: (N,) int64.
        gt_xy: (N, T, 2) GT future positions [m]; gt_mask (N, T) bool; T = the evaluated
            horizon (the cache's, or fewer steps when cut by ``eval_arrays``).
        box_offsets: (N*T + 1,) int64 rows of (sample i, step h) in ``boxes``.
        boxes: (M, 5) [x, y, length, width, yaw] future GT boxes in the current frame.
        box_num_lidar_pts: (M,) int64.
        lidar2global: (N, 4, 4); continuous: (N,) bool, i continues i-1 in the same scene.
        timestamps_us: (N,) int64 sample timestamps [µs] (the MomAD TPC's global time order).
    """

    sample_tokens: NDArray[np.str_]
    scene_ids: NDArray[np.int64]
    gt_xy: NDArray[np.float64]
    gt_mask: NDArray[np.bool_]
    box_offsets: NDArray[np.int64]
    boxes: NDArray[np.float64]
    box_num_lidar_pts: NDArray[np.int64]
    lidar2global: NDArray[np.float64]
    continuous: NDArray[np.bool_]
    timestamps_us: NDArray[np.int64]


class PlanningCache:
    """A loaded planning cache: split indices, batches and evaluation arrays.

    Open with ``PlanningCache.open(root, expected=DataConfig(...))``; the arrays stay in memory
    (the full nuScenes val set is a few hundred MB).
    """

    def __init__(self, root: Path, manifest: dict[str, Any], arrays: dict[str, NDArray]) -> None:
        self.root = root
        self.manifest = manifest
        self.arrays = arrays
        self.data_config: DataConfig = from_dict(DataConfig, manifest["data_config"])
        self.offsets = {counts: np.concatenate([[0], np.cumsum(arrays[counts])]).astype(np.int64)
                        for counts in RAGGED}
        self.token_index = {str(t): i for i, t in enumerate(arrays["sample_token"])}

    @classmethod
    def open(cls, root: str | Path, expected: DataConfig | None = None) -> "PlanningCache":
        root = Path(root)
        manifest_path = root / MANIFEST
        if not manifest_path.is_file():
            raise DataError(f"{root}: not a planning cache (no {MANIFEST}; build it with "
                            f"`stabledrive data build`)")
        try:
            manifest = json.loads(manifest_path.read_text())
        except ValueError as error:  # JSONDecodeError, UnicodeDecodeError: truncated/empty
            raise DataError(f"{manifest_path}: invalid JSON, truncated or empty? ({error})"
                            ) from None
        if not isinstance(manifest, dict):
            raise DataError(f"{manifest_path}: expected a JSON object, got "
                            f"{type(manifest).__name__}")
        if manifest.get("builder_version") != BUILDER_VERSION or not manifest.get("complete"):
            raise DataError(f"{manifest_path}: built by {manifest.get('builder_version')!r}, "
                            f"expected {BUILDER_VERSION!r}; rebuild with `stabledrive data build`")
        check_manifest(manifest, manifest_path)
        if expected is not None:
            key = cache_key(expected, manifest["version"], manifest["scenes"],
                            manifest.get("map_sources"))
            if key != manifest["cache_key"]:
                theirs = manifest["data_config"]
                diff = sorted(k for k, v in to_dict(expected).items() if theirs.get(k) != v)
                raise DataError(f"{root}: cache built with other data settings (differs in "
                                f"{diff}); rebuild it or use matching settings")
        try:
            with np.load(root / SAMPLES, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
            raise DataError(f"{root / SAMPLES}: unreadable cache arrays, truncated or empty? "
                            f"({type(error).__name__}: {error}); rebuild with `stabledrive "
                            f"data build`") from None
        check_arrays(arrays, root / SAMPLES)
        return cls(root, manifest, arrays)

    # -- indexing ------------------------------------------------------------------------------

    @property
    def num_samples(self) -> int:
        return int(len(self.arrays["sample_token"]))

    def split_indices(self, split: str | Sequence[str]) -> NDArray[np.int64]:
        """Sample indices of a split in scene order, then time order.

        ``split`` is a split name of the manifest, ``"all"``, or a list of scene names (e.g. a
        cross-validation fold).
        """
        if not isinstance(split, str):
            return self.scene_indices(list(split))
        if split == "all":
            return np.arange(self.num_samples)
        splits = self.manifest["splits"]
        if split not in splits:
            raise DataError(f"{self.root}: unknown split {split!r}; this cache has "
                            f"{sorted(splits) + ['all']}")
        return self.scene_indices(splits[split])

    def scene_indices(self, scene_names: Sequence[str]) -> NDArray[np.int64]:
        names = self.arrays["scene_name"]
        unknown = sorted(set(scene_names) - set(names.tolist()))
        if unknown:
            raise DataError(f"{self.root}: scene(s) {unknown} not in this cache")
        return np.nonzero(np.isin(names, list(scene_names)))[0]

    def scene_rows(self) -> dict[str, NDArray[np.int64]]:
        """Every scene's sample indices (ascending), found in one pass over the samples (a
        ``scene_indices`` call per scene would scan all samples once per scene)."""
        names = np.asarray(self.arrays["scene_name"]).astype(str)
        unique, scene_of = np.unique(names, return_inverse=True)
        order = np.argsort(scene_of, kind="stable").astype(np.int64)
        bounds = np.searchsorted(scene_of[order], np.arange(len(unique) + 1))
        return {str(name): order[bounds[k]:bounds[k + 1]] for k, name in enumerate(unique)}

    def indices_of_tokens(self, tokens: Sequence[str]) -> NDArray[np.int64]:
        missing = [t for t in tokens if t not in self.token_index]
        if missing:
            raise DataError(f"{len(missing)} sample token(s) not in cache {self.root}: "
                            f"{missing[:5]}")
        return np.asarray([self.token_index[t] for t in tokens], dtype=np.int64)

    def scenes_of(self, indices: NDArray[np.int64]) -> list[str]:
        """Scene names of the given samples in first-appearance order."""
        return list(dict.fromkeys(self.arrays["scene_name"][indices].tolist()))

    def complete_future(self, indices: NDArray[np.int64], steps: int | None = None
                        ) -> NDArray[np.bool_]:
        """Whether each sample's first ``steps`` GT future steps exist (default: the horizon)."""
        steps = self._horizon(steps)
        return self.arrays["ego_future_mask"][indices, :steps].all(axis=1)

    def _horizon(self, steps: int | None) -> int:
        T = self.data_config.horizon_steps
        if steps is None:
            return T
        if not 1 <= steps <= T:
            raise DataError(f"{self.root}: a {steps}-step horizon does not fit this cache's "
                            f"{T} steps (data.horizon_steps); rebuild it with "
                            f"`data build --set data.horizon_steps={steps}` or evaluate fewer")
        return steps

    # -- batches -------------------------------------------------------------------------------

    def batch(self, indices: Sequence[int] | NDArray[np.int64], max_agents: int,
              max_polylines: int, reset: Sequence[bool] | NDArray[np.bool_] | None = None
              ) -> tuple[SceneBatch, Targets]:
        """Planner inputs and targets of the given samples, padded.

        Keeps the ``max_agents`` agents and ``max_polylines`` polylines nearest to the ego
        (distance of the current centre / nearest point: both are inputs, never the future).
        """
        a = self.arrays
        idx = np.asarray(indices, dtype=np.int64)
        B, T = len(idx), self.data_config.horizon_steps
        Hh, N = self.data_config.history_steps, self.data_config.map_points_per_polyline
        A, P = max_agents, max_polylines
        agent_rows = np.full((B, A), -1, dtype=np.int64)
        map_rows = np.full((B, P), -1, dtype=np.int64)
        agent_off, map_off = self.offsets["agent_counts"], self.offsets["map_counts"]
        for b, i in enumerate(idx):
            start, stop = agent_off[i], agent_off[i + 1]
            if stop > start:
                dist = np.linalg.norm(a["agent_xy"][start:stop], axis=-1)
                order = np.argsort(dist, kind="stable")[:A]
                agent_rows[b, : len(order)] = start + order
            start, stop = map_off[i], map_off[i + 1]  # already sorted by distance at build
            count = min(P, stop - start)
            map_rows[b, :count] = np.arange(start, start + count)
        agent_mask = agent_rows >= 0
        map_mask = map_rows >= 0
        ar, mr = np.maximum(agent_rows, 0), np.maximum(map_rows, 0)

        def gather(name: str, rows: NDArray, mask: NDArray, dtype: Any) -> torch.Tensor:
            source = a[name]
            if len(source) == 0:
                shape = rows.shape + source.shape[1:]
                return torch.zeros(shape, dtype=dtype)
            value = source[rows]
            value = np.where(mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim)),
                             value, np.zeros((), value.dtype))
            return torch.from_numpy(np.ascontiguousarray(value)).to(dtype)

        f32, i64, b8 = torch.float32, torch.int64, torch.bool
        batch = SceneBatch(
            sample_tokens=tuple(str(t) for t in a["sample_token"][idx]),
            scene_ids=torch.from_numpy(a["scene_id"][idx].copy()),
            timestamps_us=torch.from_numpy(a["timestamp_us"][idx].copy()),
            lidar2global=torch.from_numpy(a["lidar2global"][idx].copy()),
            reset=torch.as_tensor(np.zeros(B, bool) if reset is None else np.asarray(reset, bool)),
            ego_history_xy=torch.from_numpy(a["ego_history_xy"][idx]).to(f32),
            ego_history_mask=torch.from_numpy(a["ego_history_mask"][idx].copy()),
            agent_xy=gather("agent_xy", ar, agent_mask, f32),
            agent_yaw=gather("agent_yaw", ar, agent_mask, f32),
            agent_size=gather("agent_size", ar, agent_mask, f32),
            agent_velocity=gather("agent_velocity", ar, agent_mask, f32),
            agent_velocity_mask=gather("agent_velocity_mask", ar, agent_mask, b8),
            agent_category=gather("agent_category", ar, agent_mask, i64),
            agent_history_xy=gather("agent_history_xy", ar, agent_mask, f32),
            agent_history_mask=gather("agent_history_mask", ar, agent_mask, b8),
            agent_mask=torch.from_numpy(agent_mask),
            map_points=gather("map_points", mr, map_mask, f32),
            map_kind=gather("map_kind", mr, map_mask, i64),
            map_mask=torch.from_numpy(map_mask),
        )
        command = np.zeros((B, 3), dtype=np.float32)
        command[np.arange(B), a["command"][idx].astype(np.int64)] = 1.0
        targets = Targets(
            ego_future_xy=torch.from_numpy(a["ego_future_xy"][idx]).to(f32),
            ego_future_increments=torch.from_numpy(a["ego_future_increments"][idx]).to(f32),
            ego_future_mask=torch.from_numpy(a["ego_future_mask"][idx].copy()),
            command=torch.from_numpy(command),
            agent_future_xy=gather("agent_future_xy", ar, agent_mask, f32),
            agent_future_mask=gather("agent_future_mask", ar, agent_mask, b8),
        )
        assert batch.agent_xy.shape == (B, A, 2) and batch.map_points.shape == (B, P, N, 2)
        assert targets.ego_future_xy.shape == (B, T, 2) and batch.ego_history_xy.shape[1] == Hh
        return batch, targets

    # -- evaluation ----------------------------------------------------------------------------

    def eval_arrays(self, indices: NDArray[np.int64], horizon_steps: int | None = None
                    ) -> EvalArrays:
        """The evaluation inputs of the given samples (in that order), cut to the first
        ``horizon_steps`` steps (default: the cache's horizon)."""
        a = self.arrays
        idx = np.asarray(indices, dtype=np.int64)
        T = self.data_config.horizon_steps
        H = self._horizon(horizon_steps)
        box_off = self.offsets["fut_box_counts"]
        slots = (idx[:, None] * T + np.arange(H)[None]).reshape(-1)  # (N*H,)
        starts, stops = box_off[slots], box_off[slots + 1]
        counts = stops - starts
        rows = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) \
            + np.arange(counts.sum())
        return EvalArrays(
            sample_tokens=a["sample_token"][idx],
            scene_ids=a["scene_id"][idx],
            gt_xy=a["ego_future_xy"][idx, :H],
            gt_mask=a["ego_future_mask"][idx, :H],
            box_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            boxes=a["fut_boxes"][rows],
            box_num_lidar_pts=a["fut_box_num_lidar_pts"][rows],
            lidar2global=a["lidar2global"][idx],
            continuous=_continuity_within(a, idx),
            timestamps_us=a["timestamp_us"][idx],
        )


def _continuity_within(arrays: dict[str, NDArray], idx: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Sample k continues sample k-1 *of this selection*: the cache flag and adjacency."""
    continuous = arrays["continuous"][idx].copy()
    if len(idx):
        continuous[1:] &= np.diff(idx) == 1
        continuous[0] = False
    return continuous
