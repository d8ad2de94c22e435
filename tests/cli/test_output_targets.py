"""Every file-writing command, by what its output path is (issue 23 item 2), in subprocesses.

A FIFO or character device is written through and stays what it was; a symlink stays a link
and its target gets the content; a folder where a file is expected, a file where a folder is
expected, a full disk (/dev/full) or a file-size limit (``ulimit -f``) give one line naming the
path and the cause and exit 2, with nothing replaced or half-written. One subprocess per
command runs all its cases (tests/helpers/output_targets.py), so the suite pays for one start each.
"""

from __future__ import annotations

import errno
import json
import os
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import pytest
import torch

from helpers.camera_checkpoints import save_oracle_checkpoint

HELPERS = Path(__file__).resolve().parents[1] / "helpers"
ENVIRONMENT = {**os.environ, "PYTHONPATH": str(HELPERS.parents[1] / "src"), "OMP_NUM_THREADS": "1"}
OLD = "old content\n"

# (target kind, expected exit status, text the one error line must hold or None)
FILE_TARGETS = [
    ("absent", 0, None),
    ("fifo", 0, None),
    ("dev_null", 0, None),
    ("symlink", 0, None),
    ("folder", 2, "Is a directory"),
    ("parent_is_a_file", 2, "Not a directory"),
    ("dev_full", 2, "No space left on device"),
    ("size_limit", 2, "File too large"),
]
FOLDER_TARGETS = [
    ("absent", 0, None),
    ("symlink", 0, None),
    ("parent_is_a_file", 2, "Not a directory"),
    ("is_a_file", 2, "Not a directory"),
    ("size_limit", 2, "File too large"),
]


def _file_target(kind: str, root: Path) -> tuple[str, dict[str, Any]]:
    """The output path of ``kind`` under ``root`` (made there) and the case's extra settings."""
    root.mkdir()
    if kind == "dev_null":
        return "/dev/null", {}
    if kind == "dev_full":
        return "/dev/full", {}
    if kind == "fifo":
        os.mkfifo(root / "pipe")
        return str(root / "pipe"), {"fifo": str(root / "pipe")}
    if kind == "symlink":
        (root / "real").write_text(OLD)
        (root / "link").symlink_to(root / "real")
        return str(root / "link"), {}
    if kind == "folder":
        (root / "out").mkdir()
        (root / "out" / "inside").write_text(OLD)
        return str(root / "out"), {}
    if kind in ("parent_is_a_file", "is_a_file"):
        (root / "file").write_text(OLD)
        return str(root / "file" / "out") if kind == "parent_is_a_file" else str(root / "file"), {}
    if kind == "size_limit":
        (root / "out").write_text(OLD)
        return str(root / "out"), {"size_limit_bytes": 0}  # every byte of a regular file fails
    return str(root / "out"), {}  # absent


def _folder_target(kind: str, root: Path) -> tuple[str, dict[str, Any]]:
    if kind == "symlink":
        root.mkdir()
        (root / "real").mkdir()
        (root / "link").symlink_to(root / "real")
        return str(root / "link"), {}
    if kind == "size_limit":
        root.mkdir()
        return str(root / "out"), {"size_limit_bytes": 0}
    return _file_target(kind, root)


