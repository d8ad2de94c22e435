"""A JSON-ready summary of any supported model file, read safely."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from stabledrive.checkpoint.io import (
    CheckpointKind,
    PathLike,
    element_count,
    read_model_file,
)
from stabledrive.outputs import file_sha256


def _dtype_counts(state_dict: Mapping[str, torch.Tensor]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for tensor in state_dict.values():
        name = str(tensor.dtype).removeprefix("torch.")
        counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items()))


def inspect_checkpoint(path: PathLike) -> dict[str, Any]:
    """Summarise a model file of any supported layout, read safely; JSON-ready.

    Returns:
        A dict with: path, size_bytes, sha256, kind, stage and step (None where the layout has
        none; mmengine's meta "iter" as step), planner_tensors / planner_parameters /
        planner_dtypes (the model state dict: "planner" for our format, the whole state dict
        otherwise; parameters count every element, parameters and buffers alike), scaffold_tensors
        / scaffold_parameters, has_optimizer / has_scheduler / has_rng, config_sections (top-level
        config keys), model_config (config["model"] or None) and extra (our format's extra or
        None).
    """
    path = Path(path)
    model_file = read_model_file(path)
    ours = model_file.kind is CheckpointKind.STABLEDRIVE
    # Safetensors metadata is free-form strings: it never holds training state.
    has_containers = model_file.kind in (CheckpointKind.STABLEDRIVE, CheckpointKind.MMENGINE)
    container = model_file.container if has_containers else {}
    scaffold = (container.get("scaffold") or {}) if ours else {}
    config = container.get("config", {}) if ours else {}
    step = container.get("step") if ours else None
    meta = container.get("meta")
    if not ours and isinstance(meta, dict) and type(meta.get("iter")) is int:
        step = meta["iter"]
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "sha256": file_sha256(path),
        "kind": model_file.kind.value,
        "stage": container.get("stage") if ours else None,
        "step": step,
        "planner_tensors": len(model_file.state_dict),
        "planner_parameters": element_count(model_file.state_dict),
        "planner_dtypes": _dtype_counts(model_file.state_dict),
        "scaffold_tensors": len(scaffold),
        "scaffold_parameters": element_count(scaffold),
        "has_optimizer": container.get("optimizer") is not None,
        "has_scheduler": container.get("scheduler") is not None,
        "has_rng": ours and container.get("rng") is not None,
        "config_sections": sorted(config),
        "model_config": config.get("model") if isinstance(config.get("model"), Mapping) else None,
        "extra": container.get("extra") if ours else None,
    }
