"""``stabledrive navsim``: NAVSIM helpers (``build-log``: a NAVSIM-format mini log of the bundled
data; ``protocol``: the StableDrive protocol as a script of NAVSIM's own Hydra runs; ``export``:
a NAVSIM-trained camera agent's Lightning checkpoint as a stabledrive checkpoint)."""

from __future__ import annotations

import argparse
from pathlib import Path
import shlex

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
    register_protocol(commands)
    register_train(commands)
    register_export(commands)


def run_build_log(args: argparse.Namespace) -> int:
    from stabledrive.data.nuscenes import dataroot_from_env
    from stabledrive.navsim.mini_log import build_mini_log

    dataroot = args.dataroot if args.dataroot is not None else dataroot_from_env()
    log = build_mini_log(dataroot, args.out, scene_name=args.scene, version=args.version)
    print(f"navsim build-log: {args.scene}, {log.num_frames} frames -> {log.log_path}\n"
          f"  SceneLoader data_path:            {log.logs_folder}\n"
          f"  SceneLoader original_sensor_path: {log.sensor_folder}")
    return 0


PROTOCOL_DESCRIPTION = """\
Write OUT/protocol.sh, the StableDrive protocol on NAVSIM as NAVSIM's own Hydra scripts with the
camera agent (stabledrive.navsim.camera_agent.StableDriveCameraAgent), and the agent's Hydra
config OUT/config/agent/stabledrive_camera_agent.yaml (found through hydra.searchpath; NAVSIM's
tree is not edited). Stages, one shell function each (protocol.sh STAGE... runs only those):
cache (run_dataset_caching.py), with --init-steps smm_init (the training, agent stage
smm-init, from --init) and export_smm_init, t0 (the training, agent stage smm) and t1 (stage
msts) from the same SMM initialisation under matched budgets (--steps optimiser steps =
trainer max_steps = the agent's train.steps, the same batch, seed and overrides), export_t0 /
export_t1 (stabledrive navsim export), retire (stabledrive ckpt retire T1 -> T1-off) and
midpoint (stabledrive ckpt merge, alpha 0.5). The training is `python -m
stabledrive.navsim.train` (--trainer stream, the default: memory carried across a log's frames)
or NAVSIM's run_training.py (--trainer navsim). The script needs NAVSIM_EXP_ROOT and
OPENSCENE_DATA_ROOT. See docs/navsim.md.
"""