def _run_cases(tmp_path: Path, argv: Callable[[str], list[str]], targets: list, make_target
               ) -> list[tuple[str, int, str | None, Path, str, dict[str, Any]]]:
    cases, runs = [], []
    for kind, status, cause in targets:
        out, extra = make_target(kind, tmp_path / kind)
        cases.append({"argv": argv(out), **extra})
        runs.append((kind, status, cause, tmp_path / kind, out))
    (tmp_path / "cases.json").write_text(json.dumps(cases))
    done = subprocess.run([sys.executable, str(HELPERS / "output_targets.py"),
                           str(tmp_path / "cases.json"), str(tmp_path / "results.json")],
                          env=ENVIRONMENT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    return [(*run, result) for run, result in zip(runs, results)]


def _leftovers(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob(".*"))


def _check(command: str, runs: list, folder_output: bool) -> None:
    for kind, status, cause, root, out, result in runs:
        where = f"{command} -> {kind}: {result['stderr']!r}"
        assert result["status"] == status, where
        errors = [line for line in result["stderr"].splitlines()
                  if "WARNING" not in line]
        if cause is None:
            assert errors == [], where
        else:
            assert len(errors) == 1 and "Traceback" not in result["stderr"], where
            assert errors[0].startswith(f"stabledrive {command.split()[0]}: error: "), where
            assert cause in errors[0] and out in errors[0], where
        if root.is_dir():
            assert _leftovers(root) == [], where
        if kind == "fifo":
            assert result["fifo_bytes"] and stat.S_ISFIFO(os.lstat(out).st_mode), where
        if kind in ("dev_null", "dev_full"):
            assert stat.S_ISCHR(os.lstat(out).st_mode), where
        if kind == "symlink":
            assert Path(out).is_symlink(), where
            real = root / "real"
            if folder_output:
                assert any(real.iterdir()), where
            else:
                assert real.read_bytes() not in (OLD.encode(), b""), where
        if kind == "folder":
            assert (root / "out" / "inside").read_text() == OLD, where
        if kind in ("parent_is_a_file", "is_a_file"):
            assert (root / "file").read_text() == OLD, where
        if kind == "size_limit":
            if folder_output:
                assert not (Path(out) / "metrics.json").exists(), where
            else:
                assert Path(out).read_bytes() == OLD.encode(), where
        if kind == "absent":
            assert Path(out).exists(), where


def test_ckpt_export(tmp_path) -> None:
    source = tmp_path / "plain.pt"
    torch.save({"w": torch.arange(4096.0)}, source)
    runs = _run_cases(tmp_path, lambda out: ["ckpt", "export", str(source), "--out", out,
                                             "--force"], FILE_TARGETS, _file_target)
    _check("ckpt export", runs, folder_output=False)
    exported = torch.load(tmp_path / "symlink" / "real", weights_only=True)
    assert torch.equal(exported["state_dict"]["w"], torch.arange(4096.0))


def test_data_lt_curate(mini_cache_dir, tmp_path) -> None:
    runs = _run_cases(tmp_path, lambda out: ["data", "lt-curate", "--cache", str(mini_cache_dir),
                                             "--split", "mini_val", "--out", out],
                      FILE_TARGETS, _file_target)
    _check("data lt-curate", runs, folder_output=False)
    assert json.loads((tmp_path / "symlink" / "real").read_text())["split"] == "mini_val"


def test_cost_json(mini_cache_dir, tmp_path) -> None:
    checkpoint = save_oracle_checkpoint(tmp_path / "oracle.pt")
    targets = [target for target in FILE_TARGETS if target[0] != "fifo"]
    runs = _run_cases(tmp_path, lambda out: ["cost", f"O={checkpoint}", "--cache",
                                             str(mini_cache_dir), "--warmup", "0", "--repeats",
                                             "1", "--json", out], targets, _file_target)
    _check("cost", runs, folder_output=False)


def test_eval_out(mini_cache_dir, tmp_path) -> None:
    runs = _run_cases(tmp_path, lambda out: ["eval", "--cache", str(mini_cache_dir),
                                             "--planner", "constant-velocity", "--no-progress",
                                             "--out", out], FOLDER_TARGETS, _folder_target)
    _check("eval", runs, folder_output=True)
    assert (tmp_path / "symlink" / "real" / "metrics.json").is_file()


def test_a_closed_stdout_ends_quietly(tmp_path) -> None:
    """``... | head``: no traceback, no error line; the status of Python's own EPIPE exit.
    (Writing ``-`` itself is tested in test_outputs.)"""
    source = tmp_path / "plain.pt"
    torch.save({"w": torch.zeros(1 << 20)}, source)  # 4 MiB: far more than a pipe buffers
    for command in (f"ckpt inspect {source}", f"ckpt export {source} --out -"):  # short, long
        done = subprocess.run(["bash", "-c", f'"{sys.executable}" -m stabledrive {command} '
                               '| head -c 10 > /dev/null; echo "${PIPESTATUS[0]}"'],
                              env=ENVIRONMENT, capture_output=True, text=True, timeout=300)
        assert done.stderr == "", done.stderr
        assert done.stdout.strip() in ("0", "1"), (command, done.stdout)


@pytest.mark.parametrize("cause", ["No space left on device", "File too large"])
def test_an_os_error_is_one_line(cause, capsys, monkeypatch) -> None:
    """The formatting itself, in-process: path and strerror, exit 2."""
    from stabledrive.cli import main

    code = errno.ENOSPC if cause.startswith("No space") else errno.EFBIG

    def failing(args: Any) -> int:
        raise OSError(code, os.strerror(code), "somewhere/out.json")

    monkeypatch.setattr("stabledrive.cli.ckpt.run_inspect", failing)
    assert main(["ckpt", "inspect", "x"]) == 2
    assert capsys.readouterr().err == f"stabledrive ckpt: error: somewhere/out.json: {cause}\n"
