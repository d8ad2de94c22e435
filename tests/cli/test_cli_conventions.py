"""Command-line conventions: --version, progress bars, eval compare, logging, provenance, help."""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import stabledrive
from stabledrive import provenance
from stabledrive.cli import build_parser, main
from stabledrive.progress import progress_bar, progress_enabled

LONG_COMMANDS = (("data", "build"), ("eval",), ("train",), ("reproduce",))
REPO = Path(__file__).resolve().parents[2]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _subparser(*path: str) -> argparse.ArgumentParser:
    parser = build_parser()
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"stabledrive {stabledrive.__version__}"
    # pyproject.toml takes the version from the package (one source).
    assert 'version = { attr = "stabledrive.__version__" }' in (REPO / "pyproject.toml").read_text()


def test_progress_bars_only_on_a_terminal():
    assert not progress_enabled(True, io.StringIO())
    assert progress_enabled(True, _Terminal())
    assert not progress_enabled(False, _Terminal())
    for stream, expect_output in ((io.StringIO(), False), (_Terminal(), True)):
        saved, sys.stderr = sys.stderr, stream
        try:
            with progress_bar(total=3, desc="x") as bar:
                for _ in range(3):
                    bar.update(1)
        finally:
            sys.stderr = saved
        assert ("\r" in stream.getvalue()) == expect_output


@pytest.mark.parametrize("path", LONG_COMMANDS, ids=" ".join)
def test_every_long_command_has_no_progress(path):
    options = {o for a in _subparser(*path)._actions for o in a.option_strings}
    assert "--no-progress" in options


@pytest.mark.parametrize("path", [("cost",), ("eval",), ("eval", "compare"),
                                  ("convert-results",), ("data", "build"),
                                  ("navsim", "build-log"), ("navsim", "protocol"),
                                  ("navsim", "export")], ids=" ".join)
def test_every_flag_is_documented(path):
    undocumented = [a.option_strings or a.dest for a in _subparser(*path)._actions
                    if not a.help and not isinstance(a, (argparse._HelpAction,
                                                         argparse._SubParsersAction))]
    assert undocumented == []


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command path, parser) of every subcommand under ``parser``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from _commands(sub, (*path, name))


def test_every_command_with_presets_or_overrides_takes_a_config_file():
    configured = {path for path, parser in _commands(build_parser())
                  if {"--preset", "--set"} & {o for a in parser._actions
                                              for o in a.option_strings}}
    # The walk reaches nested commands (``data build``), so an empty set cannot pass.
    assert {("train",), ("reproduce",), ("data", "build"), ("data", "lt-curate")} <= configured
    without = [" ".join(path) for path in sorted(configured)
               if "--config" not in {o for a in _subparser(*path)._actions
                                     for o in a.option_strings}]
    assert without == []


def test_eval_compare_is_a_subcommand_with_its_own_help(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "compare", "--help"])
    out = capsys.readouterr().out
    assert out.startswith("usage: stabledrive eval compare")
    assert "RUN_DIR" in out and "--names" in out and "--cache" not in out


def test_eval_compare_needs_runs(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["eval", "compare", "--out", "x"])
    assert exit_.value.code == 2
    assert "RUN_DIR" in capsys.readouterr().err


def test_warnings_go_through_logging():
    """Our warnings and Python's, one ``stabledrive: WARNING:`` line each on stderr (in a fresh
    process: pytest replaces the warnings machinery inside tests)."""
    script = ("import logging, warnings\n"
              "from stabledrive.cli import configure_logging\n"
              "configure_logging()\n"
              "logging.getLogger('stabledrive.data.cache').warning('no map for %d scenes', 3)\n"
              "warnings.warn('from a library', UserWarning)\n")
    run = subprocess.run([sys.executable, "-W", "always", "-c", script], capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert run.returncode == 0, run.stderr
    err = run.stderr.splitlines()
    assert err[0] == "stabledrive: WARNING: no map for 3 scenes"
    assert err[1].startswith("stabledrive: WARNING: ") and "UserWarning: from a library" in err[1]


def test_metrics_json_records_version_and_commit(mini_cache_dir, tmp_path, capsys):
    assert main(["eval", "--cache", str(mini_cache_dir), "--planner", "gt", "--out",
                 str(tmp_path / "gt")]) == 0
    metrics = json.loads((tmp_path / "gt" / "metrics.json").read_text())
    assert metrics["stabledrive_version"] == stabledrive.__version__
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(provenance.__file__).parent,
                          capture_output=True, text=True)
    expected = head.stdout.strip() if head.returncode == 0 else None
    assert metrics["git_commit"] == expected
    assert isinstance(metrics["git_dirty"], bool) or expected is None


def test_no_commit_outside_a_checkout(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "_PACKAGE_DIR", tmp_path)
    assert provenance.git_commit() is None
    assert provenance.provenance() == {"stabledrive_version": stabledrive.__version__,
                                       "git_commit": None, "git_dirty": None}


#: What an oracle-perception user runs; none may need the optional torchvision (`camera` extra).
ORACLE_MODULES = ("stabledrive.cli.eval", "stabledrive.cli.train", "stabledrive.cli.reproduce",
                  "stabledrive.cli.cost", "stabledrive.cli.ckpt", "stabledrive.cli.data",
                  "stabledrive.evaluation.inference", "stabledrive.evaluation.cost",
                  "stabledrive.reproduce", "stabledrive.training.run", "stabledrive.navsim")


def test_oracle_paths_import_without_torchvision():
    hide = "import sys; sys.modules['torchvision'] = None"  # `import torchvision` now fails
    code = "; ".join([hide, "import importlib",
                      f"[importlib.import_module(m) for m in {ORACLE_MODULES!r}]"])
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(Path(stabledrive.__file__)
                                                               .parents[1])})
    assert done.returncode == 0, done.stderr[-2000:]
