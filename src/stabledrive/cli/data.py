"""``stabledrive data build|info|lt-curate``: convert nuScenes tables, describe a cache."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stabledrive.cli.config_options import add_config_option, version_override
from stabledrive.config import resolve_config
from stabledrive.data.nuscenes import dataroot_from_env, missing_files

if TYPE_CHECKING:  # the cache imports torch: loaded by the handlers, not for --help
    from stabledrive.data.cache import PlanningCache

COMMAND_NAMES = ("right", "left", "straight")


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="convert nuScenes into a planning cache; inspect it",
                                 description="Convert nuScenes tables into the planning cache, "
                                             "describe a cache, curate LT-nuScenes.")
    sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    build = sub.add_parser(
        "build", help="convert a nuScenes dataroot into a planning cache",
        description="Read the official nuScenes tables through nuscenes-devkit and write the "
                    "6 s planning records (SPEC §2) of every keyframe into CACHE "
                    "(manifest.json + samples.npz). An existing cache with the same settings "
                    "is kept; with other settings it is an error unless --force.")
    build.add_argument("--dataroot", type=Path, default=None,
                       help="nuScenes dataroot (default: $STABLEDRIVE_DATAROOT, else the bundled "
                            "../shared/data/nuscenes-mini-kf)")
    build.add_argument("--version", default=None,
                       help="nuScenes version (v1.0-mini, v1.0-trainval; default: the config's "
                            "dataset.version, v1.0-mini for mini-cpu)")
    build.add_argument("--out", type=Path, required=True, help="cache directory to write")
    build.add_argument("--preset", default="mini-cpu", help="config preset for data settings")
    add_config_option(build)
    build.add_argument("--set", dest="overrides", action="append", default=[],
                       metavar="data.FIELD=VALUE",
                       help="override a data setting (repeatable; after --config)")
    build.add_argument("--force", action="store_true", help="replace a cache with other settings")
    build.add_argument("--no-progress", action="store_true",
                       help="no progress bar (off anyway when stderr is not a terminal)")
    build.set_defaults(func=run_build)

    info = sub.add_parser("info", help="describe a planning cache",
                          description="Samples per split and scene, samples with a complete "
                                      "12-step future, command counts, agents per sample, "
                                      "history availability and samples with all six camera "
                                      "images.")
    info.add_argument("--cache", type=Path, required=True,
                      help="planning cache directory to describe (written by "
                           "'stabledrive data build')")
    info.add_argument("--json", action="store_true", help="print JSON instead of tables")
    info.set_defaults(func=run_info)

    try:
        from stabledrive.cli.data_lt import add_lt_parser
    except ModuleNotFoundError:  # pragma: no cover - part of every release
        return
    add_lt_parser(sub)


def check_data_overrides(overrides: list[str]) -> None:
    """``data build`` reads only the data and dataset sections: any other override is refused
    (it would be ignored silently)."""
    for item in overrides:
        section = item.partition("=")[0].partition(".")[0]
        if section not in ("data", "dataset"):
            raise ValueError(f"--set {item!r}: data build takes only data.FIELD=VALUE and "
                             f"dataset.FIELD=VALUE overrides; {section}.* settings do not affect "
                             f"the cache (give them to train / eval / reproduce)")


def missing_images(cache: PlanningCache, dataroot: str | Path) -> dict[str, Any]:
    """Camera images a cache names (present cameras) that are not files under ``dataroot``:
    ``count``, ``of`` (images named) and up to five ``examples`` (relative paths)."""
    a = cache.arrays
    named = a["camera_image_path"][a["camera_present"]].astype(str).tolist()
    missing = missing_files(dataroot, named)
    return {"dataroot": str(dataroot), "count": len(missing), "of": len(named),
            "examples": missing[:5]}


def _missing_images_line(missing: dict[str, Any]) -> str:
    return (f"{missing['count']} of {missing['of']} camera images named by the tables are not "
            f"files under {missing['dataroot']} (e.g. {missing['examples'][0]}); the camera "
            f"planner and detector cannot read those samples")


def run_build(args: argparse.Namespace) -> int:
    import logging

    from stabledrive.data.cache import PlanningCache, build_cache

    check_data_overrides(args.overrides)
    cfg = resolve_config(args.preset, args.config,
                         args.overrides + version_override(args.version))
    version = cfg.dataset.version
    dataroot = args.dataroot or dataroot_from_env()
    print(f"data build: dataroot {dataroot} ({version}) -> cache {args.out.resolve()}")
    out = build_cache(dataroot, version, args.out, cfg.data, force=args.force,
                      show_progress=not args.no_progress)
    manifest = json.loads((out / "manifest.json").read_text())
    print(f"data build: {manifest['num_samples']} samples, {manifest['num_agents']} agents, "
          f"{manifest['num_future_boxes']} future boxes in {len(manifest['scenes'])} scenes "
          f"(key {manifest['cache_key']}, {manifest['build_seconds']} s)")
    missing = missing_images(PlanningCache.open(out), dataroot)
    if missing["count"]:
        logging.getLogger("stabledrive.data").warning("data build: %s",
                                                      _missing_images_line(missing))
    return 0


def cache_summary(cache: PlanningCache) -> dict[str, Any]:
    """Per split and scene: samples, complete futures, commands, agents, history, cameras."""
    a = cache.arrays
    complete = a["ego_future_mask"].all(axis=1)
    agents = a["agent_counts"]
    history = a["ego_history_mask"].sum(axis=1)
    all_cameras = a["camera_present"].all(axis=1)

    def describe(idx: np.ndarray) -> dict[str, Any]:
        command_counts = np.bincount(a["command"][idx[complete[idx]]].astype(np.int64),
                                     minlength=3)
        return {
            "samples": int(len(idx)),
            "complete_future": int(complete[idx].sum()),
            "commands_complete_future": dict(zip(COMMAND_NAMES, map(int, command_counts))),
            "agents_per_sample_mean": float(agents[idx].mean()) if len(idx) else 0.0,
            "agents_per_sample_max": int(agents[idx].max()) if len(idx) else 0,
            "full_history": int((history[idx] == a["ego_history_mask"].shape[1]).sum()),
            "no_history": int((history[idx] == 0).sum()),
            "polylines_per_sample_mean": float(a["map_counts"][idx].mean()) if len(idx) else 0.0,
            "all_six_cameras": int(all_cameras[idx].sum()),
        }

    splits = {"all": describe(np.arange(cache.num_samples))}
    for split in cache.manifest["splits"]:
        splits[split] = describe(cache.split_indices(split))
    rows = cache.scene_rows()  # one pass, not a scan of every sample per scene
    scenes = {name: describe(rows.get(name, np.zeros(0, np.int64)))
              for name in cache.manifest["scenes"]}
    return {"cache": str(cache.root), "cache_key": cache.manifest["cache_key"],
            "version": cache.manifest["version"], "splits": splits, "scenes": scenes,
            "scenes_with_map": cache.manifest["scenes_with_map"],
            "map_sources": cache.manifest.get("map_sources", {}),
            "missing_camera_images": missing_images(cache, cache.manifest["dataroot"])}


def run_info(args: argparse.Namespace) -> int:
    from stabledrive.data.cache import PlanningCache

    summary = cache_summary(PlanningCache.open(args.cache))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"cache {summary['cache']} (key {summary['cache_key']}, {summary['version']})")
    header = ("name", "samples", "6s-future", "right", "left", "straight", "agents/sample",
              "full-history", "no-history", "6-cameras")
    for title, rows in (("splits", summary["splits"]), ("scenes", summary["scenes"])):
        print(f"\n{title}:")
        print(" | ".join(header))
        for name, row in rows.items():
            c = row["commands_complete_future"]
            print(" | ".join(str(v) for v in (
                name, row["samples"], row["complete_future"], c["right"], c["left"],
                c["straight"], f"{row['agents_per_sample_mean']:.1f}", row["full_history"],
                row["no_history"], row["all_six_cameras"])))
    print(f"\nscenes with a map: {len(summary['scenes_with_map'])}/{len(summary['scenes'])}")
    sources: dict[str, list[str]] = {}
    for scene, source in summary["map_sources"].items():
        sources.setdefault(source or "NO MAP", []).append(scene)
    for source, scenes in sorted(sources.items()):
        print(f"  {source}: {len(scenes)} scene(s)"
              + (f" ({', '.join(scenes)}): no map polylines, pdm-lite map terms unavailable"
                 if source == "NO MAP" else ""))

    cameras = summary["splits"]["all"]["all_six_cameras"]
    print(f"samples with all six camera images: {cameras}/{summary['splits']['all']['samples']}")
    if summary["missing_camera_images"]["count"]:
        print(f"MISSING: {_missing_images_line(summary['missing_camera_images'])}")
    return 0

