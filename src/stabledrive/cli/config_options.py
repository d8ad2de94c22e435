"""The ``--config FILE`` option, shared by every command that takes ``--preset`` / ``--set``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

CONFIG_HELP = ("config file (JSON; YAML with pyyaml installed) applied over the preset and "
               "before --set: a run's saved config.json (reruns that run), a partial mapping "
               "such as {\"train\": {\"steps\": 50}}, or a list of \"section.field=value\" "
               "strings; a key that is not a config field is an error")


def add_config_option(parser: argparse.ArgumentParser, help_text: str = CONFIG_HELP) -> None:
    """Add ``--config FILE`` (``args.config``, a `Path` or None)."""
    parser.add_argument("--config", type=Path, default=None, metavar="FILE", help=help_text)


def version_override(version: str | None) -> list[str]:
    """``--version V`` as the override it means (``dataset.version="V"``), or none."""
    return [] if version is None else [f"dataset.version={json.dumps(version)}"]
