"""``stabledrive navsim protocol``: the StableDrive protocol on NAVSIM as a script of NAVSIM's
own Hydra runs (cache -> T0 / T1 with matched budgets -> export -> retire -> midpoint), read back
the way bash runs it."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import Dict, List

import pytest
import torch

from stabledrive.checkpoint import load_checkpoint
from stabledrive.cli import main
from stabledrive.navsim import camera_agent as ca
from stabledrive.navsim import protocol as pr

LOG = "n015-2018-10-08-15-36-50+0800"
SIX = ["cam_f0", "cam_l0", "cam_l1", "cam_r0", "cam_r1", "cam_b0"]
STEPS = 7
BASH = shutil.which("bash") or "bash"


@pytest.fixture()
def navsim_root(tmp_path) -> Path:
    """A folder laid out as NAVSIM's devkit root (the scripts need not run here)."""
    scripts = tmp_path / "navsim_root" / "navsim" / "planning" / "script"
    scripts.mkdir(parents=True)
    for name in ("run_training.py", "run_dataset_caching.py"):
        (scripts / name).write_text("")
    return tmp_path / "navsim_root"


def _write(navsim_root: Path, tmp_path: Path, *extra: str) -> Path:
    init = tmp_path / "init.pt"
    init.write_bytes(b"only its existence is checked here")
    out = tmp_path / "protocol"
    assert main(["navsim", "protocol", "--navsim-root", str(navsim_root), "--init", str(init),
                 "--steps", str(STEPS), "--out", str(out), "--cameras", *SIX, "--split", "mini",
                 "--log", LOG, "--no-route", "--agent-override", "optim.warmup_steps=0",
                 "--worker", "sequential", *extra]) == 0
    return out / "protocol.sh"


def _stage_commands(script: Path) -> Dict[str, List[List[str]]]:
    """Stage -> its commands (argv each, split as bash would; ``$NAVSIM_EXP_ROOT`` left as
    text) of the script's shell functions."""
    text = script.read_text().replace("\\\n", " ")
    stages = {}
    for name, body in re.findall(r"^(\w+)\(\) \{\n(.*?)^\}", text, flags=re.S | re.M):
        body = re.sub(r"^  if \[ -e .*?^  fi\n", "", body, flags=re.S | re.M)  # the guard
        lines = [line for line in body.splitlines() if line.strip()
                 and not line.strip().startswith("#")]
        stages[name] = [shlex.split(line.replace('"$NAVSIM_EXP_ROOT"', "EXP")) for line in lines]
    return stages


def _overrides(argv: List[str]) -> Dict[str, str]:
    return dict(word.split("=", 1) for word in argv if "=" in word)


