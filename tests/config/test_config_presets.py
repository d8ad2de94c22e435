"""The presets resolve to the numbers they claim; the total batch is split over ranks."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from stabledrive.config import (
    MINI_CPU,
    NUSCENES_FULL,
    PRESETS,
    Perception,
    StableDriveConfig,
    TrainConfig,
    get_preset,
    replace,
    with_overrides,
)
from stabledrive.reproduce.plan import smm_init_note
from stabledrive.training.run import config_for_stage, train


def test_nuscenes_full_has_the_papers_numbers() -> None:
    cfg = get_preset("nuscenes-full")
    # The paper's implementation details: 11,720 updates per branch at a total batch of 24
    # (4 GPUs x 6), AdamW 1.5e-4, weight decay 1e-3, 500 warm-up updates, cosine, clip 25.
    assert cfg.reproduce.branch_steps == 11_720 and cfg.train.steps == 11_720
    assert cfg.train.global_batch_size == 24 and cfg.train.batch_size == 0
    assert cfg.train.rows_per_rank(4) == 6
    assert (cfg.optim.lr, cfg.optim.weight_decay) == (1.5e-4, 1e-3)
    assert (cfg.optim.warmup_steps, cfg.optim.grad_clip_norm) == (500, 25.0)
    assert cfg.reproduce.midpoint_alpha == 0.5 and cfg.model.history_frames == 1
    assert (cfg.reproduce.train_split, cfg.reproduce.eval_split) == ("train", "val")


def test_every_preset_trains_its_smm_initialisation() -> None:
    for name, cfg in PRESETS.items():
        assert cfg.reproduce.smm_init_steps > 0, name
        assert cfg.reproduce.cv_smm_init_steps > 0, name
    assert MINI_CPU.reproduce.smm_init_steps == 200
    assert "SHORTCUT" in smm_init_note(0) and "SHORTCUT" not in smm_init_note(200)


def test_total_batch_is_split_over_ranks_or_a_clear_error() -> None:
    train_cfg = TrainConfig(batch_size=0, global_batch_size=24)
    assert [train_cfg.rows_per_rank(n) for n in (1, 2, 3, 4, 8)] == [24, 12, 8, 6, 3]
    with pytest.raises(ValueError, match="global_batch_size=24 does not divide over 5 ranks"):
        train_cfg.rows_per_rank(5)
    assert TrainConfig(batch_size=8).rows_per_rank(4) == 8  # per rank: unchanged
    with pytest.raises(ValueError, match="exactly one of TrainConfig.batch_size"):
        TrainConfig(batch_size=8, global_batch_size=24)
    with pytest.raises(ValueError, match="exactly one of TrainConfig.batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="global_batch_size"):
        with_overrides(NUSCENES_FULL, ["train.batch_size=6"])
    assert with_overrides(NUSCENES_FULL, ["train.batch_size=6",
                                          "train.global_batch_size=0"]).train.batch_size == 6


def test_training_takes_the_per_rank_share(mini_cache, tmp_path) -> None:
    from stabledrive.checkpoint import load_checkpoint

    cfg = config_for_stage(MINI_CPU, "base", [
        "model.d_model=16", "model.num_heads=2", "model.num_blocks=1", "model.max_agents=8",
        "scaffold.d_model=16", "train.steps=1", "train.batch_size=0",
        "train.global_batch_size=3", "optim.warmup_steps=1"])
    result = train(cfg, "base", mini_cache, tmp_path, show_progress=False)
    checkpoint = load_checkpoint(result.checkpoint)
    assert checkpoint["extra"]["batch_size_per_rank"] == 3
    assert checkpoint["scheduler"]["data"][0]["memory"]["valid"].shape[0] == 3


def test_reproduce_help_says_which_numbers_are_the_papers() -> None:
    done = subprocess.run([sys.executable, "-m", "stabledrive", "reproduce", "--help"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0
    text = " ".join(done.stdout.split())
    assert "The paper's numbers: 11,720 updates per branch, total batch 24" in text
    assert "Ours: base 23,440 and SMM-init 5,860 updates" in text
    assert "every budget is ours" in text


def test_mini_cpu_is_the_main_fold_and_mini_cpu_full_the_whole_protocol() -> None:
    fast, full = get_preset("mini-cpu"), get_preset("mini-cpu-full")
    assert (fast.reproduce.cv_folds, fast.reproduce.history_frames) == (0, (1,))
    assert (full.reproduce.cv_folds, full.reproduce.history_frames) == (5, (1, 2, 4))
    assert fast.reproduce.seeds == () and (full.train.seed, *full.reproduce.seeds) == (0, 1, 2)
    # Everything else is the same: the main fold's tables of both presets are one run's.
    assert replace(full, reproduce=replace(full.reproduce, cv_folds=0, history_frames=(1,),
                                           seeds=())) == fast
    done = subprocess.run([sys.executable, "-m", "stabledrive", "reproduce", "--help"],
                          capture_output=True, text=True, timeout=60, check=False)
    text = " ".join(done.stdout.split())
    assert "mini-cpu-full mini-cpu plus the 2- and 4-frame history study" in text
    assert "mini-cpu | mini-cpu-full | nuscenes-full" in text


def test_camera_learn_is_the_readme_learning_check() -> None:
    # README "learning check": camera-smoke's front end at 192 x 64, 900 single-frame anchors,
    # the heatmap head, 150 steps at batch 4 (one row per scene segment) on 2 threads
    cfg = get_preset("camera-learn")
    smoke = get_preset("camera-smoke")
    assert (cfg.perception.images.image_width, cfg.perception.images.image_height) == (192, 64)
    assert (cfg.perception.detector.num_anchors,
            cfg.perception.detector.num_temporal_instances) == (900, 0)
    assert cfg.perception.loss.heatmap_weight == 1.0 and smoke.perception.loss.heatmap_weight == 0
    assert (cfg.train.steps, cfg.train.batch_size, cfg.train.segments_per_scene,
            cfg.train.num_threads) == (150, 4, 4, 2)
    assert (cfg.optim.lr, cfg.optim.warmup_steps) == (smoke.optim.lr, 50)
    assert cfg.perception.backbone == smoke.perception.backbone
    assert cfg.perception.map == smoke.perception.map


def test_camera_presets_read_no_pose_history_and_sparsedrive_refuses_the_ablation() -> None:
    """The camera presets keep the ego-past-poses input off (upstream's ego instance reads
    none); the compact planner takes the ablation, SparseDrive-S refuses it by name."""
    for name, cfg in PRESETS.items():
        if cfg.model.perception == Perception.CAMERA:
            assert not cfg.model.ego_history_input, name
            assert cfg.model.plan_prior.value == "anchor", name
    ablation = ["model.ego_history_input=true", "model.plan_prior=velocity"]
    assert with_overrides(get_preset("camera-smoke"), ablation).model.ego_history_input
    with pytest.raises(ValueError, match=r"model.ego_history_input=true is an ablation of the "
                                         r"compact camera planner"):
        with_overrides(get_preset("sparsedrive-smoke"), ablation)


def test_presets_are_complete_so_the_commands_add_nothing(monkeypatch, tmp_path, capsys) -> None:
    import stabledrive.reproduce
    from stabledrive.cli import main
    from stabledrive.cli.reproduce import REPRODUCE_PRESETS

    camera = {"camera-smoke", "camera-learn", "sparsedrive-smoke", "nuscenes-full-camera"}
    for name, cfg in PRESETS.items():
        assert (cfg.model.perception == Perception.CAMERA) == (name in camera), name
        full = name.startswith("nuscenes-full")
        assert cfg.dataset.version == ("v1.0-trainval" if full else "v1.0-mini"), name
    handed = []

    class Recorded:  # the one Reproduction: the perception kind is the config's
        def __init__(self, cfg, run_dir, dataroot, version, **kwargs) -> None:
            handed.append((cfg, version))

        def run(self) -> str:
            return "summary"

    monkeypatch.setattr(stabledrive.reproduce, "Reproduction", Recorded)
    for name in REPRODUCE_PRESETS:
        assert main(["reproduce", "--preset", name, "--out", str(tmp_path), "--device",
                     "cpu"]) == 0
        cfg, version = handed.pop()
        assert cfg == get_preset(name) and version == cfg.dataset.version, name
    # --version overrides the preset's release, and the resolved config says so.
    assert main(["reproduce", "--preset", "camera-smoke", "--version", "v1.0-trainval",
                 "--out", str(tmp_path), "--device", "cpu"]) == 0
    cfg, version = handed.pop()
    assert cfg.model.perception == Perception.CAMERA
    assert version == cfg.dataset.version == "v1.0-trainval"
    # (the run writes it to RUN_DIR/config.json; stdout's one line names the override)
    assert '+ dataset.version="v1.0-trainval";' in capsys.readouterr().out


def test_every_preset_survives_its_json_form() -> None:
    # e.g. the SparseDrive loss's per-class box weights, tuple[tuple[int, tuple[float, ...]]]
    for name, cfg in PRESETS.items():
        assert StableDriveConfig.from_dict(json.loads(cfg.to_json())) == cfg, name
