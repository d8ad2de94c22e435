"""Every flag and argument of every ``stabledrive`` subcommand explains itself in ``--help``."""

from __future__ import annotations

import argparse

from stabledrive.cli import build_parser


def _parsers(parser: argparse.ArgumentParser, path: str = "stabledrive"):
    """(command path, parser) of the parser and every subcommand under it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{path} {name}")


def _undocumented(parser: argparse.ArgumentParser) -> list[str]:
    return ["/".join(a.option_strings) or a.dest for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
            and not (a.help and a.help.strip() and a.help != argparse.SUPPRESS)]


def test_every_action_of_every_subcommand_has_a_help_text():
    parsers = dict(_parsers(build_parser()))
    # The walk reaches the nested commands (a walk that stopped at the top would pass vacuously).
    assert {"stabledrive ckpt merge", "stabledrive ckpt export", "stabledrive data info",
            "stabledrive eval compare"} <= set(parsers)
    missing = {path: names for path, parser in parsers.items() if (names := _undocumented(parser))}
    assert not missing, f"actions without help: {missing}"


def test_the_walk_finds_an_action_without_help():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers().add_parser("x")
    sub.add_argument("--quiet", action="store_true")
    sub.add_argument("--loud", action="store_true", help="be loud")
    assert [names for _, p in _parsers(parser) if (names := _undocumented(p))] == [["--quiet"]]


def _modules_after(*args: str) -> set[str]:
    """The modules a fresh interpreter has imported after ``stabledrive ARGS`` (which exits)."""
    import json
    import subprocess
    import sys

    script = ("import json, sys\nfrom stabledrive.cli import main\ntry:\n    main(sys.argv[1:])\n"
              "except SystemExit:\n    pass\nprint(json.dumps(sorted(sys.modules)))")
    run = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    return set(json.loads(run.stdout.strip().splitlines()[-1]))


def test_help_and_version_do_not_import_torch():
    for args in (("--help",), ("--version",), ("eval", "--help"), ("train", "--help"),
                 ("data", "build", "--help"), ("ckpt", "inspect", "--help")):
        modules = _modules_after(*args)
        assert "torch" not in modules, args
    assert "stabledrive.cli.eval" in _modules_after("--help")  # the parser was built


def test_train_stage_choices_are_the_trainable_stages():
    from stabledrive.checkpoint import Stage
    from stabledrive.cli.train import STAGE_CHOICES
    from stabledrive.training.run import TRAINABLE_STAGES

    assert STAGE_CHOICES == tuple(s.value for s in TRAINABLE_STAGES) + (Stage.PERCEPTION.value,)