def register_protocol(commands: argparse._SubParsersAction) -> None:
    from stabledrive.navsim.mini_log import CAMERA_FIELDS

    protocol = commands.add_parser(
        "protocol", help="write the StableDrive protocol on NAVSIM as a script of NAVSIM runs",
        description=PROTOCOL_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    protocol.add_argument("--navsim-root", type=Path, required=True,
                          help="NAVSIM's devkit root (holds navsim/planning/script/run_*.py)")
    protocol.add_argument("--init", type=Path, required=True,
                          help="the NAVSIM initialisation (a stabledrive SparseDrive planner "
                               "checkpoint): the SMM initialisation itself, or with "
                               "--init-steps what it trains from")
    protocol.add_argument("--init-steps", type=int, default=0,
                          help="optimiser steps of an SMM-init run from --init whose export "
                               "T0 and T1 start from (default 0: --init is the SMM "
                               "initialisation, the labelled shortcut)")
    protocol.add_argument("--steps", type=int, required=True,
                          help="optimiser steps of each endpoint (the matched budget)")
    protocol.add_argument("--out", type=Path, required=True,
                          help="folder of protocol.sh, the agent config and the checkpoints")
    protocol.add_argument("--agent-preset", default="sparsedrive-smoke",
                          help="the agent's SparseDrive preset (default sparsedrive-smoke)")
    protocol.add_argument("--agent-override", action="append", default=[],
                          metavar="SECTION.FIELD=VALUE",
                          help="an override of the agent's config, the same for both "
                               "endpoints (repeatable; not train.steps: --steps sets it)")
    protocol.add_argument("--cameras", nargs="+", default=list(CAMERA_FIELDS),
                          help="NAVSIM cameras the agent loads (default all 8; on the mini "
                               "log leave out cam_l2 cam_r2)")
    protocol.add_argument("--split", default="navtrain",
                          help="NAVSIM's train_test_split (default navtrain; mini for the "
                               "mini log)")
    protocol.add_argument("--log", action="append", default=[], dest="logs",
                          help="a log of train_logs and val_logs (repeatable; default: "
                               "NAVSIM's log split)")
    protocol.add_argument("--no-route", action="store_true",
                          help="scene filter has_route=false (logs without a route: the mini "
                               "log)")
    protocol.add_argument("--batch-size", type=int, default=1,
                          help="samples per optimiser step and device (default 1)")
    protocol.add_argument("--accelerator", choices=["gpu", "cpu"], default="gpu",
                          help="Lightning's accelerator (default gpu)")
    protocol.add_argument("--devices", type=int, default=1,
                          help="devices (more than one: DDP; default 1)")
    protocol.add_argument("--num-workers", type=int, default=4,
                          help="data-loading workers per device (default 4)")
    protocol.add_argument("--worker", default=None,
                          help="NAVSIM's worker config of the dataset caching (default: "
                               "NAVSIM's, ray_distributed_no_torch; sequential for small runs)")
    protocol.add_argument("--seed", type=int, default=0, help="NAVSIM's training seed")
    protocol.add_argument("--experiment-prefix", default="stabledrive",
                          help="NAVSIM experiment names are PREFIX_cache, PREFIX_t0, ...")
    protocol.add_argument("--trainer", choices=["stream", "navsim"], default="stream",
                          help="the training runs: stream (default; `python -m "
                               "stabledrive.navsim.train`, memory carried across a log's "
                               "frames as on nuScenes, needs a split one cycle apart) or navsim "
                               "(NAVSIM's run_training.py, memory rebuilt per sample)")
    protocol.add_argument("--segment-length", type=int, default=None,
                          help="the stream trainer's samples per segment (default: its own, "
                               "20 s)")
    protocol.add_argument("--frame-interval", type=int, default=None,
                          help="NAVSIM's scene filter frame_interval (default: the split's; "
                               "navtrain has 1, the mini split needs 1 for the stream trainer)")
    protocol.add_argument("--launcher", default="python",
                          help="shell words that run a NAVSIM script (default python)")
    protocol.add_argument("--stabledrive", dest="stabledrive_command", default="stabledrive",
                          help="shell words that run stabledrive (default stabledrive)")
    protocol.set_defaults(func=run_protocol)


def run_protocol(args: argparse.Namespace) -> int:
    from stabledrive.navsim.protocol import (ProtocolSettings, navsim_script_path,
                                             write_protocol)

    settings = ProtocolSettings(
        navsim_root=args.navsim_root, init_checkpoint=args.init, steps=args.steps, out=args.out,
        init_steps=args.init_steps, worker=args.worker,
        preset=args.agent_preset, cameras=tuple(args.cameras),
        agent_overrides=tuple(args.agent_override), train_test_split=args.split,
        log_names=tuple(args.logs), has_route=not args.no_route, batch_size=args.batch_size,
        accelerator=args.accelerator, devices=args.devices, num_workers=args.num_workers,
        seed=args.seed, experiment_prefix=args.experiment_prefix,
        launcher=tuple(shlex.split(args.launcher)),
        stabledrive=tuple(shlex.split(args.stabledrive_command)), trainer=args.trainer,
        segment_length=args.segment_length, frame_interval=args.frame_interval)
    for name in ("training", "dataset_caching"):
        if navsim_script_path(settings, name) is None:
            raise ValueError(f"--navsim-root {args.navsim_root}: no navsim/planning/script/"
                             f"run_{name}.py under it (NAVSIM's devkit root expected)")
    if not args.init.is_file():
        raise ValueError(f"--init {args.init}: no such checkpoint")
    files = write_protocol(settings)
    print(f"navsim protocol: {' -> '.join(stage.name for stage in files.stages)}\n"
          f"  script:       {files.script}\n  agent config: {files.agent_config}\n"
          f"  budget: {settings.steps} optimiser steps x batch {settings.batch_size} x "
          f"{settings.devices} device(s) for T0 and T1; SMM-init: "
          + (f"{settings.init_steps} steps from {args.init}" if settings.init_steps
             else f"{args.init} as is"))
    return 0


TRAIN_DESCRIPTION = """\
NAVSIM's training (run_training.py's Hydra command line and config, NAVSIM's CacheOnlyDataset,
AgentLightningModule and Lightning Trainer) with the camera agent's memory carried across a log's
frames: the training DataLoader walks each log in time order, one segment per batch row (at most
--segment-length samples; segments permuted per epoch by `seed`, dealt out per DDP rank), and the
agent's forward runs one cycle per row from the row's carried memory. Validation rebuilds the
memory from the history frames, as at test time. Needs use_cache_without_dataset=true (a cache of
this agent from run_dataset_caching.py) and a split cut one cycle apart
(train_test_split.scene_filter.frame_interval=1). Runs in NAVSIM's environment; the same as
`python -m stabledrive.navsim.train` there (Python 3.9). See docs/navsim.md.
"""


def register_train(commands: argparse._SubParsersAction) -> None:
    train = commands.add_parser(
        "train", help="NAVSIM's training with memory carried across a log's frames",
        description=TRAIN_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    train.add_argument("--segment-length", type=int, default=None,
                       help="samples per stream segment at most (default: 20 s of samples, "
                            "stream_order.DEFAULT_SEGMENT_LENGTH)")
    train.add_argument("overrides", nargs=argparse.REMAINDER, metavar="HYDRA_OVERRIDE",
                       help="run_training.py's overrides (agent=..., train_test_split=..., ...)")
    train.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    from stabledrive.navsim.train import main

    length = [] if args.segment_length is None else ["--segment-length", str(args.segment_length)]
    try:
        main([*length, *args.overrides])
    except ImportError as error:  # not NAVSIM's environment: one line naming what to install
        raise ValueError(str(error)) from None
    return 0


def register_export(commands: argparse._SubParsersAction) -> None:
    from stabledrive.navsim.mini_log import CAMERA_FIELDS

    export = commands.add_parser(
        "export", help="a NAVSIM Lightning checkpoint of the camera agent -> stabledrive",
        description="Write the stabledrive checkpoint (config, stage, step, planner, scaffold) "
                    "of a Lightning checkpoint that NAVSIM's run_training.py wrote for "
                    "StableDriveCameraAgent, which stabledrive ckpt retire / merge read. The "
                    "agent arguments must be the run's (they rebuild its config).")
    export.add_argument("checkpoint", type=Path, metavar="CKPT",
                        help="the .ckpt, or a folder holding exactly one (a run's "
                             "lightning_logs)")
    export.add_argument("--agent-preset", default="sparsedrive-smoke",
                        help="the agent's preset (default sparsedrive-smoke)")
    export.add_argument("--stage", required=True, help="the agent's stage (smm, msts, ...)")
    export.add_argument("--cameras", nargs="+", default=list(CAMERA_FIELDS),
                        help="the agent's cameras (default all 8)")
    export.add_argument("--agent-override", action="append", default=[],
                        metavar="SECTION.FIELD=VALUE",
                        help="the agent's config overrides (repeatable)")
    export.add_argument("--out", type=Path, required=True, help="the checkpoint to write")
    export.add_argument("--force", action="store_true", help="replace an existing OUT")
    export.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    from stabledrive.navsim.camera_agent import agent_config, camera_rows, export_checkpoint
    from stabledrive.navsim.mini_log import CAMERA_FIELDS
    from stabledrive.navsim.protocol import find_lightning_checkpoint

    if args.out.exists() and not args.force:
        raise ValueError(f"--out {args.out} exists; pass --force to replace it")
    source = find_lightning_checkpoint(args.checkpoint)
    cameras = [CAMERA_FIELDS[index] for index in camera_rows(args.cameras)]
    cfg = agent_config(args.agent_preset, args.stage, args.agent_override, len(cameras))
    export_checkpoint(source, args.out, cfg, args.stage, {"cameras": cameras})
    print(f"navsim export: {source} ({args.stage}) -> {args.out}")
    return 0
