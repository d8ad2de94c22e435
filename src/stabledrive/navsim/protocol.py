"""The StableDrive protocol on NAVSIM as one shell script of NAVSIM's own Hydra scripts.

``stabledrive navsim protocol`` writes it. The stages, in order (each a shell function of the
script, so ``protocol.sh t0`` runs one):

1. ``cache``: NAVSIM's ``run_dataset_caching.py`` caches the camera agent's features and targets
   once (they do not depend on the stage);
2. with ``init_steps`` > 0, ``smm_init`` and ``export_smm_init``: NAVSIM's ``run_training.py``
   trains the SMM initialisation (stage ``smm-init``) from the NAVSIM initialisation for its
   own budget; with 0 the given checkpoint is the SMM initialisation (SPEC §4's labelled
   shortcut);
3. ``t0`` and ``t1``: the training trains T0 (stage ``smm``) and T1 (stage ``msts``, the
   scaffold trains too), both from the same SMM initialisation
   (``agent.init_checkpoint``) under matched budgets: the same optimiser steps
   (``trainer.params.max_steps`` = ``train.steps``, the cosine's length; ``max_epochs=-1`` so the
   steps, not NAVSIM's 100 epochs, end the run), batch size, seed, cache and agent overrides.
   Only ``agent.stage`` and the experiment name differ.

   The training runs (``smm_init``, ``t0``, ``t1``) are by default ``python -m
   stabledrive.navsim.train`` (``trainer="stream"``): NAVSIM's training config, datasets,
   Lightning module and Trainer with the memory carried across a log's frames, as on nuScenes
   (`navsim.train`; needs a split one cycle apart: navtrain is, ``frame_interval`` sets it for
   another). ``trainer="navsim"`` runs NAVSIM's own ``run_training.py`` instead (NAVSIM's
   shuffled order; the agent rebuilds each sample's memory from its history frames);
4. ``export_t0`` / ``export_t1``: ``stabledrive navsim export`` turns each run's Lightning
   checkpoint into a stabledrive checkpoint (`camera_agent.export_checkpoint`);
5. ``retire``: ``stabledrive ckpt retire`` T1 -> T1-off (the scaffold dropped);
6. ``midpoint``: ``stabledrive ckpt merge`` T0 and T1-off at alpha 0.5.

The agent's Hydra config (``agent/stabledrive_camera_agent.yaml``) is written beside the script
and found through ``hydra.searchpath``, so NAVSIM's tree is not edited. Every run's output folder
is fixed (``experiment_uid``), so the script knows where Lightning writes each checkpoint.
"""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

from stabledrive.navsim.mini_log import CAMERA_FIELDS
from stabledrive.outputs import make_folder, write_text

#: The agent's Hydra config group entry (``agent=<this>``).
AGENT_CONFIG_NAME = "stabledrive_camera_agent"
#: NAVSIM's own config package, which ``hydra.searchpath`` must keep.
NAVSIM_CONFIG_PACKAGE = "pkg://navsim.planning.script.config.common"
#: The endpoints' training runs: script stage -> the agent's training stage.
TRAINING_STAGES = {"t0": "smm", "t1": "msts"}
#: NAVSIM's experiment uid of every run (the output folder's last part).
RUN_UID = "run"
#: The training entry points: ``stream`` (memory carried across a log's frames, the module run
#: with ``python -m``) and ``navsim`` (NAVSIM's ``run_training.py``).
TRAINERS = ("stream", "navsim")
#: The stream trainer's module.
STREAM_TRAINER_MODULE = "stabledrive.navsim.train"

_PLAIN_HYDRA_VALUE = re.compile(r"^[A-Za-z0-9_./:@+-]+$")


