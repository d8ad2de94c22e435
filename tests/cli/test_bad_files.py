"""Truncated and empty user files become the CLI's one-line error, never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from stabledrive.cli import main as cli_main
from stabledrive.evaluation.evaluate import evaluated_indices, reference_plans


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    path.write_bytes(b"" if how == "empty" else data[: len(data) // 2])


def _one_line_error(argv: list[str], capsys: pytest.CaptureFixture, *expected: str) -> str:
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for text in expected:
        assert text in err, err
    return err


@pytest.fixture(scope="module")
def predictions(mini_cache, tmp_path_factory) -> Path:
    idx = evaluated_indices(mini_cache, mini_cache.split_indices("mini_val"))
    path = tmp_path_factory.mktemp("pred") / "plans.npz"
    np.savez_compressed(path, sample_tokens=mini_cache.arrays["sample_token"][idx],
                        plans=reference_plans(mini_cache, idx, "constant-velocity"))
    return path


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_predictions(mini_cache_dir, predictions, tmp_path, capsys, how) -> None:
    bad = tmp_path / "plans.npz"
    shutil.copy(predictions, bad)
    _damage(bad, how)
    _one_line_error(["eval", "--cache", str(mini_cache_dir), "--predictions", str(bad),
                     "--out", str(tmp_path / "out")], capsys, str(bad), "truncated or corrupt")
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize("name", ["samples.npz", "manifest.json"])
@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_cache(mini_cache_dir, tmp_path, capsys, name, how) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(mini_cache_dir, cache)
    _damage(cache / name, how)
    _one_line_error(["data", "info", "--cache", str(cache)], capsys, str(cache / name),
                    "truncated or empty")


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_checkpoint(tmp_path, capsys, how) -> None:
    path = tmp_path / "model.pt"
    torch.save({"format": "stabledrive-checkpoint", "planner": {"w": torch.zeros(4096)}}, path)
    _damage(path, how)
    _one_line_error(["ckpt", "inspect", str(path)], capsys, str(path), "corrupt or truncated")
    _one_line_error(["ckpt", "retire", str(path), "--out", str(tmp_path / "r.pt")], capsys,
                    str(path))
    assert not (tmp_path / "r.pt").exists()


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_lt_subset(mini_cache_dir, tmp_path, capsys, how) -> None:
    manifest = tmp_path / "lt.json"
    assert cli_main(["data", "lt-curate", "--cache", str(mini_cache_dir), "--split", "mini_val",
                     "--scene-rule", "off", "--out", str(manifest)]) == 0
    capsys.readouterr()
    json.loads(manifest.read_text())
    _damage(manifest, how)
    _one_line_error(["eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--subset",
                     str(manifest), "--out", str(tmp_path / "out")], capsys, str(manifest),
                    "truncated or empty")


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_compared_metrics(mini_cache_dir, tmp_path, capsys, how) -> None:
    for name in ("a", "b"):
        assert cli_main(["eval", "--cache", str(mini_cache_dir), "--planner", "stationary",
                         "--out", str(tmp_path / name)]) == 0
    capsys.readouterr()
    _damage(tmp_path / "b" / "metrics.json", how)
    _one_line_error(["eval", "compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out",
                     str(tmp_path / "cmp")], capsys, "metrics.json", "truncated or empty")


@pytest.mark.parametrize("argv, expected", [
    (["--planner", "gt"], "--cache is required"),
    (["--cache", "{cache}"], "give exactly one of --predictions, --planner, --checkpoint"),
    (["--cache", "{cache}", "--planner", "gt", "--split", "no_such_split"], "unknown split"),
    (["--cache", "{missing}", "--planner", "gt"], "not a planning cache"),
    (["--cache", "{cache}", "--predictions", "{missing}"], "predictions file not found"),
    (["--cache", "{cache}", "--planner", "gt", "--subset", "{missing}"], "no such LT manifest"),
])
def test_eval_argument_errors(mini_cache_dir, tmp_path, capsys, argv, expected) -> None:
    values = {"cache": str(mini_cache_dir), "missing": str(tmp_path / "missing")}
    argv = [a.format(**values) for a in argv]
    _one_line_error(["eval", *argv, "--out", str(tmp_path / "out")], capsys,
                    "stabledrive eval: error:", expected)
    assert not (tmp_path / "out").exists()


def test_eval_compare_without_runs_is_a_usage_error(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["eval", "compare", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "stabledrive eval compare: error: the following arguments are required: RUN_DIR" in err
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_eval_two_sources_are_refused_by_the_parser(mini_cache_dir, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--predictions",
                  "x.npz", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "not allowed with argument --planner" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def _broken_checkpoint(good: dict, how: str) -> dict:
    """A copy of the checkpoint dict ``good`` broken in one way (its config deep-copied)."""
    broken = {**good, "config": json.loads(json.dumps(good["config"])),
              "planner": dict(good["planner"])}
    planner = broken["planner"]
    if how == "missing planner":
        del broken["planner"]
    elif how == "bad stage":
        broken["stage"] = "final"
    elif how == "config field of the wrong type":
        broken["config"]["model"]["d_model"] = "wide"
    elif how == "unknown config key":
        broken["config"]["model"]["colour"] = 3
    elif how == "config section not a mapping":
        broken["config"]["model"] = [1]
    elif how == "no anchors":
        del planner["anchors"]
    elif how == "tensor of another shape":
        name = next(n for n, t in planner.items() if t.dim() == 2 and n != "anchors")
        planner[name] = torch.zeros(3, 3)
    elif how == "missing tensor":
        del planner[next(n for n in planner if n != "anchors")]
    return broken


CHECKPOINT_BREAKS = ["missing planner", "bad stage", "config field of the wrong type",
                     "unknown config key", "config section not a mapping", "no anchors",
                     "tensor of another shape", "missing tensor"]


@pytest.fixture(scope="module")
def oracle_checkpoint(tmp_path_factory) -> dict:
    pytest.importorskip("torchvision")  # the helpers build camera planners too
    from helpers.camera_checkpoints import save_oracle_checkpoint

    path = save_oracle_checkpoint(tmp_path_factory.mktemp("ckpt") / "base.pt")
    return torch.load(path, weights_only=True)


@pytest.mark.parametrize("how", CHECKPOINT_BREAKS)
def test_a_broken_checkpoint_is_named_in_one_line(mini_cache_dir, oracle_checkpoint, tmp_path,
                                                  capsys, how) -> None:
    """Every error about a checkpoint names its file: wrong keys, a bad config field, missing
    or misshapen tensors (``eval --checkpoint``; truncated files: `test_checkpoint`)."""
    path = tmp_path / "broken.pt"
    torch.save(_broken_checkpoint(oracle_checkpoint, how), path)
    err = _one_line_error(["eval", "--cache", str(mini_cache_dir), "--checkpoint", str(path),
                           "--out", str(tmp_path / "out"), "--no-progress"], capsys, str(path))
    assert not (tmp_path / "out" / "metrics.json").exists(), err


def test_a_retired_checkpoint_that_does_not_load_names_the_input(oracle_checkpoint, tmp_path,
                                                                 capsys) -> None:
    """``ckpt retire``: the strict load of the result names the input file."""
    broken = _broken_checkpoint(oracle_checkpoint, "tensor of another shape")
    broken["stage"] = "msts"
    broken["scaffold"] = {"w": torch.zeros(2)}
    path = tmp_path / "t1.pt"
    torch.save(broken, path)
    _one_line_error(["ckpt", "retire", str(path), "--out", str(tmp_path / "r.pt")], capsys,
                    f"checkpoint {path}: the tensors do not fit")
    assert not (tmp_path / "r.pt").exists()


def test_merging_checkpoints_of_other_models_names_both_files(oracle_checkpoint, tmp_path,
                                                              capsys) -> None:
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    torch.save(oracle_checkpoint, a)
    other = _broken_checkpoint(oracle_checkpoint, "none")
    other["config"]["model"]["dropout"] = 0.5
    torch.save(other, b)
    _one_line_error(["ckpt", "merge", str(a), str(b), "--out", str(tmp_path / "m.pt")], capsys,
                    f"A = {a}, B = {b}: cannot merge", "model.dropout")


def test_merging_state_dicts_that_do_not_match_is_one_line_naming_both_files(
        oracle_checkpoint, tmp_path, capsys) -> None:
    from stabledrive.checkpoint import StateDictMismatchError, merge_checkpoints

    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    torch.save(oracle_checkpoint, a)
    other = _broken_checkpoint(oracle_checkpoint, "missing tensor")  # two problems at once
    resized = next(n for n, t in other["planner"].items() if t.dim() == 2 and n != "anchors")
    other["planner"][resized] = torch.zeros(3, 3)
    torch.save(other, b)
    err = _one_line_error(["ckpt", "merge", str(a), str(b), "--out", str(tmp_path / "m.pt")],
                          capsys, f"A = {a}, B = {b}: cannot merge state dicts: ",
                          "1 names only in A: [", "; 1 shape mismatches (A vs B): [")
    assert len(err) < 400, err  # the first few names, not every one
    assert not (tmp_path / "m.pt").exists()
    # Code that wants every name reads them from the error.
    with pytest.raises(StateDictMismatchError) as error:
        merge_checkpoints(a, b, 0.5, tmp_path / "m.pt")
    missing = [n for n in oracle_checkpoint["planner"] if n not in other["planner"]]
    assert error.value.problems["names only in A"] == missing
    assert list(error.value.problems) == ["names only in A", "shape mismatches (A vs B)"]
    assert error.value.problems["shape mismatches (A vs B)"][0].startswith(f"{resized} ")


def _edit_manifest(cache: Path, how: str) -> Path:
    manifest = json.loads((cache / "manifest.json").read_text())
    if how == "no data_config":
        del manifest["data_config"]
    elif how == "data_config field of the wrong type":
        manifest["data_config"]["horizon_steps"] = "twelve"
    elif how == "unknown data_config key":
        manifest["data_config"]["colour"] = 3
    elif how == "splits not a mapping":
        manifest["splits"] = ["mini_val"]
    (cache / "manifest.json").write_text(json.dumps(manifest))
    return cache / "manifest.json"


def _edit_arrays(cache: Path, how: str) -> Path:
    with np.load(cache / "samples.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    if how == "missing array":
        del arrays["ego_future_xy"]
    elif how == "ragged rows disagree":
        arrays["agent_xy"] = arrays["agent_xy"][:-1]
    elif how == "per-sample rows disagree":
        arrays["ego_future_mask"] = arrays["ego_future_mask"][:-2]
    np.savez(cache / "samples.npz", **arrays)
    return cache / "samples.npz"


@pytest.mark.parametrize("how", ["no data_config", "data_config field of the wrong type",
                                 "unknown data_config key", "splits not a mapping",
                                 "missing array", "ragged rows disagree",
                                 "per-sample rows disagree"])
def test_a_broken_cache_manifest_or_array_is_named_in_one_line(mini_cache_dir, tmp_path, capsys,
                                                               how) -> None:
    cache = tmp_path / "cache"
    shutil.copytree(mini_cache_dir, cache)
    edit = _edit_arrays if how.endswith(("array", "disagree")) else _edit_manifest
    path = edit(cache, how)
    _one_line_error(["data", "info", "--cache", str(cache)], capsys, str(path))
