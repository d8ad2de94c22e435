"""``--config FILE``: a saved config.json reruns its run; partial files and lists change what
they name; bad files are one-line errors naming the file and the key."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest
import torch

from stabledrive.checkpoint import load_checkpoint, save_checkpoint
from stabledrive.cli import main
from stabledrive.config import (MINI_CPU, StableDriveConfig, get_preset, read_config_file,
                                resolve_config, with_config_file)

TINY = ["model.d_model=32", "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
        "model.max_agents=16", "model.mamba.d_state=8", "train.batch_size=4",
        "train.segments_per_scene=2", "optim.warmup_steps=2", "train.log_every=1"]


def _write(path: Path, contents: object) -> Path:
    path.write_text(json.dumps(contents) if not isinstance(contents, str) else contents)
    return path


def _log_without_throughput(run: Path) -> list[dict[str, str]]:
    """The rows of DIR/train_log.csv without samples_per_s (a wall-clock rate)."""
    with (run / "train_log.csv").open() as handle:
        return [{k: v for k, v in row.items() if k != "samples_per_s"}
                for row in csv.DictReader(handle)]


def _train(cache: Path, out: Path, *extra: str) -> int:
    return main(["train", "--stage", "base", "--cache", str(cache), "--out", str(out),
                 "--no-progress", *extra])


def test_a_saved_config_json_reruns_its_run(mini_cache_dir, tmp_path) -> None:
    first = tmp_path / "first"
    sets = [part for item in TINY for part in ("--set", item)]
    assert _train(mini_cache_dir, first, "--steps", "3", *sets) == 0
    # Another preset underneath: the saved file names every field, so it does not matter.
    saved = StableDriveConfig.from_dict(json.loads((first / "config.json").read_text()))
    assert resolve_config("nuscenes-full", first / "config.json") == saved
    again = tmp_path / "again"
    assert _train(mini_cache_dir, again, "--preset", "nuscenes-full",
                  "--config", str(first / "config.json")) == 0
    assert (again / "config.json").read_text() == (first / "config.json").read_text()
    rows = _log_without_throughput(first)
    assert len(rows) == 3 and rows == _log_without_throughput(again)
    weights = load_checkpoint(first / "checkpoint.pt")["planner"]
    rerun = load_checkpoint(again / "checkpoint.pt")["planner"]
    assert weights.keys() == rerun.keys()
    assert all(torch.equal(weights[name], rerun[name]) for name in weights)


def test_a_checkpoint_without_the_dataset_section_still_resumes(mini_cache_dir, tmp_path,
                                                                capsys) -> None:
    # Checkpoints and config.json files written before ``dataset.version`` existed.
    run = tmp_path / "run"
    command = ["--preset", "nuscenes-full", "--steps", "2", "--set", "train.batch_size=4",
               "--set", "train.global_batch_size=0",
               *[part for item in TINY for part in ("--set", item)]]
    assert _train(mini_cache_dir, run, *command) == 0
    checkpoint = load_checkpoint(run / "checkpoint.pt")
    assert checkpoint["config"]["dataset"] == {"version": "v1.0-trainval"}
    del checkpoint["config"]["dataset"]
    save_checkpoint(run / "checkpoint.pt", checkpoint)
    assert StableDriveConfig.from_dict(checkpoint["config"]).dataset.version == "v1.0-mini"
    capsys.readouterr()
    assert _train(mini_cache_dir, run, *command) == 0
    assert "train base: step 2, resumed from step 2" in capsys.readouterr().out


def test_partial_files_and_lists_change_only_what_they_name(tmp_path) -> None:
    nested = _write(tmp_path / "nested.json", {"train": {"steps": 7}, "model.d_model": 128,
                                               "scaffold": {"d_model": 128}})
    cfg = with_config_file(MINI_CPU, nested)
    assert (cfg.train.steps, cfg.model.d_model, cfg.scaffold.d_model) == (7, 128, 128)
    assert cfg.optim == MINI_CPU.optim and cfg.model.plan_prior == MINI_CPU.model.plan_prior
    listed = _write(tmp_path / "list.json", ["train.steps=9", "model.memory=momentum"])
    assert with_config_file(MINI_CPU, listed).train.steps == 9
    # --set applies after the file; the data horizon carries the model's and the protocol's.
    cfg = resolve_config("mini-cpu", nested, ["train.steps=11"])
    assert cfg.train.steps == 11 and cfg.model.d_model == 128
    horizon = with_config_file(MINI_CPU, _write(tmp_path / "h.json",
                                                {"data": {"horizon_steps": 6}}))
    assert (horizon.model.horizon_steps, horizon.eval.horizon_steps) == (6, 6)


@pytest.mark.parametrize("contents, expected", [
    ({"train": {"stpes": 5}}, "'stpes' is not a field of train"),
    ({"trian": {"steps": 5}}, "'trian' is not a field of the root config"),
    (["train.steps=5", "model.d_modle=3"], "'d_modle' is not a field of model"),
    (["train.steps"], "expected section.field=value"),
    ({"train": {"steps": "many"}}, "config.train.steps: expected int, got 'many'"),
    ({"train": 5}, "'train' is a section, not a field"),
    ({"model": {"memory": "lstm"}}, "'lstm' is not one of"),
    ({"model": {"d_model": 30}}, "must be divisible by ModelConfig.num_heads"),
    ([5], "item 1 of the list is 5"),
    (3, "holds int; expected a mapping"),
    ("{\"train\": ", "not valid JSON"),
])
def test_bad_files_are_one_line_errors_naming_the_file(tmp_path, capsys, contents,
                                                       expected) -> None:
    path = _write(tmp_path / "bad.json", contents)
    assert _train(tmp_path / "no-cache", tmp_path / "out", "--config", str(path)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"config file {path}" in err and expected in err, err
    assert not (tmp_path / "out").exists()


def test_a_missing_file_and_yaml_without_pyyaml(tmp_path, capsys, monkeypatch) -> None:
    assert _train(tmp_path, tmp_path / "out", "--config", str(tmp_path / "absent.json")) == 2
    assert "absent.json: no such file" in capsys.readouterr().err
    path = _write(tmp_path / "run.yaml", "train:\n  steps: 5\n")
    monkeypatch.setitem(sys.modules, "yaml", None)  # as if PyYAML were not installed
    with pytest.raises(ValueError, match="run.yaml: a YAML file; install pyyaml to read YAML"):
        read_config_file(path)


def test_yaml_files_read_like_json(tmp_path) -> None:
    pytest.importorskip("yaml")
    path = _write(tmp_path / "run.yml", "train:\n  steps: 5\nmodel:\n  memory: momentum\n")
    cfg = with_config_file(MINI_CPU, path)
    assert cfg.train.steps == 5 and cfg.model.memory.value == "momentum"
    with pytest.raises(ValueError, match="run.yml: not valid YAML"):
        with_config_file(MINI_CPU, _write(path, "train: [1,\n"))


def test_lt_curate_reads_the_lt_section_of_a_config_file(tmp_path) -> None:
    from stabledrive.cli.data_lt import lt_config_from_overrides

    path = _write(tmp_path / "lt.json", {"lt": {"sustained_s": 1.5}, "train": {"steps": 3}})
    assert lt_config_from_overrides([], path).sustained_s == 1.5
    assert lt_config_from_overrides(["lt.sustained_s=2.0"], path).sustained_s == 2.0
    assert get_preset("mini-cpu").lt.sustained_s == 1.0