@dataclass(frozen=True)
class ProtocolSettings:
    """What the protocol script runs with.

    Attributes:
        navsim_root: NAVSIM's devkit root (its ``navsim/planning/script/run_*.py``).
        init_checkpoint: the NAVSIM initialisation (a stabledrive SparseDrive planner
            checkpoint with fitted anchors, the agent's model config): the SMM initialisation
            both endpoints start from, or with ``init_steps`` what the SMM-init run trains from.
        steps: optimiser steps of each endpoint (the matched budget), > 0.
        init_steps: optimiser steps of the SMM-init run from ``init_checkpoint`` (the NAVSIM
            initialisation, e.g. a base planner); 0 uses ``init_checkpoint`` itself as the SMM
            initialisation (SPEC's labelled shortcut).
        out: the folder of the script, the agent config and the exported checkpoints.
        preset: the agent's SparseDrive preset.
        cameras: the NAVSIM cameras the agent loads (a subset of ``CAMERA_FIELDS``).
        agent_overrides: ``section.field=value`` overrides of the agent's config, the same for
            every run (``train.steps`` is set from ``steps`` / ``init_steps``).
        train_test_split: NAVSIM's split config (``navtrain``; ``mini`` for the mini log).
        log_names: NAVSIM's ``train_logs`` and ``val_logs`` (both), or empty for the split's.
        has_route: NAVSIM's scene filter ``has_route`` (False for nuScenes logs: no route).
        batch_size: samples per optimiser step and device.
        accelerator: Lightning's accelerator (``gpu`` or ``cpu``).
        devices: devices per node (more than one trains with DDP).
        num_workers: data-loading processes per device.
        worker: NAVSIM's worker config of the dataset caching (``sequential``, ...), or None
            for NAVSIM's default (``ray_distributed_no_torch``).
        seed: NAVSIM's training seed.
        experiment_prefix: experiment names are ``<prefix>_cache``, ``<prefix>_t0``, ...
        launcher: the shell words that run a NAVSIM script (``python``; a wrapper's words).
        stabledrive: the shell words that run the ``stabledrive`` command.
        trainer: ``stream`` or ``navsim`` (module docstring; one of ``TRAINERS``).
        segment_length: the stream trainer's samples per segment, or None for its default.
        frame_interval: NAVSIM's scene filter ``frame_interval`` (1: a sample every 0.5 s
            frame, what the stream trainer needs), or None for the split's.
    """

    navsim_root: Path
    init_checkpoint: Path
    steps: int
    out: Path
    init_steps: int = 0
    preset: str = "sparsedrive-smoke"
    cameras: Tuple[str, ...] = CAMERA_FIELDS
    agent_overrides: Tuple[str, ...] = ()
    train_test_split: str = "navtrain"
    log_names: Tuple[str, ...] = ()
    has_route: bool = True
    batch_size: int = 1
    accelerator: str = "gpu"
    devices: int = 1
    num_workers: int = 4
    worker: Optional[str] = None
    seed: int = 0
    experiment_prefix: str = "stabledrive"
    launcher: Tuple[str, ...] = ("python",)
    stabledrive: Tuple[str, ...] = ("stabledrive",)
    trainer: str = "stream"
    segment_length: Optional[int] = None
    frame_interval: Optional[int] = None


@dataclass(frozen=True)
class ProtocolStage:
    """One stage of the script: its name, what it does, the commands it runs (argv each), and
    the run folder that must not exist yet (a NAVSIM training run: a second run into the same
    folder would leave two Lightning checkpoints for the export to choose from), or None."""

    name: str
    description: str
    commands: Tuple[Tuple[str, ...], ...] = field(default_factory=tuple)
    new_folder: Optional[str] = None


def hydra_value(text: str) -> str:
    """``text`` as one Hydra override value: as is when it has only plain characters, else in
    double quotes (Hydra's quoted string).

    Raises:
        ValueError: ``text`` holds a double quote, a backslash or a line break (no unambiguous
            Hydra quoting here).
    """
    if _PLAIN_HYDRA_VALUE.match(text):
        return text
    if any(character in text for character in '"\\\n'):
        raise ValueError(f"{text!r}: a double quote, backslash or line break cannot go into a "
                         "Hydra override here; rename the path or log")
    return f'"{text}"'


def hydra_list(items: Sequence[str]) -> str:
    """A Hydra list override value ``[a,b]``; each item quoted by `hydra_value`."""
    return "[" + ",".join(hydra_value(item) for item in items) + "]"


