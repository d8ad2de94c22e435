"""``stabledrive data lt-curate``: write an LT-nuScenes manifest from a planning cache."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from typing import TYPE_CHECKING

from stabledrive.cli.config_options import add_config_option
from stabledrive.config import (LTConfig, StableDriveConfig, to_dict, with_config_file,
                                with_overrides)

if TYPE_CHECKING:  # the cache imports torch: loaded by the handler, not for --help
    from stabledrive.data.lt import LTCuration

PLOT_CHOICES = ("scored", "eligible", "all")


def add_lt_parser(data_subparsers: argparse._SubParsersAction) -> None:
    """Add ``lt-curate`` to the ``stabledrive data`` subcommands."""
    parser = data_subparsers.add_parser(
        "lt-curate", help="curate LT-nuScenes (longitudinal transitions) from GT kinematics",
        description="Curate the LT-nuScenes subset (SPEC §6) of one split of a planning cache "
                    "from GT ego kinematics only: per-step motion states, stop / restart / "
                    "sustained acceleration / sustained deceleration / reversal events, the "
                    "turning and lane-change exclusions and the scene rule. Writes a manifest "
                    "of the kept scenes, all their frames, the scored targets and the reason "
                    "for every exclusion; `stabledrive eval --subset` reads it.")
    parser.add_argument("--cache", type=Path, required=True, help="planning cache directory")
    parser.add_argument("--split", required=True,
                        help="split of the cache (mini_train, mini_val, all, ...)")
    parser.add_argument("--out", type=Path, required=True, help="manifest JSON to write")
    parser.add_argument("--scene-rule", choices=("on", "off"), default="on",
                        help="apply the scene-level coverage rule (off: keep every eligible "
                             "target's scene)")
    parser.add_argument("--plot-dir", type=Path, default=None,
                        help="write a velocity/acceleration profile PNG per target here")
    parser.add_argument("--plot-targets", choices=PLOT_CHOICES, default="scored",
                        help="which targets --plot-dir draws: scored, eligible (also those of "
                             "excluded scenes) or all complete-future targets")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="lt.FIELD=VALUE",
                        help="override an LT threshold, e.g. lt.sustained_s=1.0 (repeatable; "
                             "after --config)")
    add_config_option(parser, "config file (JSON; YAML with pyyaml installed) whose lt "
                              "section sets the thresholds, e.g. a run's config.json or "
                              "{\"lt\": {\"sustained_s\": 1.0}}; its other sections are not "
                              "used; a key that is not a config field is an error")
    parser.set_defaults(func=run_lt_curate)


def lt_config_from_overrides(overrides: list[str], config_file: Path | None = None
                             ) -> LTConfig:
    """The default LTConfig, with the ``lt`` section of ``config_file`` and then the
    ``lt.FIELD=VALUE`` overrides; overrides of other sections are an error."""
    for item in overrides:
        if not item.strip().startswith("lt."):
            raise ValueError(f"--set {item!r}: lt-curate takes only lt.FIELD=VALUE overrides; "
                             f"fields: {sorted(to_dict(LTConfig()))}")
    base = StableDriveConfig()
    if config_file is not None:
        base = with_config_file(base, config_file)
    return with_overrides(base, overrides).lt


def run_lt_curate(args: argparse.Namespace) -> int:
    from stabledrive.data.cache import PlanningCache
    from stabledrive.data.lt import curate, write_manifest

    cfg = lt_config_from_overrides(args.overrides, args.config)
    cache = PlanningCache.open(args.cache)
    print(f"data lt-curate: cache {cache.root.resolve()} (key {cache.manifest['cache_key']}), "
          f"split {args.split}, scene rule {args.scene_rule}")
    print(f"data lt-curate: config {json.dumps(to_dict(cfg), sort_keys=True)}")
    curation = curate(cache, args.split, cfg, scene_rule=args.scene_rule == "on")
    manifest = curation.manifest()
    path = write_manifest(manifest, args.out)
    _print_summary(curation, manifest)
    print(f"data lt-curate: wrote {path.resolve()}")
    if args.plot_dir is not None:
        written = _plot(curation, args.plot_dir, args.plot_targets)
        print(f"data lt-curate: {written} profile plot(s) in {args.plot_dir.resolve()}")
    return 0


def _print_summary(curation: LTCuration, manifest: dict) -> None:
    counts = manifest["counts"]
    print(f"  samples {counts['samples']}, complete-future targets "
          f"{counts['complete_future_targets']}, eligible {counts['eligible_targets']}, "
          f"scored {counts['scored_targets']} ({counts['scored_targets_with_preceding_cycle']} "
          f"with a preceding cycle in the scene)")
    print(f"  scenes {counts['scenes']}, passing the scene rule "
          f"{counts['scenes_passing_scene_rule']}, kept {counts['kept_scenes']} "
          f"({counts['frames']} frames)")
    reasons = ", ".join(f"{k} {v}" for k, v in counts["excluded_targets_by_reason"].items() if v)
    print(f"  excluded targets: {reasons or 'none'}")
    for scene in curation.scenes:
        status = ("kept" if scene.reason is None
                  else f"excluded ({scene.reason.value}: {scene.detail})")
        print(f"  {scene.scene}: {scene.num_eligible}/{scene.num_targets} eligible, events "
              f"[{', '.join(t.value for t in scene.coverage.event_types)}], windows "
              f"[{', '.join(scene.coverage.windows)}]: {status}")
    if not counts["kept_scenes"]:
        print("  note: no scene is kept, so the manifest has nothing to evaluate; "
              "--scene-rule off keeps every scene with an eligible target")


def _plot(curation: LTCuration, plot_dir: Path, which: str) -> int:
    from stabledrive.plots.lt import plot_target_profile

    chosen = {"scored": lambda t: t.reason is None, "eligible": lambda t: t.eligible,
              "all": lambda t: t.kinematics is not None}[which]
    written = 0
    for target in curation.targets:
        if chosen(target):
            name = f"{target.scene}_{target.index_in_scene:03d}_{target.sample_token[:8]}.png"
            plot_target_profile(target, plot_dir / name, curation.cfg)
            written += 1
    return written
