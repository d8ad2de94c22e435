"""Fixed-midpoint merge θ = (1 − α)·T0 + α·T1-off over name-, shape- and dtype-matched tensors
(SPEC §4 step 4)."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from stabledrive.checkpoint.io import (
    CheckpointError,
    CheckpointKind,
    PathLike,
    Stage,
    StateDictMismatchError,
    TRAINING_STATE_KEYS,
    ModelFile,
    name_list,
    read_model_file,
    save_checkpoint,
    save_safetensors,
    save_torch,
)
from stabledrive.outputs import file_sha256


@dataclasses.dataclass(frozen=True)
class MergeReport:
    """What a merge did and how far the result lies from its endpoints.

    Attributes:
        alpha: interpolation weight of B: C = (1 − α)·A + α·B.
        merged: names of the interpolated floating tensors, in A's order.
        copied: names of the non-floating tensors copied unchanged (equal in A and B).
        excluded: container entries not carried into the output, as "A.<key>" / "B.<key>"
            (scaffold, optimizer, scheduler, rng; mmengine optimizer, message_hub, ...).
        merged_elements: number of interpolated scalars.
        distance_merged_to_a: ‖C − A‖₂ over all merged tensors (float64, C as stored).
        distance_merged_to_b: ‖C − B‖₂.
        distance_a_to_b: ‖A − B‖₂.
    """

    alpha: float
    merged: tuple[str, ...]
    copied: tuple[str, ...]
    excluded: tuple[str, ...]
    merged_elements: int
    distance_merged_to_a: float
    distance_merged_to_b: float
    distance_a_to_b: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        values = dataclasses.asdict(self)
        return {
            name: list(value) if isinstance(value, tuple) else value
            for name, value in values.items()
        }

    def to_markdown(self) -> str:
        """A two-column Markdown table of the merge."""
        rows = [
            ("alpha (weight of B)", f"{self.alpha:g}"),
            (
                "interpolated floating tensors",
                f"{len(self.merged)} ({self.merged_elements:,} elements)",
            ),
            ("copied non-floating tensors", str(len(self.copied))),
            ("excluded", ", ".join(self.excluded) if self.excluded else "none"),
            ("‖C − A‖₂", f"{self.distance_merged_to_a:.6g}"),
            ("‖C − B‖₂", f"{self.distance_merged_to_b:.6g}"),
            ("‖A − B‖₂", f"{self.distance_a_to_b:.6g}"),
        ]
        lines = ["| quantity | value |", "|---|---|"]
        lines += [f"| {name} | {value} |" for name, value in rows]
        return "\n".join(lines) + "\n"


def _check_alpha(alpha: float) -> float:
    real = isinstance(alpha, numbers.Real) and not isinstance(alpha, bool)
    if not real or not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be a real number in [0, 1], got {alpha!r}")
    return float(alpha)


def _check_mergeable(a: Mapping[str, Any], b: Mapping[str, Any]) -> None:
    """Raise one StateDictMismatchError naming every reason `a` and `b` cannot be merged."""
    problems: dict[str, list[str]] = {}
    for side, state_dict in (("A", a), ("B", b)):
        problems[f"entries of {side} are not tensors"] = [
            str(name) for name, value in state_dict.items() if not isinstance(value, torch.Tensor)
        ]
    problems["names only in A"] = [name for name in a if name not in b]
    problems["names only in B"] = [name for name in b if name not in a]
    shared = [
        name
        for name in a
        if name in b and isinstance(a[name], torch.Tensor) and isinstance(b[name], torch.Tensor)
    ]
    problems["shape mismatches (A vs B)"] = [
        f"{name} {tuple(a[name].shape)} vs {tuple(b[name].shape)}"
        for name in shared
        if a[name].shape != b[name].shape
    ]
    problems["dtype mismatches (A vs B)"] = [
        f"{name} {a[name].dtype} vs {b[name].dtype}"
        for name in shared
        if a[name].dtype != b[name].dtype
    ]
    problems[
        "non-floating tensors differ between A and B (they are copied, so they must be equal)"
    ] = [
        name
        for name in shared
        if not a[name].is_floating_point()
        and (a[name].shape, a[name].dtype) == (b[name].shape, b[name].dtype)
        and not torch.equal(a[name], b[name].to(a[name].device))
    ]
    if any(problems.values()):
        raise StateDictMismatchError(problems)


def _squared_distance(x: torch.Tensor, y: torch.Tensor) -> float:
    """Σ (x − y)² in float64; equal elements count 0, so equal infinities do not give NaN."""
    x64, y64 = x.double(), y.double()
    difference = torch.where(x64 == y64, torch.zeros_like(x64), x64 - y64)
    return float(torch.sum(difference * difference))


def merge_state_dicts(
    a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor], alpha: float = 0.5
) -> tuple[dict[str, torch.Tensor], MergeReport]:
    """Interpolate two architecture-aligned state dicts: C = (1 − α)·A + α·B (SPEC §4, 4).

    Every floating tensor is interpolated in float64 and cast back to its dtype; elements equal
    in A and B are kept bit-identical, and α = 0 / α = 1 return A / B exactly. Non-floating
    tensors (integer, bool, complex buffers) are copied after checking they are equal.

    Args:
        a: endpoint A (e.g. T0, SMM-only), name -> tensor. Not mutated.
        b: endpoint B (e.g. T1-off), name -> tensor, on any device (moved to A's). Not mutated.
        alpha: weight of B, in [0, 1]; 0.5 is the fixed midpoint.

    Returns:
        (merged, report): new tensors in A's key order and devices, and a `MergeReport`
        (its "excluded" is empty; `merge_checkpoints` fills it).

    Raises:
        ValueError: alpha outside [0, 1].
        StateDictMismatchError: names present on one side only, shape or dtype mismatches,
            non-tensor values, or unequal non-floating tensors; the message lists the offending
            names (the first few and the count).
    """
    alpha = _check_alpha(alpha)
    _check_mergeable(a, b)
    merged: dict[str, torch.Tensor] = {}
    merged_names, copied_names = [], []
    merged_elements = 0
    squared = {"merged_to_a": 0.0, "merged_to_b": 0.0, "a_to_b": 0.0}
    with torch.no_grad():
        for name, tensor_a in a.items():
            tensor_b = b[name].to(tensor_a.device)
            if not tensor_a.is_floating_point():
                merged[name] = tensor_a.detach().clone()
                copied_names.append(name)
                continue
            if alpha == 0.0:
                result = tensor_a.detach().clone()
            elif alpha == 1.0:
                result = tensor_b.detach().clone()
            else:
                a64, b64 = tensor_a.double(), tensor_b.double()
                interpolated = (1.0 - alpha) * a64 + alpha * b64
                result = torch.where(a64 == b64, a64, interpolated).to(tensor_a.dtype)
            merged[name] = result
            merged_names.append(name)
            merged_elements += result.numel()
            squared["merged_to_a"] += _squared_distance(result, tensor_a)
            squared["merged_to_b"] += _squared_distance(result, tensor_b)
            squared["a_to_b"] += _squared_distance(tensor_a, tensor_b)
    report = MergeReport(
        alpha=alpha,
        merged=tuple(merged_names),
        copied=tuple(copied_names),
        excluded=(),
        merged_elements=merged_elements,
        distance_merged_to_a=math.sqrt(squared["merged_to_a"]),
        distance_merged_to_b=math.sqrt(squared["merged_to_b"]),
        distance_a_to_b=math.sqrt(squared["a_to_b"]),
    )
    return merged, report


def _flatten(tree: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


#: Perception sub-configs that shape a camera planner's tensors (the rest is training only).
_CAMERA_ARCHITECTURE = ("backbone", "d_model", "detector", "map")


def _architecture(config: Mapping[str, Any], model: Mapping[str, Any]) -> dict[str, Any]:
    """The flattened "model" sub-config, plus for a camera planner (model.perception camera)
    the perception fields that shape its front end."""
    flat = _flatten(model, "model.")
    perception = config.get("perception")
    if model.get("perception") == "camera" and isinstance(perception, Mapping):
        for key in _CAMERA_ARCHITECTURE:
            value = perception.get(key)
            if isinstance(value, Mapping):
                flat.update(_flatten(value, f"perception.{key}."))
            else:
                flat[f"perception.{key}"] = value
    return flat


def _check_same_architecture(config_a: Mapping[str, Any], config_b: Mapping[str, Any]) -> None:
    """Raise unless the "model" sub-configs (and a camera planner's front-end sub-configs)
    agree (skipped when either config lacks "model")."""
    model_a, model_b = config_a.get("model"), config_b.get("model")
    if not isinstance(model_a, Mapping) or not isinstance(model_b, Mapping):
        return
    flat_a, flat_b = _architecture(config_a, model_a), _architecture(config_b, model_b)

    def describe(flat: dict[str, Any], key: str) -> str:
        return repr(flat[key]) if key in flat else "absent"

    differing = [
        f"{key}: {describe(flat_a, key)} (A) vs {describe(flat_b, key)} (B)"
        for key in sorted(set(flat_a) | set(flat_b))
        if key not in flat_a or key not in flat_b or flat_a[key] != flat_b[key]
    ]
    if differing:
        raise CheckpointError(
            f"cannot merge: the model architectures differ in {len(differing)} config fields: "
            f"{name_list(differing)}"
        )


def _excluded_entries(side: str, model_file: ModelFile) -> list[str]:
    if model_file.kind is CheckpointKind.STABLEDRIVE:
        candidates = ("scaffold", *TRAINING_STATE_KEYS)
        keys = [key for key in candidates if model_file.container.get(key) is not None]
    elif model_file.kind is CheckpointKind.MMENGINE:
        keys = [str(key) for key in model_file.container if key not in ("state_dict", "meta")]
    else:
        keys = []
    return [f"{side}.{key}" for key in keys]


def _source_record(path: Path, model_file: ModelFile) -> dict[str, Any]:
    container = model_file.container if model_file.kind is CheckpointKind.STABLEDRIVE else {}
    return {
        "path": str(path.resolve()),
        "sha256": file_sha256(path),
        "kind": model_file.kind.value,
        "stage": container.get("stage"),
        "step": container.get("step"),
    }


def merge_checkpoints(
    path_a: PathLike, path_b: PathLike, alpha: float, out_path: PathLike
) -> MergeReport:
    """Build the fixed-midpoint checkpoint of two endpoint files and write it atomically.

    Both files are read safely with `load_state_dict_any` and merged with `merge_state_dicts`
    (C = (1 − α)·A + α·B). The output layout follows A:

    - stabledrive checkpoint: A's config, stage "merged", A's step, and extra = {"alpha",
      "sources" (path, sha256, kind, stage, step of each input), "report"}; the scaffold,
      optimizer, scheduler and rng state of both inputs are excluded. When both inputs are
      stabledrive checkpoints their config["model"] sub-dicts must agree.
    - mmengine-style: {"state_dict": merged, "meta": A's meta + alpha, sources, report}.
    - plain state dict or safetensors: a flat name -> tensor dict.

    An `out_path` ending in ".safetensors" always gets a safetensors file (needs the optional
    package) with alpha, sources, report and A's config as JSON strings in its metadata.

    Args:
        path_a: endpoint A (for the StableDrive midpoint: T0, the SMM-only endpoint).
        path_b: endpoint B (T1-off, the retired MSTS endpoint).
        alpha: weight of B, in [0, 1].
        out_path: destination; must differ from both inputs.

    Returns:
        The `MergeReport`, with "excluded" filled in.

    Raises:
        ValueError: alpha outside [0, 1], or out_path is one of the inputs.
        CheckpointError / UnsafeCheckpointError / FileNotFoundError: an input cannot be read
            safely, or the model configs differ (the message names the fields).
        StateDictMismatchError: the state dicts do not match (names listed).
    """
    alpha = _check_alpha(alpha)
    path_a, path_b, out_path = Path(path_a), Path(path_b), Path(out_path)
    for source in (path_a, path_b):
        if source.exists() and out_path.resolve() == source.resolve():
            raise ValueError(
                f"out_path {out_path} is one of the merge inputs; write the merge to a new file"
            )
    file_a, file_b = read_model_file(path_a), read_model_file(path_b)
    try:
        if file_a.kind is CheckpointKind.STABLEDRIVE and file_b.kind is CheckpointKind.STABLEDRIVE:
            _check_same_architecture(file_a.container["config"], file_b.container["config"])
        merged, report = merge_state_dicts(file_a.state_dict, file_b.state_dict, alpha)
    except StateDictMismatchError as error:
        # The messages say A and B: name the files they are.
        raise error.from_sources(f"A = {path_a}, B = {path_b}: ") from None
    except CheckpointError as error:
        raise type(error)(f"A = {path_a}, B = {path_b}: {error}") from None
    report = dataclasses.replace(
        report, excluded=tuple(_excluded_entries("A", file_a) + _excluded_entries("B", file_b))
    )
    sources = [_source_record(path_a, file_a), _source_record(path_b, file_b)]
    record = {"alpha": alpha, "sources": sources, "report": report.to_dict()}

    if out_path.suffix == ".safetensors":
        metadata = {key: json.dumps(value) for key, value in record.items()}
        if file_a.kind is CheckpointKind.STABLEDRIVE:
            metadata["config"] = json.dumps(file_a.container["config"])
        save_safetensors(out_path, merged, metadata)
    elif file_a.kind is CheckpointKind.STABLEDRIVE:
        save_checkpoint(
            out_path,
            {
                "config": file_a.container["config"],
                "stage": Stage.MERGED.value,
                "step": file_a.container["step"],
                "planner": merged,
                "extra": record,
            },
        )
    elif file_a.kind is CheckpointKind.MMENGINE:
        meta = file_a.container.get("meta")
        meta = {**meta, **record} if isinstance(meta, dict) else record
        save_torch(out_path, {"state_dict": merged, "meta": meta})
    else:
        save_torch(out_path, merged)
    return report