def check_settings(settings: ProtocolSettings) -> None:
    """Raise ``ValueError`` naming the setting that cannot make a valid protocol."""
    if settings.steps <= 0:
        raise ValueError(f"steps: expected a positive optimiser step count, got {settings.steps}")
    if settings.init_steps < 0:
        raise ValueError(f"init_steps: expected >= 0 optimiser steps, got {settings.init_steps}")
    unknown = [name for name in settings.cameras if name not in CAMERA_FIELDS]
    if unknown or not settings.cameras:
        raise ValueError(f"cameras: expected a non-empty subset of {CAMERA_FIELDS}, got "
                         f"{list(settings.cameras)}")
    for name in ("batch_size", "devices"):
        if getattr(settings, name) <= 0:
            raise ValueError(f"{name}: expected a positive count, got {getattr(settings, name)}")
    if settings.num_workers < 0:
        raise ValueError(f"num_workers: expected >= 0, got {settings.num_workers}")
    if settings.accelerator not in ("gpu", "cpu"):
        raise ValueError(f"accelerator: expected gpu or cpu, got {settings.accelerator!r}")
    for override in settings.agent_overrides:
        if "=" not in override or override.startswith("train.steps="):
            raise ValueError(f"agent override {override!r}: expected section.field=value, and "
                             "not train.steps (set by steps / init_steps, matched for T0 and "
                             "T1)")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", settings.experiment_prefix):
        raise ValueError(f"experiment_prefix {settings.experiment_prefix!r}: expected letters, "
                         "digits, '_', '.' or '-' (it names NAVSIM's run folders)")
    if not settings.launcher or not settings.stabledrive:
        raise ValueError("launcher / stabledrive: expected at least one shell word")
    if settings.trainer not in TRAINERS:
        raise ValueError(f"trainer: expected one of {TRAINERS}, got {settings.trainer!r}")
    for name in ("segment_length", "frame_interval"):
        value = getattr(settings, name)
        if value is not None and value <= 0:
            raise ValueError(f"{name}: expected a positive count, got {value}")


def agent_config_text(settings: ProtocolSettings) -> str:
    """The agent's Hydra config (``agent/stabledrive_camera_agent.yaml``): preset and cameras;
    the stage, budget and initialisation come from each run's overrides."""
    return "\n".join([
        "# Written by `stabledrive navsim protocol`: the StableDrive camera agent for NAVSIM.",
        "_target_: stabledrive.navsim.camera_agent.StableDriveCameraAgent",
        "_convert_: 'all'",
        f"preset: {json.dumps(settings.preset)}",
        "stage: smm",
        "overrides: []",
        f"cameras: {json.dumps(list(settings.cameras))}",
        "init_checkpoint: null",
        "checkpoint_path: null",
        ""])


def experiment_name(settings: ProtocolSettings, stage: str) -> str:
    """NAVSIM's ``experiment_name`` of a stage's run."""
    return f"{settings.experiment_prefix}_{stage}"


def run_folder(settings: ProtocolSettings, stage: str) -> str:
    """A run's output folder (NAVSIM's ``output_dir``), as a shell word under
    ``$NAVSIM_EXP_ROOT``."""
    return f"$NAVSIM_EXP_ROOT/{experiment_name(settings, stage)}/{RUN_UID}"


def cache_folder(settings: ProtocolSettings) -> str:
    """The feature cache, as a shell word under ``$NAVSIM_EXP_ROOT``."""
    return f"$NAVSIM_EXP_ROOT/{settings.experiment_prefix}_feature_cache"


def agent_budget_overrides(settings: ProtocolSettings, steps: int) -> List[str]:
    """The agent's config overrides of a training run of ``steps`` optimiser steps:
    ``train.steps`` then the user's (the same for every run)."""
    return [f"train.steps={steps}", *settings.agent_overrides]


def common_overrides(settings: ProtocolSettings, stage: str) -> List[str]:
    """Overrides every NAVSIM run of the protocol takes (config search path, agent, split,
    logs, scene filter, worker, experiment and its fixed output folder, cache)."""
    config_folder = Path(settings.out).resolve() / "config"
    overrides = [
        f"hydra.searchpath={hydra_list([NAVSIM_CONFIG_PACKAGE, f'file://{config_folder}'])}",
        f"agent={AGENT_CONFIG_NAME}",
        f"train_test_split={hydra_value(settings.train_test_split)}",
        f"experiment_name={experiment_name(settings, stage)}",
        f"experiment_uid={RUN_UID}",
        f"cache_path={cache_folder(settings)}",
    ]
    if settings.worker is not None:
        overrides.append(f"worker={hydra_value(settings.worker)}")
    if not settings.has_route:
        overrides.append("train_test_split.scene_filter.has_route=false")
    if settings.frame_interval is not None:
        overrides.append(f"train_test_split.scene_filter.frame_interval="
                         f"{settings.frame_interval}")
    if settings.log_names:
        overrides += [f"train_logs={hydra_list(settings.log_names)}",
                      f"val_logs={hydra_list(settings.log_names)}"]
    return overrides


