"""``--config FILE``: a JSON or YAML file of config values over a preset.

The file holds a mapping of sections (a saved ``config.json`` of a run sets every field, so the
run is reproduced whatever the preset; a partial one changes only what it names) or a list of
``section.field=value`` strings. YAML needs PyYAML, which is optional; JSON always works.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stabledrive.config.overrides import with_mapping, with_overrides
from stabledrive.config.presets import get_preset
from stabledrive.config.root import StableDriveConfig

YAML_SUFFIXES = (".yaml", ".yml")


def read_config_file(path: str | Path) -> Mapping[str, Any] | list[str]:
    """The contents of a config file: a mapping, or a list of ``section.field=value`` strings.

    Raises:
        FileNotFoundError: there is no such file.
        ValueError: it is not valid JSON / YAML, holds something else, or is YAML without
            PyYAML installed.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path}: no such file")
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() in YAML_SUFFIXES:
        contents = _parse_yaml(path, text)
    else:
        try:
            contents = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"config file {path}: not valid JSON ({error.msg} at line "
                             f"{error.lineno}, column {error.colno}); a YAML file must end in "
                             f"{' or '.join(YAML_SUFFIXES)}") from None
    if isinstance(contents, list):
        for number, item in enumerate(contents, start=1):
            if not isinstance(item, str):
                raise ValueError(f"config file {path}: item {number} of the list is {item!r}; "
                                 "a list holds section.field=value strings")
        return contents
    if not isinstance(contents, Mapping):
        raise ValueError(f"config file {path}: holds {type(contents).__name__}; expected a "
                         "mapping of config sections (e.g. a run's config.json) or a list of "
                         "section.field=value strings")
    return contents


def _parse_yaml(path: Path, text: str) -> Any:
    try:
        import yaml
    except ModuleNotFoundError:
        raise ValueError(f"config file {path}: a YAML file; install pyyaml to read YAML "
                         "(pip install pyyaml), or write the config as JSON") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as error:
        where = getattr(error, "problem_mark", None)
        at = f" at line {where.line + 1}, column {where.column + 1}" if where else ""
        problem = getattr(error, "problem", None) or type(error).__name__
        raise ValueError(f"config file {path}: not valid YAML ({problem}{at})") from None


def with_config_file(cfg: StableDriveConfig, path: str | Path) -> StableDriveConfig:
    """``cfg`` with the values of config file ``path`` over it (`read_config_file`).

    Raises:
        ValueError: as `read_config_file`, or a key that is not a field, or a value of the wrong
            type, each naming the file (and the key).
    """
    contents = read_config_file(path)
    source = f"config file {path}"
    if isinstance(contents, list):
        return with_overrides(cfg, contents, source)
    return with_mapping(cfg, contents, source)


def resolve_config(preset: str, config_file: str | Path | None = None,
                   overrides: tuple[str, ...] | list[str] = ()) -> StableDriveConfig:
    """What ``--preset NAME --config FILE --set ...`` mean: the preset, then the file's
    values, then the overrides."""
    cfg = get_preset(preset)
    if config_file is not None:
        cfg = with_config_file(cfg, config_file)
    return with_overrides(cfg, list(overrides))