def test_the_script_runs_the_stages_in_order_with_matched_budgets(navsim_root, tmp_path):
    script = _write(navsim_root, tmp_path)
    stages = _stage_commands(script)
    assert list(stages) == ["cache", "t0", "t1", "export_t0", "export_t1", "retire", "midpoint"]
    assert all(len(commands) == 1 for commands in stages.values())
    (cache,), (t0,), (t1,) = stages["cache"], stages["t0"], stages["t1"]
    scripts = navsim_root / "navsim" / "planning" / "script"
    assert cache[:2] == ["python", str(scripts / "run_dataset_caching.py")]
    # The training: our stream trainer (memory carried across a log's frames) by default.
    assert t0[:3] == t1[:3] == ["python", "-m", pr.STREAM_TRAINER_MODULE]
    a, b = _overrides(t0), _overrides(t1)
    assert len(a) == len(t0) - 3 and set(a) == set(b)  # every other word is an override
    assert a["agent.stage"] == "smm" and b["agent.stage"] == "msts"
    assert (a["experiment_name"], b["experiment_name"]) == ("stabledrive_t0", "stabledrive_t1")
    differing = {key for key in a if a[key] != b[key]}
    assert differing == {"agent.stage", "experiment_name"}  # matched budgets, same init
    assert a["+trainer.params.max_steps"] == str(STEPS)
    assert json.loads(a["agent.overrides"]) == [f"train.steps={STEPS}", "optim.warmup_steps=0"]
    assert a["trainer.params.max_epochs"] == "-1" and a["trainer.params.precision"] == "32"
    assert a["agent.init_checkpoint"] == str((tmp_path / "init.pt").resolve())
    assert a["use_cache_without_dataset"] == "true" and a["force_cache_computation"] == "false"
    assert a["cache_path"] == _overrides(cache)["cache_path"] == "EXP/stabledrive_feature_cache"
    assert a["train_logs"] == a["val_logs"] == f"[{LOG}]"
    assert a["train_test_split.scene_filter.has_route"] == "false"
    assert a["worker"] == _overrides(cache)["worker"] == "sequential"
    config = tmp_path / "protocol" / "config"
    assert a["hydra.searchpath"] == (f"[{pr.NAVSIM_CONFIG_PACKAGE},file://{config.resolve()}]")
    assert (config / "agent" / f"{pr.AGENT_CONFIG_NAME}.yaml").is_file()
    # export -> retire -> midpoint chain the files: T0 and T1 from their own run folders.
    out = (tmp_path / "protocol").resolve()
    for stage, agent_stage in pr.TRAINING_STAGES.items():
        (export,) = stages[f"export_{stage}"]
        assert export[:3] == ["stabledrive", "navsim", "export"]
        assert export[3] == f"EXP/stabledrive_{stage}/{pr.RUN_UID}/lightning_logs"
        assert _overrides(t0 if stage == "t0" else t1)["experiment_uid"] == pr.RUN_UID
        assert export[export.index("--stage") + 1] == agent_stage
        assert export[export.index("--out") + 1] == str(out / f"{stage}.pt")
        given = [export[i + 1] for i, word in enumerate(export) if word == "--agent-override"]
        assert given == json.loads(a["agent.overrides"])
    (retire,) = stages["retire"]
    assert retire[:4] == ["stabledrive", "ckpt", "retire", str(out / "t1.pt")]
    (merge,) = stages["midpoint"]
    assert merge[3:5] == [str(out / "t0.pt"), str(out / "t1_off.pt")]
    assert merge[merge.index("--alpha") + 1] == "0.5"


def test_the_trainer_is_a_choice_with_the_same_overrides(navsim_root, tmp_path):
    """``--trainer navsim`` runs NAVSIM's run_training.py with the stream trainer's overrides
    word for word; ``--segment-length`` reaches the stream trainer, ``--frame-interval`` every
    run's scene filter (the cache's too)."""
    for name in ("stream", "navsim"):
        (tmp_path / name).mkdir()
    stream = _stage_commands(_write(navsim_root, tmp_path / "stream", "--segment-length", "7",
                                    "--frame-interval", "1"))
    navsim = _stage_commands(_write(navsim_root, tmp_path / "navsim", "--trainer", "navsim",
                                    "--frame-interval", "1"))
    scripts = navsim_root / "navsim" / "planning" / "script"
    for stage in ("t0", "t1"):
        (words,), (theirs,) = stream[stage], navsim[stage]
        assert words[:5] == ["python", "-m", pr.STREAM_TRAINER_MODULE, "--segment-length", "7"]
        assert theirs[:2] == ["python", str(scripts / "run_training.py")]
        assert [word.replace("/stream/", "/navsim/") for word in words[5:]] == theirs[2:]
        assert _overrides(theirs)["train_test_split.scene_filter.frame_interval"] == "1"
    assert _overrides(stream["cache"][0])["train_test_split.scene_filter.frame_interval"] == "1"
    assert stream["cache"][0][:2] == navsim["cache"][0][:2]  # NAVSIM's caching either way


