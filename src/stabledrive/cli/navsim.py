"""``stabledrive navsim``: NAVSIM helpers (``build-log``: a NAVSIM-format mini log of the bundled
data)."""

from __future__ import annotations

import argparse
from pathlib import Path

BUILD_LOG_DESCRIPTION = """\
Convert one nuScenes scene whose keyframes all have their six camera images (scene-0916 of the
bundled data) into NAVSIM / OpenScene's layout: OUT/navsim_logs/mini/<log>.pkl (a list of
per-frame dicts: token, timestamp, ego2global, ego_dynamic_state, driving_command, cams, anns,
...) and OUT/sensor_blobs/mini/<log>/CAM_*/ symlinks to the real JPEGs (never copies). The six
nuScenes cameras become CAM_F0/L0/R0/L1/R1/B0; CAM_L2 and CAM_R2 are absent ({}). Load it with
NAVSIM's SceneLoader(data_path=OUT/navsim_logs/mini, original_sensor_path=OUT/sensor_blobs/mini,
scene_filter=SceneFilter(has_route=False), sensor_config=...) with CAM_L2, CAM_R2 and lidar_pc
off (nuScenes has no route, no such cameras and no point cloud files here). See docs/navsim.md.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("navsim", help="NAVSIM helpers (a NAVSIM-format mini log)",
                                   description="NAVSIM helpers.")
    commands = parser.add_subparsers(dest="navsim_command", metavar="NAVSIM_COMMAND",
                                     required=True)
    build = commands.add_parser(
        "build-log", help="a NAVSIM/OpenScene-format log of one nuScenes scene with images",
        description=BUILD_LOG_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    build.add_argument("--dataroot", type=Path, default=None,
                       help="nuScenes dataroot (default: $STABLEDRIVE_DATAROOT, else the bundled "
                            "../shared/data/nuscenes-mini-kf)")
    build.add_argument("--version", default="v1.0-mini", help="nuScenes version folder")
    build.add_argument("--scene", default="scene-0916",
                       help="the scene (all its keyframes must have the six camera images)")
    build.add_argument("--out", type=Path, required=True,
                       help="output folder (navsim_logs/ and sensor_blobs/ go under it)")
    build.set_defaults(func=run_build_log)


def run_build_log(args: argparse.Namespace) -> int:
    from stabledrive.data.nuscenes import dataroot_from_env
    from stabledrive.navsim.mini_log import build_mini_log

    dataroot = args.dataroot if args.dataroot is not None else dataroot_from_env()
    log = build_mini_log(dataroot, args.out, scene_name=args.scene, version=args.version)
    print(f"navsim build-log: {args.scene}, {log.num_frames} frames -> {log.log_path}\n"
          f"  SceneLoader data_path:            {log.logs_folder}\n"
          f"  SceneLoader original_sensor_path: {log.sensor_folder}")
    return 0