@dataclass(frozen=True)
class TrainingRun:
    """One ``run_training.py`` run of the protocol.

    Attributes:
        name: its script stage (``smm_init``, ``t0``, ``t1``).
        agent_stage: the agent's training stage (``smm-init``, ``smm``, ``msts``).
        steps: its optimiser steps.
        init_checkpoint: the checkpoint it starts from (absolute path).
        exported: the stabledrive checkpoint its export writes (absolute path).
    """

    name: str
    agent_stage: str
    steps: int
    init_checkpoint: str
    exported: str


def training_overrides(settings: ProtocolSettings, run: TrainingRun) -> List[str]:
    """``run_training.py``'s overrides of a training run: the common ones, the agent's stage,
    initialisation and budget, the cached data, the data loader and the Trainer (fp32;
    ``max_steps`` = the budget; DDP that tolerates heads without gradients on more than one
    device; the preset's gradient clip)."""
    from stabledrive.config import get_preset

    clip = get_preset(settings.preset).optim.grad_clip_norm
    workers = settings.num_workers
    overrides = [
        *common_overrides(settings, run.name),
        f"agent.stage={run.agent_stage}",
        f"agent.init_checkpoint={hydra_value(run.init_checkpoint)}",
        f"agent.overrides={hydra_list(agent_budget_overrides(settings, run.steps))}",
        "use_cache_without_dataset=true",
        "force_cache_computation=false",
        f"seed={settings.seed}",
        f"dataloader.params.batch_size={settings.batch_size}",
        f"dataloader.params.num_workers={workers}",
        f"dataloader.params.pin_memory={'true' if settings.accelerator == 'gpu' else 'false'}",
        f"dataloader.params.prefetch_factor={2 if workers > 0 else 'null'}",
        f"+trainer.params.max_steps={run.steps}",
        "trainer.params.max_epochs=-1",
        f"trainer.params.accelerator={settings.accelerator}",
        f"+trainer.params.devices={settings.devices}",
        "trainer.params.strategy="
        + ("ddp_find_unused_parameters_true" if settings.devices > 1 else "auto"),
        "trainer.params.precision=32",
        f"trainer.params.gradient_clip_val={clip:g}",
        "+trainer.params.log_every_n_steps=1",
    ]
    return overrides


def lightning_logs_folder(settings: ProtocolSettings, stage: str) -> str:
    """The folder of a run's Lightning checkpoint (a shell word under ``$NAVSIM_EXP_ROOT``):
    the Trainer's default checkpointing keeps one, its last, which ``stabledrive navsim export``
    finds there (`find_lightning_checkpoint`)."""
    return f"{run_folder(settings, stage)}/lightning_logs"


def training_runs(settings: ProtocolSettings) -> List[TrainingRun]:
    """The training runs in order: ``smm_init`` (only with ``init_steps`` > 0), then T0 and T1
    from its export, else from ``init_checkpoint`` itself."""
    out = Path(settings.out).resolve()
    init = str(Path(settings.init_checkpoint).resolve())
    runs = []
    if settings.init_steps > 0:
        runs.append(TrainingRun("smm_init", "smm-init", settings.init_steps, init,
                                str(out / "smm_init.pt")))
        init = runs[0].exported
    for name, agent_stage in TRAINING_STAGES.items():
        runs.append(TrainingRun(name, agent_stage, settings.steps, init, str(out / f"{name}.pt")))
    return runs


def export_stage(settings: ProtocolSettings, run: TrainingRun) -> ProtocolStage:
    """``stabledrive navsim export`` of a training run's Lightning checkpoint."""
    return ProtocolStage(
        f"export_{run.name}", f"{run.name}'s Lightning checkpoint -> {run.exported}",
        ((*settings.stabledrive, "navsim", "export", lightning_logs_folder(settings, run.name),
          "--agent-preset", settings.preset, "--stage", run.agent_stage,
          "--cameras", *settings.cameras,
          *[word for override in agent_budget_overrides(settings, run.steps)
            for word in ("--agent-override", override)],
          "--out", run.exported, "--force"),))