def test_an_smm_init_run_comes_first_and_t0_t1_start_from_its_export(navsim_root, tmp_path):
    """``--init-steps``: SMM-init trains from the NAVSIM initialisation for its own budget;
    T0 and T1 start from its export, their budgets still matched."""
    stages = _stage_commands(_write(navsim_root, tmp_path, "--init-steps", "3"))
    assert list(stages) == ["cache", "smm_init", "export_smm_init", "t0", "t1", "export_t0",
                            "export_t1", "retire", "midpoint"]
    init, t0, t1 = (_overrides(stages[name][0]) for name in ("smm_init", "t0", "t1"))
    (export,) = stages["export_smm_init"]
    exported = str((tmp_path / "protocol" / "smm_init.pt").resolve())
    assert init["agent.stage"] == "smm-init" and init["+trainer.params.max_steps"] == "3"
    assert init["agent.init_checkpoint"] == str((tmp_path / "init.pt").resolve())
    assert json.loads(init["agent.overrides"]) == ["train.steps=3", "optim.warmup_steps=0"]
    assert export[3] == f"EXP/stabledrive_smm_init/{pr.RUN_UID}/lightning_logs"
    assert export[export.index("--stage") + 1] == "smm-init"
    assert export[export.index("--out") + 1] == exported
    assert t0["agent.init_checkpoint"] == t1["agent.init_checkpoint"] == exported
    assert {key for key in t0 if t0[key] != t1[key]} == {"agent.stage", "experiment_name"}
    assert t0["+trainer.params.max_steps"] == str(STEPS)


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")
def test_bash_passes_each_word_as_written(navsim_root, tmp_path):
    """The script run by bash with a launcher that prints its arguments: the Hydra overrides
    arrive as the test above read them, ``$NAVSIM_EXP_ROOT`` expanded; an unknown stage is
    refused."""
    script = _write(navsim_root, tmp_path, "--launcher", "printf '%s\\n'",
                    "--stabledrive", "printf '%s\\n'")
    env = {**os.environ, "NAVSIM_EXP_ROOT": str(tmp_path / "exp root"),
           "OPENSCENE_DATA_ROOT": str(tmp_path)}
    done = subprocess.run([BASH, str(script), "t1", "export_t1"], capture_output=True,
                          text=True, env=env, check=True)
    printed: Dict[str, List[str]] = {}
    for line in done.stdout.splitlines():
        if line.startswith("== protocol: "):
            current = printed.setdefault(line[len("== protocol: "):], [])
        else:
            current.append(line)
    root = str(tmp_path / "exp root")
    expected = {stage: [word.replace("EXP", root, 1) if word.startswith(("EXP", "cache_path="))
                        else word for word in _stage_commands(script)[stage][0][2:]]
                for stage in ("t1", "export_t1")}
    assert printed == expected
    assert _overrides(printed["t1"])["cache_path"] == f"{root}/stabledrive_feature_cache"
    assert printed["export_t1"][2] == f"{root}/stabledrive_t1/{pr.RUN_UID}/lightning_logs"
    again = subprocess.run([BASH, str(script), "t1"], capture_output=True, text=True, env=env)
    assert again.returncode == 0  # printf made no run folder
    (tmp_path / "exp root" / "stabledrive_t1" / pr.RUN_UID).mkdir(parents=True)
    again = subprocess.run([BASH, str(script), "t1"], capture_output=True, text=True, env=env)
    assert again.returncode == 1 and "stabledrive_t1/run exists" in again.stderr, again.stderr
    assert again.stdout == "== protocol: t1\n"  # NAVSIM's script did not start
    refused = subprocess.run([BASH, str(script), "t2"], capture_output=True, text=True, env=env)
    assert refused.returncode == 2 and "unknown stage t2" in refused.stderr
    unset = subprocess.run([BASH, str(script), "t0"], capture_output=True, text=True,
                           env={k: v for k, v in env.items() if k != "NAVSIM_EXP_ROOT"})
    assert unset.returncode != 0 and "set NAVSIM_EXP_ROOT" in unset.stderr


