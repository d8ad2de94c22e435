"""Typed changes to a config: ``section.field=value`` strings and nested mappings.

Both refuse a key that is not a field, naming it and where it came from; the values are
checked against the dataclasses' annotations by `from_dict`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from stabledrive.config.root import StableDriveConfig

#: Fields that follow ``data.horizon_steps`` unless they are set too.
HORIZON_FOLLOWERS = ("model.horizon_steps", "eval.horizon_steps")


def with_overrides(cfg: StableDriveConfig, overrides: Sequence[str],
                   source: str = "") -> StableDriveConfig:
    """Apply ``section.field=value`` overrides (values parsed as JSON, else as strings).

    Example: ``["model.d_model=128", "train.steps=50", "model.memory=momentum"]``.
    ``data.horizon_steps`` carries ``model.horizon_steps`` and ``eval.horizon_steps`` with it
    unless they are overridden too (``data.horizon_steps=6`` gives a 3 s planner and protocol).
    ``source`` (a file's name) starts every error message when given.
    """
    changes = []
    prefix = f"{source}: " if source else ""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"{prefix}override {item!r}: expected section.field=value")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        changes.append((key.strip(), value, f"{prefix}override {item!r}"))
    return _apply(cfg, changes, source)


def with_mapping(cfg: StableDriveConfig, values: Mapping[str, Any],
                 source: str) -> StableDriveConfig:
    """Apply a nested mapping of values, e.g. ``{"train": {"steps": 50}}`` (keys may also be
    dotted: ``{"train.steps": 50}``); a saved ``config.json`` sets every field.

    ``source`` (a file's name) starts every error message. ``data.horizon_steps`` carries the
    model and evaluation horizons with it as in `with_overrides`.
    """
    changes = [(key, value, f"{source}: key {key!r}") for key, value in _leaves(values, "")]
    return _apply(cfg, changes, source)


def _leaves(values: Mapping[str, Any], prefix: str) -> list[tuple[str, Any]]:
    """(dotted key, value) of every non-mapping value under ``values``."""
    leaves: list[tuple[str, Any]] = []
    for key, value in values.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            leaves.extend(_leaves(value, f"{dotted}."))
        else:
            leaves.append((dotted, value))
    return leaves


def _apply(cfg: StableDriveConfig, changes: list[tuple[str, Any, str]],
           source: str) -> StableDriveConfig:
    """``cfg`` with each (dotted key, value, label for errors) of ``changes`` set."""
    values = cfg.to_dict()
    for key, value, label in changes:
        parts = key.split(".")
        node = values
        for depth, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(parts[:depth]) or "the root config"
                known = sorted(node) if isinstance(node, dict) else []
                raise ValueError(f"{label}: {part!r} is not a field of {where}; "
                                 f"known: {known}")
            if depth < len(parts) - 1:
                node = node[part]
            elif isinstance(node[part], dict):
                raise ValueError(f"{label}: {key!r} is a section, not a field; its fields: "
                                 f"{sorted(node[part])}")
            else:
                node[part] = value
    keys = {key for key, _, _ in changes}
    if "data.horizon_steps" in keys:
        for follower in HORIZON_FOLLOWERS:
            if follower not in keys:
                values[follower.split(".")[0]]["horizon_steps"] = values["data"]["horizon_steps"]
    if not source:
        return StableDriveConfig.from_dict(values)
    try:
        return StableDriveConfig.from_dict(values)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from None
