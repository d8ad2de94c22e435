"""Upstream SparseDrive checkpoints (mmcv ``{"state_dict", "meta"}`` files) into ours.

Our module tree mirrors upstream's, so the key mapping is the identity except for the renames
in `UPSTREAM_RENAMES` (none today). A file is accepted only if every upstream key maps to one of
ours with the same shape and every one of ours is covered; anything else is refused with one
line naming the offending keys.

A 3 s Stage-2 file imported into the 6 s model (issue #24 item 2, variant ``stage2-6s``) loads
every same-shape tensor into a freshly initialised model and lists the re-initialised rest
(`stabledrive.checkpoint.partial_load.load_matching`); names must still all map.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import nn

from stabledrive.checkpoint import CheckpointError, CheckpointKind, Stage, file_sha256
from stabledrive.checkpoint.io import (ModelFile, check_state_dict_fits, name_list,
                                       read_model_file)
from stabledrive.checkpoint.partial_load import load_matching
from stabledrive.config.base import from_dict, to_dict
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.sparsedrive.model import SparseDrive

# (upstream key prefix, our key prefix); applied first match wins. Empty: names are identical.
UPSTREAM_RENAMES: tuple[tuple[str, str], ...] = ()
# The key of the config section our checkpoint stores the SparseDrive config under.
CONFIG_KEY = "sparsedrive"
MOTION_PREFIX = "head.motion_plan_head."


class SparseDriveVariant(str, enum.Enum):
    """Which upstream config a checkpoint was trained with (sizes are not all in the weights:
    e.g. the number of carried instances)."""

    STAGE1 = "stage1"
    STAGE2 = "stage2"
    STAGE2_6S = "stage2-6s"  # a 3 s stage-2 file into the 6 s model: shape-matching tensors
    REDUCED = "reduced"  # the golden-equality model of issue #24

    def config(self) -> SparseDriveConfig:
        builders: dict[SparseDriveVariant, Callable[[], SparseDriveConfig]] = {
            SparseDriveVariant.STAGE1: SparseDriveConfig.stage1,
            SparseDriveVariant.STAGE2: SparseDriveConfig.stage2,
            SparseDriveVariant.STAGE2_6S: SparseDriveConfig.stage2_6s,
            SparseDriveVariant.REDUCED: SparseDriveConfig.reduced,
        }
        return builders[self]()


def our_name(upstream_name: str) -> str:
    """Our state-dict key for an upstream one (`UPSTREAM_RENAMES`, else unchanged)."""
    for source, target in UPSTREAM_RENAMES:
        if upstream_name.startswith(source):
            return target + upstream_name[len(source):]
    return upstream_name


def mapped_state_dict(upstream: Mapping[str, torch.Tensor], expected: Mapping[str, torch.Tensor],
                      source: str, check_shapes: bool = True) -> dict[str, torch.Tensor]:
    """``upstream`` under our names, checked to cover ``expected`` exactly, shape for shape
    (names only without ``check_shapes``).

    Raises:
        CheckpointError: one line listing the unmapped, missing and mis-shaped keys (the first
            few of each and their counts), prefixed by ``source``.
    """
    mapped = {our_name(name): tensor for name, tensor in upstream.items()}
    unmapped = sorted(name for name in upstream if our_name(name) not in expected)
    missing = sorted(set(expected) - set(mapped))
    misshaped = sorted(f"{name} {tuple(mapped[name].shape)} != {tuple(expected[name].shape)}"
                       for name in set(mapped) & set(expected)
                       if check_shapes and mapped[name].shape != expected[name].shape)
    problems = [f"{label} ({len(names)}): {name_list(names)}"
                for label, names in (("unmapped", unmapped), ("missing", missing),
                                     ("shape mismatch", misshaped)) if names]
    if problems:
        raise CheckpointError(f"{source}: not a SparseDrive checkpoint of this configuration; "
                              + "; ".join(problems))
    return {name: mapped[name] for name in expected}


def guess_variant(state_dict: Mapping[str, torch.Tensor]) -> SparseDriveVariant:
    """Stage 2 when the file has motion-planning weights, else stage 1 (paper sizes)."""
    has_motion = any(name.startswith(MOTION_PREFIX) for name in state_dict)
    return SparseDriveVariant.STAGE2 if has_motion else SparseDriveVariant.STAGE1


def build_model(config: SparseDriveConfig) -> SparseDrive:
    """Our SparseDrive for ``config`` (the default model constructor of the import)."""
    return SparseDrive(config)


def read_upstream(path: Path) -> ModelFile:
    """The upstream file read safely (weights only); it must be an mmcv/plain state dict."""
    model_file = read_model_file(path)
    if model_file.kind not in (CheckpointKind.MMENGINE, CheckpointKind.PLAIN):
        raise CheckpointError(f"{path}: expected an upstream (mmcv) checkpoint with a "
                              f"'state_dict', got a {model_file.kind.value} file")
    return model_file


def import_sparsedrive(path: Path, variant: SparseDriveVariant | None = None,
                       config: SparseDriveConfig | None = None,
                       build: Callable[[SparseDriveConfig], nn.Module] = build_model,
                       partial: bool | None = None) -> dict[str, object]:
    """An upstream SparseDrive checkpoint as a stabledrive checkpoint payload.

    Args:
        path: ``sparsedrive_stage{1,2}.pth`` or the like (read with weights_only=True).
        variant: the upstream config it was trained with; None guesses the paper-size stage.
        config: an explicit config instead of ``variant``'s (other sizes).
        build: model constructor for the config (the expected keys and shapes come from it).
        partial: load only same-shape tensors into a freshly built model and list the rest
            (default: for the ``stage2-6s`` variant); names must map either way.

    Returns:
        ``{"config": {"sparsedrive": ...}, "stage", "step": 0, "planner": state dict,
        "extra": {"import": provenance}}`` for `stabledrive.checkpoint.save_checkpoint`.

    Raises:
        CheckpointError: unreadable file, or keys that do not map (one line, see
            `mapped_state_dict`).
    """
    model_file = read_upstream(path)
    if config is None:
        variant = guess_variant(model_file.state_dict) if variant is None else variant
        config = variant.config()
    partial = variant is SparseDriveVariant.STAGE2_6S if partial is None else partial
    reinitialised: list[str] = []
    if partial:
        model = build(config)
        renamed = mapped_state_dict(model_file.state_dict, model.state_dict(), str(path),
                                    check_shapes=False)
        report = load_matching(model, renamed)
        reinitialised = [f"{name} {list(old)} -> {list(new)}"
                         for name, old, new in report.reinitialised]
        state = dict(model.state_dict())
    else:
        with torch.device("meta"):  # only names and shapes are needed: no memory, no init
            expected = build(config).state_dict()
        state = mapped_state_dict(model_file.state_dict, expected, str(path))
    meta = model_file.container.get("meta")
    provenance: dict[str, object] = {
        "source": "sparsedrive", "file": str(path), "sha256": file_sha256(path),
        "variant": None if variant is None else variant.value, "num_tensors": len(state),
        "reinitialised": reinitialised,
    }
    if isinstance(meta, dict):
        plain = {key: value for key, value in meta.items()
                 if isinstance(value, (str, int, float, bool)) or value is None}
        provenance["upstream_meta"] = plain
    return {"config": {CONFIG_KEY: to_dict(config)},
            "stage": (Stage.BASE if config.with_motion_plan else Stage.PERCEPTION).value,
            "step": 0, "planner": state, "extra": {"import": provenance}}


def sparsedrive_from_checkpoint(checkpoint: Mapping[str, object],
                                build: Callable[[SparseDriveConfig], SparseDrive] = build_model,
                                source: str = "checkpoint") -> SparseDrive:
    """Rebuild the model of an imported checkpoint and load its weights strict=True.

    Raises:
        CheckpointError: one line starting with ``source`` (the file): no ``config.sparsedrive``
            section, or tensors that do not fit the model of that config.
    """
    config_section = checkpoint.get("config")
    if not isinstance(config_section, dict) or CONFIG_KEY not in config_section:
        raise CheckpointError(f"{source}: not an imported SparseDrive checkpoint: no "
                              f"config.{CONFIG_KEY}")
    config = from_dict(SparseDriveConfig, config_section[CONFIG_KEY], f".{CONFIG_KEY}")
    model = build(config)
    weights = checkpoint.get("planner")
    if not isinstance(weights, Mapping):
        raise CheckpointError(f"{source}: no 'planner' tensors")
    check_state_dict_fits(model.state_dict(), weights, source)
    model.load_state_dict(weights)
    return model