@pytest.mark.parametrize("extra, message", [
    (["--steps", "0"], "steps: expected a positive"),
    (["--init-steps", "-1"], "init_steps: expected >= 0"),
    (["--agent-override", "train.steps=3"], "not train.steps"),
    (["--cameras", "cam_f9"], "cameras: expected a non-empty subset"),
    (["--log", 'a"b'], "cannot go into a Hydra override"),
    (["--experiment-prefix", "a b"], "experiment_prefix 'a b'"),
    (["--segment-length", "0"], "segment_length: expected a positive"),
    (["--frame-interval", "0"], "frame_interval: expected a positive"),
])
def test_bad_settings_are_one_line_errors(navsim_root, tmp_path, capsys, extra, message):
    init = tmp_path / "init.pt"
    init.write_bytes(b"")
    status = main(["navsim", "protocol", "--navsim-root", str(navsim_root), "--init", str(init),
                   "--steps", "5", "--out", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "out").exists()


def test_hydra_values_are_quoted_or_refused():
    assert pr.hydra_value("n015-2018-10-08-15-36-50+0800") == "n015-2018-10-08-15-36-50+0800"
    assert pr.hydra_value("/a b/c,d") == '"/a b/c,d"'
    assert pr.hydra_list(["train.steps=2", "x"]) == '["train.steps=2",x]'
    for bad in ('a"b', "a\\b", "a\nb"):
        with pytest.raises(ValueError, match="cannot go into a Hydra override"):
            pr.hydra_value(bad)


def test_a_folder_without_navsims_scripts_is_refused(tmp_path, capsys):
    (tmp_path / "init.pt").write_bytes(b"")
    status = main(["navsim", "protocol", "--navsim-root", str(tmp_path), "--init",
                   str(tmp_path / "init.pt"), "--steps", "5", "--out", str(tmp_path / "out")])
    assert status == 2 and "run_training.py" in capsys.readouterr().err


def test_export_finds_the_runs_checkpoint_and_writes_ours(tmp_path, capsys):
    """``navsim export`` of a run folder: the one Lightning checkpoint under it becomes our
    checkpoint (stage, step, planner tensors); two checkpoints are refused by name."""
    cfg = ca.agent_config("sparsedrive-smoke", "smm", ["optim.warmup_steps=0"], len(SIX))
    from stabledrive.models.sparsedrive.planner import SparseDrivePlanner

    torch.manual_seed(0)
    planner = SparseDrivePlanner(cfg.sparsedrive, cfg.model).state_dict()
    run = tmp_path / "run" / "lightning_logs" / "version_0" / "checkpoints"
    run.mkdir(parents=True)
    torch.save({"state_dict": {f"agent.model.{k}": v for k, v in planner.items()},
                "global_step": 3, "epoch": 0}, run / "epoch=0-step=3.ckpt")
    args = ["navsim", "export", str(tmp_path / "run"), "--stage", "smm", "--cameras", *SIX,
            "--agent-override", "optim.warmup_steps=0", "--out", str(tmp_path / "t0.pt")]
    assert main(args) == 0
    exported = load_checkpoint(tmp_path / "t0.pt")
    assert exported["stage"] == "smm" and exported["step"] == 3
    assert exported["extra"]["navsim"]["cameras"] == SIX
    assert set(exported["planner"]) == set(planner)
    assert all(torch.equal(exported["planner"][k], v) for k, v in planner.items())
    assert main(args) == 2 and "exists" in capsys.readouterr().err
    (run / "epoch=0-step=4.ckpt").write_bytes(b"")
    assert main([*args, "--force"]) == 2
    assert "2 Lightning checkpoints" in capsys.readouterr().err


def _navsim_root() -> Path:
    """NAVSIM's tree with its scripts (``STABLEDRIVE_NAVSIM_SRC`` or an installed ``navsim``),
    where Hydra and Lightning import too; else a skip."""
    import importlib.util

    for name in ("hydra", "omegaconf", "pytorch_lightning"):
        if importlib.util.find_spec(name) is None:
            pytest.skip(f"{name} not importable (NAVSIM's scripts need it)")
    source = os.environ.get("STABLEDRIVE_NAVSIM_SRC")
    if source is None:
        spec = importlib.util.find_spec("navsim")
        if spec is None or spec.origin is None:
            pytest.skip("NAVSIM not installed and STABLEDRIVE_NAVSIM_SRC not set")
        source = str(Path(spec.origin).parents[1])
    if not (Path(source) / "navsim" / "planning" / "script" / "run_training.py").is_file():
        pytest.skip(f"{source}: no navsim/planning/script/run_training.py")
    return Path(source)


def _first_stages_on_the_mini_log(dataroot, nusc, tmp_path, steps: int, *extra: str
                                  ) -> tuple:
    """Write the protocol for the mini log (CPU, ``steps`` optimiser steps, ``extra``
    options) and run its ``cache``, ``t0`` and ``export_t0`` stages with NAVSIM's code (nuPlan's
    names stood in where it is absent, `helpers.navsim_script`): the ``train/loss_step`` values
    NAVSIM's Lightning module logged, the initial planner and the exported T0."""
    import sys

    from stabledrive.checkpoint import save_checkpoint
    from stabledrive.config import to_dict
    from stabledrive.models.sparsedrive.planner import SparseDrivePlanner
    from stabledrive.navsim.mini_log import build_mini_log

    source = _navsim_root()
    repo = Path(__file__).resolve().parents[2]
    log = build_mini_log(dataroot, tmp_path / "openscene", nusc=nusc)
    cfg = ca.agent_config("sparsedrive-smoke", "smm", ["optim.warmup_steps=0"], len(SIX))
    torch.manual_seed(0)
    init = SparseDrivePlanner(cfg.sparsedrive, cfg.model).state_dict()
    save_checkpoint(tmp_path / "init.pt", {"config": to_dict(cfg), "stage": "smm-init",
                                           "step": 0, "planner": init})
    out = tmp_path / "protocol"
    assert main(["navsim", "protocol", "--navsim-root", str(source), "--init",
                 str(tmp_path / "init.pt"), "--steps", str(steps), "--out", str(out),
                 "--cameras", *SIX,
                 "--split", "mini", "--log", LOG, "--no-route", "--accelerator", "cpu",
                 "--num-workers", "0", "--agent-override", "optim.warmup_steps=0",
                 "--worker", "sequential", *extra,
                 "--launcher", shlex.join([sys.executable,
                                           str(repo / "tests/helpers/navsim_script.py")]),
                 "--stabledrive", shlex.join([sys.executable, "-m", "stabledrive"])]) == 0
    exp = tmp_path / "exp"
    python_path = os.pathsep.join(filter(None, [str(repo / "src"),
                                                os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "NAVSIM_EXP_ROOT": str(exp), "PYTHONPATH": python_path,
           "OPENSCENE_DATA_ROOT": str(log.logs_folder.parents[1]),
           "NUPLAN_MAPS_ROOT": str(tmp_path / "no_maps"), "STABLEDRIVE_NAVSIM_SRC": str(source)}
    done = subprocess.run([BASH, str(out / "protocol.sh"), "cache", "t0", "export_t0"],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    (metrics,) = (exp / "stabledrive_t0" / pr.RUN_UID).rglob("metrics.csv")
    rows = [line.split(",") for line in metrics.read_text().splitlines()]
    column = rows[0].index("train/loss_step")
    losses = [float(row[column]) for row in rows[1:] if row[column]]
    return losses, init, load_checkpoint(out / "t0.pt"), done.stdout


@pytest.mark.slow
def test_the_first_stages_run_navsims_own_scripts_on_the_mini_log(dataroot, nusc, tmp_path):
    """The written script's ``cache``, ``t0`` and ``export_t0`` stages with ``--trainer
    navsim``: NAVSIM's own run_dataset_caching.py and run_training.py (Hydra, Lightning) on the
    mini log, 2 optimiser steps on CPU: the loss NAVSIM logs falls and the exported T0 holds
    the trained planner. 60-135 s; skipped without NAVSIM's scripts (CI)."""
    losses, init, exported, _ = _first_stages_on_the_mini_log(dataroot, nusc, tmp_path, 2,
                                                              "--trainer", "navsim")
    assert len(losses) == 2 and losses[1] < losses[0], losses
    assert exported["stage"] == "smm" and exported["step"] == 2
    assert set(exported["planner"]) == set(init)
    assert any(not torch.equal(exported["planner"][k], v) for k, v in init.items()
               if v.is_floating_point())


@pytest.mark.slow
def test_the_stream_trainer_runs_with_navsims_code_on_the_mini_log(dataroot, nusc, tmp_path):
    """The same stages with the default stream trainer (``python -m stabledrive.navsim.train``:
    NAVSIM's config, CacheOnlyDataset, AgentLightningModule and Trainer, the memory carried
    across the log's frames) on the mini log cut one cycle apart (``--frame-interval 1``: 28
    samples), 2 rows walking segments of 7: the loss falls over 4 steps and the exported T0
    holds the trained planner. 60-135 s; skipped without NAVSIM's scripts (CI)."""
    losses, init, exported, stdout = _first_stages_on_the_mini_log(
        dataroot, nusc, tmp_path, 4, "--frame-interval", "1", "--segment-length", "7",
        "--batch-size", "2")
    assert "28 training samples in 4 stream segments" in stdout, stdout[-2000:]
    assert len(losses) == 4 and losses[-1] < 0.9 * losses[0], losses
    assert exported["stage"] == "smm" and exported["step"] == 4
    assert any(not torch.equal(exported["planner"][k], v) for k, v in init.items()
               if v.is_floating_point())