def protocol_stages(settings: ProtocolSettings) -> List[ProtocolStage]:
    """The protocol's stages in order with their commands: ``cache``, [``smm_init``,
    ``export_smm_init``,] ``t0``, ``t1``, ``export_t0``, ``export_t1``, ``retire``,
    ``midpoint``."""
    check_settings(settings)
    scripts = script_folder(settings)
    launcher = list(settings.launcher)
    stabledrive = list(settings.stabledrive)
    out = Path(settings.out).resolve()
    runs = {run.name: run for run in training_runs(settings)}
    stages = [ProtocolStage("cache", "NAVSIM's dataset caching: the agent's features and "
                            "targets, once for every run",
                            ((*launcher, str(scripts / "run_dataset_caching.py"),
                              *common_overrides(settings, "cache"),
                              "force_cache_computation=true"),))]

    def training(run: TrainingRun, what: str) -> ProtocolStage:
        how = ("in stream order (memory carried across a log's frames)"
               if settings.trainer == "stream" else "run_training.py")
        return ProtocolStage(
            run.name, f"NAVSIM's training, {how}: {what} (agent stage {run.agent_stage}), "
                      f"{run.steps} optimiser steps of batch {settings.batch_size} from "
                      f"{run.init_checkpoint}",
            ((*launcher, *trainer_words(settings), *training_overrides(settings, run)),),
            new_folder=run_folder(settings, run.name))

    if "smm_init" in runs:
        stages += [training(runs["smm_init"], "the SMM initialisation from the NAVSIM "
                                              "initialisation"),
                   export_stage(settings, runs["smm_init"])]
    stages += [training(runs["t0"], "T0"), training(runs["t1"], "T1"),
               export_stage(settings, runs["t0"]), export_stage(settings, runs["t1"])]
    stages.append(ProtocolStage("retire", "T1 -> T1-off (the scaffold dropped)",
                                ((*stabledrive, "ckpt", "retire", runs["t1"].exported, "--out",
                                  str(out / "t1_off.pt"), "--force"),)))
    stages.append(ProtocolStage("midpoint", "the fixed midpoint of T0 and T1-off",
                                ((*stabledrive, "ckpt", "merge", runs["t0"].exported,
                                  str(out / "t1_off.pt"), "--alpha", "0.5", "--out",
                                  str(out / "midpoint.pt"), "--report",
                                  str(out / "midpoint_merge.json"), "--force"),)))
    return stages


def trainer_words(settings: ProtocolSettings) -> List[str]:
    """The words after the launcher that start a training run: ``-m
    stabledrive.navsim.train [--segment-length N]`` (stream) or NAVSIM's ``run_training.py``."""
    if settings.trainer == "navsim":
        return [str(script_folder(settings) / "run_training.py")]
    length = ([] if settings.segment_length is None
              else ["--segment-length", str(settings.segment_length)])
    return ["-m", STREAM_TRAINER_MODULE, *length]


def shell_word(word: str) -> str:
    """A shell word that keeps a leading ``$NAVSIM_EXP_ROOT`` expanded and quotes the rest."""
    prefix = "$NAVSIM_EXP_ROOT"
    if word.startswith(prefix):
        return '"$NAVSIM_EXP_ROOT"' + shlex.quote(word[len(prefix):])
    if f"={prefix}" in word:
        head, tail = word.split(f"={prefix}", 1)
        return shlex.quote(f"{head}=") + '"$NAVSIM_EXP_ROOT"' + shlex.quote(tail)
    return shlex.quote(word)


def command_lines(command: Sequence[str]) -> str:
    """One command as shell text: an option with its values, or a Hydra override, per line."""
    text = ""
    previous = ""
    for index, word in enumerate(command):
        starts_line = index > 0 and (word.startswith("--") or word.endswith(".py") or (
            "=" in word and not previous.startswith("--")))
        text += (" \\\n    " if starts_line else (" " if index else "")) + shell_word(word)
        previous = word
    return text


