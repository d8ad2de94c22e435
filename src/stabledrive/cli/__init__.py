"""The ``stabledrive`` console script: one entry point, a subcommand per job.

Each subcommand group lives in its own module of this package and exposes
``register(subparsers)``; the parser sets ``func`` to the handler. Handlers return an exit code.
Errors that are the user's (bad input, missing files, an output path that cannot hold the
output, a full disk, a size limit) print one line, ``stabledrive CMD: error: PATH: reason``, and
exit with 2; a closed standard output (``... | head -1``) ends the command quietly.
Subcommand modules import torch and the heavy packages inside their handlers, so ``--help``
and ``--version`` stay fast. Warnings go through ``logging`` (module loggers under
``stabledrive``; Python ``warnings`` are captured too), printed to stderr as
``stabledrive: WARNING: ...``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
from typing import Any

from stabledrive import __version__

#: OSError codes that come from the paths, disk or limits the user chose: exit status 2.
USER_ERRNOS = frozenset({errno.ENOENT, errno.EISDIR, errno.ENOTDIR, errno.ENOSPC, errno.EFBIG,
                         errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.EEXIST,
                         errno.ELOOP, errno.EINVAL, errno.ENAMETOOLONG, errno.EPIPE})
#: Exit status after standard output was closed by its reader (as Python's own, docs' SIGPIPE
#: note).
CLOSED_STDOUT_STATUS = 1

#: Subcommand modules, in the order ``--help`` lists them.
COMMAND_MODULES = ("data", "eval", "convert", "train", "ckpt", "reproduce", "cost", "navsim")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stabledrive",
        description="StableDrive long-horizon planning on nuScenes: data conversion, training "
                    "(SMM, MSTS, train-retire, fixed midpoint), the MomAD 6 s evaluation "
                    "protocol, LT-nuScenes curation and inference cost.",
    )
    parser.add_argument("--version", action="version", version=f"stabledrive {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"stabledrive.cli.{name}")
        except ModuleNotFoundError as error:
            if error.name == f"stabledrive.cli.{name}":
                continue  # a subcommand that is not part of this build
            raise
        module.register(subparsers)
    return parser


class _StderrHandler(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when a record is emitted (tests swap it)."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


def configure_logging() -> None:
    """Warnings (ours and Python's) as one line each on stderr; once per process."""
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("stabledrive: %(levelname)s: %(message)s"))
    for name in ("stabledrive", "py.warnings"):
        logger = logging.getLogger(name)
        if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
            logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False
    logging.captureWarnings(True)


def main(argv: list[str] | None = None) -> int:
    configure_logging()
    if sys.version_info < (3, 10):  # the package installs on 3.9 for the NAVSIM agent only
        print(f"stabledrive: error: the command-line tool needs Python >= 3.10 (this is "
              f"{sys.version_info[0]}.{sys.version_info[1]}); on 3.9 only the NAVSIM agent "
              "(stabledrive.navsim.agent.StableDriveAgent) is supported, see docs/navsim.md",
              file=sys.stderr)
        return 2
    if (sys.argv[1:] if argv is None else argv) == ["--version"]:
        print(f"stabledrive {__version__}")  # as argparse's version action, without building
        raise SystemExit(0)  # every subcommand's parser
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        return status
    except BrokenPipeError as error:
        if error.filename in (None, "<stdout>"):
            _silence_stdout()
            return CLOSED_STDOUT_STATUS
        print(f"stabledrive {args.command}: error: {os_error_line(error)}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"stabledrive {args.command}: error: {os_error_line(error)}", file=sys.stderr)
        return 2 if error.errno is None or error.errno in USER_ERRNOS else 1
    except (ValueError, KeyError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"stabledrive {args.command}: error: {message}", file=sys.stderr)
        return 2


def os_error_line(error: OSError) -> str:
    """``PATH: reason`` (``out.json: No space left on device``) or the error's own message."""
    if error.filename is not None and error.strerror:
        return f"{error.filename}: {error.strerror}"
    return str(error)


def _silence_stdout() -> None:
    """Point standard output at /dev/null so the interpreter's final flush cannot fail again
    (the Python docs' note on SIGPIPE)."""
    try:
        descriptor = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced by a non-file (tests capture it)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, descriptor)
    os.close(devnull)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