def protocol_script(settings: ProtocolSettings, stages: Sequence[ProtocolStage]) -> str:
    """The bash script: one function per stage; run with stage names to run only those, else
    all in order. ``NAVSIM_EXP_ROOT`` and ``OPENSCENE_DATA_ROOT`` must be set."""
    names = " ".join(stage.name for stage in stages)
    init = (f"SMM-init: {settings.init_steps} optimiser steps from {settings.init_checkpoint}"
            if settings.init_steps > 0 else
            f"SMM-init: {settings.init_checkpoint} as is (0 steps, the labelled shortcut)")
    lines = [
        "#!/usr/bin/env bash",
        "# The StableDrive protocol on NAVSIM (written by `stabledrive navsim protocol`):",
        "# cache -> SMM-init -> T0 (smm) and T1 (msts), matched budgets -> export -> retire ->",
        "# midpoint.",
        f"# {init}.",
        f"# Budget of each endpoint: {settings.steps} optimiser steps, batch "
        f"{settings.batch_size} x {settings.devices} device(s), seed {settings.seed}.",
        f"# Usage: protocol.sh [STAGE ...]   (stages: {names})",
        "set -euo pipefail",
        ': "${NAVSIM_EXP_ROOT:?set NAVSIM_EXP_ROOT (NAVSIM runs and the feature cache)}"',
        ': "${OPENSCENE_DATA_ROOT:?set OPENSCENE_DATA_ROOT (navsim_logs/, sensor_blobs/)}"',
        "",
    ]
    for stage in stages:
        lines.append(f"{stage.name}() {{")
        lines.append(f"  # {stage.description}")
        if stage.new_folder is not None:
            folder = shell_word(stage.new_folder)
            lines += [f"  if [ -e {folder} ]; then",
                      f"    echo \"protocol.sh: {stage.name}: {stage.new_folder} exists (an "
                      "earlier run); move it away to train again\" >&2",
                      "    exit 1", "  fi"]
        for command in stage.commands:
            lines.append("  " + command_lines(command))
        lines.append("}")
        lines.append("")
    lines += [
        "stages=(\"$@\")",
        f"if [ ${{#stages[@]}} -eq 0 ]; then stages=({names}); fi",
        "for stage in \"${stages[@]}\"; do",
        "  case \"$stage\" in",
        "    " + names.replace(" ", "|") + ") echo \"== protocol: $stage\"; \"$stage\" ;;",
        f"    *) echo \"protocol.sh: unknown stage $stage (stages: {names})\" >&2; exit 2 ;;",
        "  esac",
        "done",
        "",
    ]
    return "\n".join(lines)


@dataclass(frozen=True)
class ProtocolFiles:
    """What `write_protocol` wrote."""

    script: Path
    agent_config: Path
    stages: Tuple[ProtocolStage, ...]


def write_protocol(settings: ProtocolSettings) -> ProtocolFiles:
    """Write ``out/protocol.sh`` (executable) and ``out/config/agent/<agent>.yaml``."""
    stages = protocol_stages(settings)
    out = Path(settings.out)
    agent_config = out / "config" / "agent" / f"{AGENT_CONFIG_NAME}.yaml"
    make_folder(agent_config.parent)
    write_text(agent_config, agent_config_text(settings))
    script = out / "protocol.sh"
    write_text(script, protocol_script(settings, stages))
    script.chmod(0o755)
    return ProtocolFiles(script, agent_config, tuple(stages))


def find_lightning_checkpoint(path: Path) -> Path:
    """The Lightning checkpoint of a NAVSIM run: ``path`` itself when it is a file, else the one
    ``.ckpt`` under ``path`` (a run's ``lightning_logs`` or output folder).

    Raises:
        FileNotFoundError: no checkpoint under ``path``.
        ValueError: several (name them; pass the one to export).
    """
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such checkpoint or run folder")
    found = sorted(path.rglob("*.ckpt"))
    if not found:
        raise FileNotFoundError(f"{path}: no Lightning checkpoint (*.ckpt) under it")
    if len(found) > 1:
        raise ValueError(f"{path}: {len(found)} Lightning checkpoints under it "
                         f"({', '.join(str(p) for p in found)}); pass the one to export")
    return found[0]


def script_folder(settings: ProtocolSettings) -> Path:
    """NAVSIM's script folder (its ``run_*.py``) under ``navsim_root``."""
    return Path(settings.navsim_root) / "navsim" / "planning" / "script"


def navsim_script_path(settings: ProtocolSettings, name: str) -> Optional[Path]:
    """``run_<name>.py`` of NAVSIM's tree, or None where the root does not have it."""
    path = script_folder(settings) / f"run_{name}.py"
    return path if path.is_file() else None
