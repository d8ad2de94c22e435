"""Checkpoints: safe save/load with the config, train–retire, fixed-midpoint merge, inspection.

A stabledrive checkpoint is one dict written with ``torch.save`` that loads with
``torch.load(weights_only=True)``; nothing but tensors, dicts, lists, tuples, str, int, float,
bool and None lives inside it::

    {"format": "stabledrive-checkpoint/v1",
     "config": resolved config, nested dict of JSON primitives,
     "stage": one of `Stage` (as its string value),
     "step": optimiser steps taken (int >= 0),
     "planner": planner state dict, unwrapped (no "module." / "_orig_mod." prefixes),
     "scaffold": MSTS scaffold state dict, or absent / None,
     "optimizer", "scheduler": their state dicts, or absent,
     "rng": {"torch": ByteTensor, ...} (see `capture_rng_state`), or absent,
     "extra": dict of JSON primitives (metrics, retire/merge records), or absent}

Planner and scaffold weights live under separate keys so that inference rebuilds the planner
from "config" and loads "planner" with ``strict=True`` without any scaffold code (SPEC §4):

- `retire` turns the MSTS-trained endpoint T1 into T1-off by dropping the scaffold and the
  training state; the planner tensors are untouched (paper eq:retired_endpoint).
- `merge_state_dicts` / `merge_checkpoints` build the fixed midpoint
  θ = (1 − α)·T0 + α·T1-off over name-, shape- and dtype-matched floating tensors
  (paper eq:midpoint_construction); anything unmatched is an error, never a silent skip.

Files from elsewhere are untrusted: every read goes through ``torch.load(weights_only=True)`` or
safetensors, and a file that needs arbitrary unpickling is refused, never loaded unsafely.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import numbers
import os
import pickle
import random
import re
import uuid
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

CHECKPOINT_FORMAT = "stabledrive-checkpoint/v1"
# Wrappers that prefix parameter names: DistributedDataParallel ("module.") and torch.compile
# ("_orig_mod."). Checkpoints store the bare module so any wrapper can load them.
WRAPPER_PREFIXES = ("module.", "_orig_mod.")
DEFAULT_SCAFFOLD_PREFIX = "scaffold."
# Keys of our format that hold training state rather than deployable weights.
TRAINING_STATE_KEYS = ("optimizer", "scheduler", "rng")

_FORMAT_FAMILY = "stabledrive-checkpoint/"
_REQUIRED_KEYS = ("config", "stage", "step", "planner")
_OPTIONAL_KEYS = ("format", "scaffold", "optimizer", "scheduler", "rng", "extra")
_SCALAR_TYPES = (str, int, float, bool, type(None))
_TENSOR_TYPES = (torch.Tensor, torch.nn.Parameter)
_MAPPING_TYPES = (dict, OrderedDict)
_SEQUENCE_TYPES = (list, tuple)
# How many offending names an error message lists before it only gives the count.
_NAMES_SHOWN = 8
_HASH_CHUNK_BYTES = 1 << 20

PathLike = str | os.PathLike[str]


class Stage(str, enum.Enum):
    """Where in the training protocol (SPEC §4) a checkpoint was written."""

    BASE = "base"  # (0) base planner without memory
    SMM_INIT = "smm-init"  # (1) θ_init, SMM added to the base planner
    SMM = "smm"  # (2) SMM-only branch, endpoint T0
    MSTS = "msts"  # (2) SMM + MSTS branch, endpoint T1 (scaffold still attached)
    MOMENTUM = "momentum"  # MomAD-style momentum baseline (MomAD†)
    RETIRED = "retired"  # (3) T1-off: T1 with the scaffold dropped
    MERGED = "merged"  # (4) fixed midpoint of two endpoints


class CheckpointKind(str, enum.Enum):
    """Container layouts that `load_state_dict_any` understands."""

    STABLEDRIVE = "stabledrive"  # our format; the model weights are under "planner"
    PLAIN = "plain"  # a flat name -> tensor dict, as written by torch.save(model.state_dict())
    MMENGINE = "mmengine"  # {"state_dict": {...}, "meta": ..., "optimizer": ..., ...}
    SAFETENSORS = "safetensors"  # a .safetensors file (needs the optional safetensors package)


class CheckpointError(ValueError):
    """A file or payload is not a valid checkpoint of the expected kind."""


class UnsafeCheckpointError(CheckpointError):
    """A file holds pickled Python objects that only an unsafe (code-executing) load rebuilds."""


class StateDictMismatchError(ValueError):
    """Two state dicts cannot be merged: names, shapes, dtypes or non-floating values differ."""


# --------------------------------------------------------------------------------------------
# Small helpers


def file_sha256(path: PathLike) -> str:
    """Hex SHA-256 digest of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(_HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _name_list(names: Sequence[str]) -> str:
    """The first few names and, when there are more, how many were left out."""
    shown = ", ".join(repr(name) for name in names[:_NAMES_SHOWN])
    hidden = len(names) - _NAMES_SHOWN
    return f"[{shown}{f', ... and {hidden} more' if hidden > 0 else ''}]"


def _type_name(value: Any) -> str:
    kind = type(value)
    if kind.__module__ == "builtins":
        return kind.__qualname__
    return f"{kind.__module__}.{kind.__qualname__}"


def _numel(state_dict: Mapping[str, torch.Tensor]) -> int:
    return sum(tensor.numel() for tensor in state_dict.values())


def _strip_name(name: str) -> str:
    """`name` without wrapper prefixes; "_orig_mod" also marks compiled submodules mid-path."""
    while name.startswith(WRAPPER_PREFIXES):
        name = name.split(".", 1)[1]
    return ".".join(part for part in name.split(".") if part != "_orig_mod")


def strip_wrapper_prefixes(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A copy of `state_dict` keyed by the unwrapped module's names.

    Removes leading "module." (DistributedDataParallel) and "_orig_mod." (torch.compile)
    prefixes, in any nesting, and "_orig_mod" path components of compiled submodules. The
    tensors are shared, not copied.

    Raises:
        CheckpointError: two keys become the same name once unwrapped.
    """
    stripped: dict[str, torch.Tensor] = {}
    original_names: dict[str, str] = {}
    for name, tensor in state_dict.items():
        clean = _strip_name(name)
        if clean in stripped:
            raise CheckpointError(
                f"state dict keys {original_names[clean]!r} and {name!r} both become {clean!r} "
                "once the 'module.' / '_orig_mod.' wrapper prefixes are removed"
            )
        stripped[clean] = tensor
        original_names[clean] = name
    return stripped


# --------------------------------------------------------------------------------------------
# Payload validation


def _check_weights_only(value: Any, key_path: str) -> None:
    """Raise unless `value` holds only what torch.load(weights_only=True) rebuilds.

    Types are compared exactly: subclasses such as numpy.float64 (a float) or str-valued enum
    members pickle as their own class and are refused by the weights-only unpickler.
    """
    kind = type(value)
    if kind in _TENSOR_TYPES or kind in _SCALAR_TYPES:
        return
    if kind in _MAPPING_TYPES:
        for key, item in value.items():
            if type(key) not in (str, int):
                raise CheckpointError(
                    f"{key_path}: key {key!r} has type {_type_name(key)}; only str and int keys "
                    "load with torch.load(weights_only=True)"
                )
            _check_weights_only(item, f"{key_path}.{key}")
        return
    if kind in _SEQUENCE_TYPES:
        for index, item in enumerate(value):
            _check_weights_only(item, f"{key_path}[{index}]")
        return
    raise CheckpointError(
        f"{key_path}: a {_type_name(value)} would not load with torch.load(weights_only=True); "
        "store only tensors, dicts, lists, tuples, str, int, float, bool or None (e.g. float(x), "
        "enum.value, torch.from_numpy(array))"
    )


def _check_json_like(value: Any, key_path: str) -> None:
    """Raise unless `value` is a nested structure of JSON primitives (tuples count as arrays)."""
    kind = type(value)
    if kind in _SCALAR_TYPES:
        return
    if kind in _MAPPING_TYPES:
        for key, item in value.items():
            if type(key) is not str:
                raise CheckpointError(
                    f"{key_path}: key {key!r} must be a str, got {_type_name(key)}"
                )
            _check_json_like(item, f"{key_path}.{key}")
        return
    if kind in _SEQUENCE_TYPES:
        for index, item in enumerate(value):
            _check_json_like(item, f"{key_path}[{index}]")
        return
    raise CheckpointError(
        f"{key_path}: a {_type_name(value)} is not a JSON primitive; config and extra hold only "
        "dicts, lists, str, int, float, bool and None (convert enums to .value, arrays to "
        "lists)"
    )


def _check_tensor_dict(value: Any, key_path: str) -> None:
    if type(value) not in _MAPPING_TYPES:
        raise CheckpointError(
            f"{key_path}: expected a state dict (name -> tensor), got {_type_name(value)}"
        )
    for name, tensor in value.items():
        if type(name) is not str:
            raise CheckpointError(
                f"{key_path}: key {name!r} must be a str, got {_type_name(name)}"
            )
        if type(tensor) not in _TENSOR_TYPES:
            raise CheckpointError(
                f"{key_path}.{name}: expected a tensor, got {_type_name(tensor)}"
            )


def _validated_checkpoint(obj: Any, context: str) -> dict[str, Any]:
    """A shallow copy of `obj` checked against the stabledrive checkpoint layout.

    "format" is filled in when absent and "stage" is normalised to its string value. `context`
    prefixes every error message (it names the file or the operation).
    """
    if type(obj) not in _MAPPING_TYPES:
        raise CheckpointError(f"{context}: expected a checkpoint dict, got {_type_name(obj)}")
    checkpoint = dict(obj)
    found_format = checkpoint.setdefault("format", CHECKPOINT_FORMAT)
    if found_format != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{context}: unsupported checkpoint format {found_format!r}; this version reads "
            f"{CHECKPOINT_FORMAT!r}"
        )
    unknown = sorted(set(checkpoint) - set(_REQUIRED_KEYS) - set(_OPTIONAL_KEYS), key=str)
    if unknown:
        raise CheckpointError(
            f"{context}: unknown top-level keys {unknown}; allowed are "
            f"{list(_REQUIRED_KEYS + _OPTIONAL_KEYS)}"
        )
    missing = [key for key in _REQUIRED_KEYS if key not in checkpoint]
    if missing:
        raise CheckpointError(f"{context}: missing required keys {missing}")
    try:
        checkpoint["stage"] = Stage(checkpoint["stage"]).value
    except ValueError:
        known = [stage.value for stage in Stage]
        raise CheckpointError(
            f"{context}: stage {checkpoint['stage']!r} is not one of {known}"
        ) from None
    step = checkpoint["step"]
    if type(step) is not int or step < 0:
        raise CheckpointError(f"{context}: step must be an int >= 0, got {step!r}")
    try:
        for key in ("config", *TRAINING_STATE_KEYS, "extra"):
            if key in checkpoint and type(checkpoint[key]) not in _MAPPING_TYPES:
                raise CheckpointError(f"{key}: expected a dict, got {_type_name(checkpoint[key])}")
        _check_json_like(checkpoint["config"], "config")
        _check_tensor_dict(checkpoint["planner"], "planner")
        if checkpoint.get("scaffold") is not None:
            _check_tensor_dict(checkpoint["scaffold"], "scaffold")
        for key in TRAINING_STATE_KEYS:
            if key in checkpoint:
                _check_weights_only(checkpoint[key], key)
        if "extra" in checkpoint:
            _check_json_like(checkpoint["extra"], "extra")
    except CheckpointError as error:
        raise CheckpointError(f"{context}: {error}") from None
    return checkpoint


# --------------------------------------------------------------------------------------------
# Writing


def _write_atomically(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write `path` through a temporary file in its directory, fsync, then os.replace.

    Readers see either the old file or the complete new one; on any failure the temporary file
    is removed and `path` keeps its previous content (or stays absent).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    # O_EXCL: never follow or clobber an existing file; mode 0o666 lets the umask apply as usual.
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    descriptor = os.open(temporary, flags, 0o666)
    try:
        with os.fdopen(descriptor, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    if os.name == "posix":
        # The rename itself is durable only once the directory entry is on disk.
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)


def _save_torch_atomically(path: Path, obj: Any) -> None:
    _write_atomically(path, lambda handle: torch.save(obj, handle))


def _save_safetensors_atomically(
    path: Path, tensors: Mapping[str, torch.Tensor], metadata: dict[str, str]
) -> None:
    from safetensors.torch import save as safetensors_bytes  # optional dependency, lazy

    # safetensors refuses non-contiguous tensors (the merged tensors never share storage).
    contiguous = {name: tensor.contiguous() for name, tensor in tensors.items()}
    data = safetensors_bytes(contiguous, metadata)
    _write_atomically(path, lambda handle: handle.write(data))


def save_checkpoint(path: PathLike, payload: Mapping[str, Any]) -> None:
    """Validate `payload` and write it atomically as a stabledrive checkpoint.

    Args:
        path: destination file; parent directories are created. An existing file is replaced
            only once the new one is completely written and fsynced.
        payload: the checkpoint dict (module docstring). "format" may be omitted (it is filled
            in); "stage" may be a `Stage` or its string. Not mutated.

    Raises:
        CheckpointError: a required key is missing, a key is unknown, or some value would not
            load with ``torch.load(weights_only=True)``; the message names the key path, e.g.
            ``extra.metrics.l2``. Nothing is written in that case.
    """
    path = Path(path)
    checkpoint = _validated_checkpoint(payload, f"cannot save checkpoint {path}")
    try:
        checkpoint["planner"] = strip_wrapper_prefixes(checkpoint["planner"])
        if checkpoint.get("scaffold") is not None:
            checkpoint["scaffold"] = strip_wrapper_prefixes(checkpoint["scaffold"])
    except CheckpointError as error:
        raise CheckpointError(f"cannot save checkpoint {path}: {error}") from None
    _save_torch_atomically(path, checkpoint)


# --------------------------------------------------------------------------------------------
# Reading


def _require_file(path: Path) -> None:
    if not path.exists():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"{path} is not a regular file")


def _unsafe_globals(path: Path, error: Exception) -> list[str]:
    """Names of the Python globals the file's pickle refers to, found without unpickling."""
    # get_unsafe_globals_in_checkpoint (torch >= 2.5) scans the pickle opcodes, runs nothing.
    finder = getattr(torch.serialization, "get_unsafe_globals_in_checkpoint", None)
    if finder is not None:
        try:
            names = list(finder(path))
        except Exception:  # legacy (non-zip) files: fall back to torch's error message
            names = []
        if names:
            return names
    return re.findall(r"Unsupported (?:global: GLOBAL|class) (\S+)", str(error))


def _torch_load_safely(path: Path, map_location: str | torch.device) -> Any:
    """torch.load with weights_only=True, turning its failures into errors that name the file."""
    _require_file(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        names = _unsafe_globals(path, error) if "Weights only load failed" in str(error) else []
        if not names:
            # The weights-only unpickler also fails on malformed opcodes: a damaged file.
            details = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", str(error))
            reason = details.group(1) if details else (str(error).strip() or "UnpicklingError")
            raise CheckpointError(
                f"{path} is not a valid checkpoint (corrupt or truncated?): "
                f"{reason.splitlines()[0]}"
            ) from error
        raise UnsafeCheckpointError(
            f"refusing to load {path}: it holds arbitrary Python objects ({', '.join(names)}) "
            "that only a full unpickle could rebuild, and unpickling can execute code, so it "
            "will not be unpickled. Only tensors, dicts, lists, tuples, str, int, float, bool and "
            "None are accepted (torch.load weights_only=True). If you trust the file, export its "
            "tensors with your own code to a plain state dict or a .safetensors file."
        ) from None
    except Exception as error:
        message = str(error).strip()
        reason = type(error).__name__ + (f": {message.splitlines()[0]}" if message else "")
        raise CheckpointError(
            f"{path} is not a valid checkpoint (corrupt or truncated?): {reason}"
        ) from error


def load_checkpoint(path: PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a stabledrive checkpoint safely (``torch.load(weights_only=True)``).

    Args:
        path: a file written by `save_checkpoint`.
        map_location: where tensors are placed, as for ``torch.load``.

    Returns:
        The checkpoint dict (module docstring), validated.

    Raises:
        FileNotFoundError: `path` does not exist.
        UnsafeCheckpointError: the file holds arbitrary pickled objects (refused, never run).
        CheckpointError: the file is corrupt or truncated, or holds something that is not a
            stabledrive checkpoint (e.g. a plain state dict: use `load_state_dict_any`).
    """
    path = Path(path)
    if path.suffix == ".safetensors":
        _require_file(path)
        raise CheckpointError(
            f"{path} is a safetensors file, not a stabledrive checkpoint; read its tensors with "
            "load_state_dict_any"
        )
    obj = _torch_load_safely(path, map_location)
    if type(obj) not in _MAPPING_TYPES or not str(obj.get("format", "")).startswith(_FORMAT_FAMILY):
        keys = list(obj)[:_NAMES_SHOWN] if type(obj) in _MAPPING_TYPES else None
        found = f"a dict with keys {keys}" if keys is not None else f"a {_type_name(obj)}"
        raise CheckpointError(
            f"{path} is not a stabledrive checkpoint (no 'format': {CHECKPOINT_FORMAT!r}); it "
            f"holds {found}. Plain, mmengine-style and safetensors files are read by "
            "load_state_dict_any."
        )
    return _validated_checkpoint(obj, f"{path} is not a valid stabledrive checkpoint")


def _is_tensor_dict(obj: Any) -> bool:
    return (
        type(obj) in _MAPPING_TYPES
        and len(obj) > 0
        and all(type(key) is str and isinstance(value, torch.Tensor) for key, value in obj.items())
    )


@dataclasses.dataclass(frozen=True)
class _ModelFile:
    """A model file read safely: its layout, its model state dict and what surrounds it."""

    kind: CheckpointKind
    state_dict: dict[str, torch.Tensor]
    container: dict[str, Any]  # the whole loaded dict; the metadata strings for safetensors


def _read_safetensors(path: Path) -> _ModelFile:
    try:
        from safetensors import safe_open  # optional dependency, imported lazily
    except ImportError:
        raise ImportError(
            f"reading {path} needs the optional 'safetensors' package (pip install safetensors)"
        ) from None
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            metadata = dict(handle.metadata() or {})
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
    except Exception as error:
        raise CheckpointError(
            f"{path} is not a valid safetensors file (corrupt or truncated?): {error}"
        ) from error
    return _ModelFile(CheckpointKind.SAFETENSORS, tensors, metadata)


def _read_model_file(path: PathLike) -> _ModelFile:
    """Read any supported layout safely and find its model state dict."""
    path = Path(path)
    if path.suffix == ".safetensors":
        _require_file(path)
        return _read_safetensors(path)
    obj = _torch_load_safely(path, "cpu")
    if type(obj) in _MAPPING_TYPES and str(obj.get("format", "")).startswith(_FORMAT_FAMILY):
        checkpoint = _validated_checkpoint(obj, f"{path} is not a valid stabledrive checkpoint")
        return _ModelFile(CheckpointKind.STABLEDRIVE, dict(checkpoint["planner"]), checkpoint)
    if _is_tensor_dict(obj):
        return _ModelFile(CheckpointKind.PLAIN, dict(obj), {})
    if type(obj) in _MAPPING_TYPES and type(obj.get("state_dict")) in _MAPPING_TYPES:
        state_dict = obj["state_dict"]
        if not _is_tensor_dict(state_dict):
            not_tensors = [str(name) for name, value in state_dict.items()
                           if type(name) is not str or not isinstance(value, torch.Tensor)]
            problem = (f"{len(not_tensors)} entries are not name -> tensor: "
                       f"{_name_list(not_tensors)}" if not_tensors else "it is empty")
            raise CheckpointError(f"{path}: 'state_dict' must map names to tensors; {problem}")
        return _ModelFile(CheckpointKind.MMENGINE, dict(state_dict), dict(obj))
    if type(obj) in _MAPPING_TYPES:
        found = f"a dict with keys {_name_list([str(key) for key in obj])}"
    else:
        found = f"a {_type_name(obj)}"
    raise CheckpointError(
        f"{path}: cannot find model weights; it holds {found}. Accepted layouts: a stabledrive "
        "checkpoint, a flat name -> tensor state dict, an mmengine-style dict with 'state_dict', "
        "or a .safetensors file"
    )


def load_state_dict_any(path: PathLike) -> tuple[dict[str, torch.Tensor], CheckpointKind]:
    """Load model weights safely from any supported layout, on CPU.

    Accepts a stabledrive checkpoint (returns its "planner"), a plain state dict (a flat
    name -> tensor dict), an mmengine-style dict (returns its "state_dict"), or a
    ``.safetensors`` file (needs the optional ``safetensors`` package). Pickled files are read
    with ``torch.load(weights_only=True)`` only.

    Returns:
        (state_dict, kind): the name -> tensor dict and the layout it came from.

    Raises:
        FileNotFoundError: `path` does not exist.
        UnsafeCheckpointError: the file holds arbitrary pickled objects (refused, never run).
        CheckpointError: the file is corrupt, truncated or of no accepted layout.
        ImportError: a .safetensors file and the safetensors package is not installed.
    """
    model_file = _read_model_file(path)
    return model_file.state_dict, model_file.kind


# --------------------------------------------------------------------------------------------
# Train–retire


def retire(
    checkpoint: Mapping[str, Any], scaffold_prefix: str = DEFAULT_SCAFFOLD_PREFIX
) -> dict[str, Any]:
    """Turn an MSTS-trained endpoint (T1) into its deployable form T1-off (SPEC §4 step 3).

    Drops exactly the scaffold tensors ("scaffold") and the training state ("optimizer",
    "scheduler", "rng"); "config", "step" and every planner tensor are kept unchanged, so T1-off
    has the same state-dict keys, shapes and dtypes as the SMM-only endpoint T0.

    Args:
        checkpoint: a stabledrive checkpoint dict (e.g. from `load_checkpoint`); not mutated.
        scaffold_prefix: planner keys starting with it (after unwrapping) are scaffold tensors
            that leaked into the planner, which is refused.

    Returns:
        A new checkpoint with stage "retired" and extra["retire"] recording the source stage,
        the dropped keys, and the number of scaffold tensors and of their elements
        ("scaffold_parameters": parameters and buffers, which a state dict cannot tell apart).

    Raises:
        CheckpointError: not a valid checkpoint, or the planner holds scaffold-prefixed keys.
    """
    if not scaffold_prefix:
        raise ValueError("scaffold_prefix must be a non-empty string")
    retired = _validated_checkpoint(checkpoint, "cannot retire")
    leaked = [
        name for name in retired["planner"] if _strip_name(name).startswith(scaffold_prefix)
    ]
    if leaked:
        raise CheckpointError(
            f"cannot retire: {len(leaked)} planner keys start with the scaffold prefix "
            f"{scaffold_prefix!r}: {_name_list(leaked)}. Scaffold tensors belong under 'scaffold', "
            "never in the planner state dict."
        )
    scaffold = retired.pop("scaffold", None) or {}
    dropped = ["scaffold"] if scaffold else []
    dropped += [key for key in TRAINING_STATE_KEYS if key in retired]
    for key in TRAINING_STATE_KEYS:
        retired.pop(key, None)
    record = {
        "from_stage": retired["stage"],
        "dropped": dropped,
        "scaffold_tensors": len(scaffold),
        "scaffold_parameters": _numel(scaffold),
    }
    retired["planner"] = dict(retired["planner"])
    retired["stage"] = Stage.RETIRED.value
    retired["extra"] = {**retired.get("extra", {}), "retire": record}
    return retired


# --------------------------------------------------------------------------------------------
# Fixed-midpoint merge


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
        return {name: list(value) if isinstance(value, tuple) else value
                for name, value in values.items()}

    def to_markdown(self) -> str:
        """A two-column Markdown table of the merge."""
        rows = [
            ("alpha (weight of B)", f"{self.alpha:g}"),
            ("interpolated floating tensors",
             f"{len(self.merged)} ({self.merged_elements:,} elements)"),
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
    """Raise one StateDictMismatchError listing every reason `a` and `b` cannot be merged."""
    problems = []
    for side, state_dict in (("A", a), ("B", b)):
        not_tensors = [
            str(name) for name, value in state_dict.items() if not isinstance(value, torch.Tensor)
        ]
        if not_tensors:
            problems.append(
                f"{len(not_tensors)} entries of {side} are not tensors: {_name_list(not_tensors)}"
            )
    only_a = [name for name in a if name not in b]
    only_b = [name for name in b if name not in a]
    if only_a:
        problems.append(f"{len(only_a)} names only in A: {_name_list(only_a)}")
    if only_b:
        problems.append(f"{len(only_b)} names only in B: {_name_list(only_b)}")
    shared = [
        name for name in a
        if name in b and isinstance(a[name], torch.Tensor) and isinstance(b[name], torch.Tensor)
    ]
    shapes = [
        f"{name} {tuple(a[name].shape)} vs {tuple(b[name].shape)}"
        for name in shared if a[name].shape != b[name].shape
    ]
    dtypes = [
        f"{name} {a[name].dtype} vs {b[name].dtype}"
        for name in shared if a[name].dtype != b[name].dtype
    ]
    if shapes:
        problems.append(f"{len(shapes)} shape mismatches (A vs B): {_name_list(shapes)}")
    if dtypes:
        problems.append(f"{len(dtypes)} dtype mismatches (A vs B): {_name_list(dtypes)}")
    unequal = [
        name
        for name in shared
        if not a[name].is_floating_point()
        and (a[name].shape, a[name].dtype) == (b[name].shape, b[name].dtype)
        and not torch.equal(a[name], b[name].to(a[name].device))
    ]
    if unequal:
        problems.append(
            f"{len(unequal)} non-floating tensors differ between A and B (they are copied, so "
            f"they must be equal): {_name_list(unequal)}"
        )
    if problems:
        raise StateDictMismatchError("cannot merge state dicts:\n  " + "\n  ".join(problems))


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


def _check_same_architecture(config_a: Mapping[str, Any], config_b: Mapping[str, Any]) -> None:
    """Raise unless the "model" sub-configs agree (skipped when either config lacks one)."""
    model_a, model_b = config_a.get("model"), config_b.get("model")
    if not isinstance(model_a, Mapping) or not isinstance(model_b, Mapping):
        return
    flat_a, flat_b = _flatten(model_a, "model."), _flatten(model_b, "model.")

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
            f"{_name_list(differing)}"
        )


def _excluded_entries(side: str, model_file: _ModelFile) -> list[str]:
    if model_file.kind is CheckpointKind.STABLEDRIVE:
        candidates = ("scaffold", *TRAINING_STATE_KEYS)
        keys = [key for key in candidates if model_file.container.get(key) is not None]
    elif model_file.kind is CheckpointKind.MMENGINE:
        keys = [str(key) for key in model_file.container if key not in ("state_dict", "meta")]
    else:
        keys = []
    return [f"{side}.{key}" for key in keys]


def _source_record(path: Path, model_file: _ModelFile) -> dict[str, Any]:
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
    file_a, file_b = _read_model_file(path_a), _read_model_file(path_b)
    if file_a.kind is CheckpointKind.STABLEDRIVE and file_b.kind is CheckpointKind.STABLEDRIVE:
        _check_same_architecture(file_a.container["config"], file_b.container["config"])
    merged, report = merge_state_dicts(file_a.state_dict, file_b.state_dict, alpha)
    report = dataclasses.replace(
        report, excluded=tuple(_excluded_entries("A", file_a) + _excluded_entries("B", file_b))
    )
    sources = [_source_record(path_a, file_a), _source_record(path_b, file_b)]
    record = {"alpha": alpha, "sources": sources, "report": report.to_dict()}

    if out_path.suffix == ".safetensors":
        metadata = {key: json.dumps(value) for key, value in record.items()}
        if file_a.kind is CheckpointKind.STABLEDRIVE:
            metadata["config"] = json.dumps(file_a.container["config"])
        _save_safetensors_atomically(out_path, merged, metadata)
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
        meta = {**meta, **record} if type(meta) in _MAPPING_TYPES else record
        _save_torch_atomically(out_path, {"state_dict": merged, "meta": meta})
    else:
        _save_torch_atomically(out_path, merged)
    return report


# --------------------------------------------------------------------------------------------
# Inspection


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
    model_file = _read_model_file(path)
    ours = model_file.kind is CheckpointKind.STABLEDRIVE
    # Safetensors metadata is free-form strings: it never holds training state.
    has_containers = model_file.kind in (CheckpointKind.STABLEDRIVE, CheckpointKind.MMENGINE)
    container = model_file.container if has_containers else {}
    scaffold = (container.get("scaffold") or {}) if ours else {}
    config = container.get("config", {}) if ours else {}
    step = container.get("step") if ours else None
    meta = container.get("meta")
    if not ours and type(meta) in _MAPPING_TYPES and type(meta.get("iter")) is int:
        step = meta["iter"]
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "sha256": file_sha256(path),
        "kind": model_file.kind.value,
        "stage": container.get("stage") if ours else None,
        "step": step,
        "planner_tensors": len(model_file.state_dict),
        "planner_parameters": _numel(model_file.state_dict),
        "planner_dtypes": _dtype_counts(model_file.state_dict),
        "scaffold_tensors": len(scaffold),
        "scaffold_parameters": _numel(scaffold),
        "has_optimizer": container.get("optimizer") is not None,
        "has_scheduler": container.get("scheduler") is not None,
        "has_rng": ours and container.get("rng") is not None,
        "config_sections": sorted(config),
        "model_config": config.get("model") if isinstance(config.get("model"), Mapping) else None,
        "extra": container.get("extra") if ours else None,
    }


# --------------------------------------------------------------------------------------------
# Random-number state for exact resumption


def capture_rng_state() -> dict[str, Any]:
    """The global RNG states (torch CPU, every CUDA device, numpy, Python) as "rng" payload.

    Everything is stored as tensors and plain scalars, so it loads with weights_only=True. The
    states are rank-local: under DDP each rank saves and restores its own.
    """
    bit_generator, keys, position, has_gauss, cached_gaussian = np.random.get_state()
    python_version, python_state, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": bit_generator,
            "keys": torch.from_numpy(keys.astype(np.int64)),  # uint32 has no weights-only form
            "position": int(position),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "python": {
            "version": python_version,
            "state": torch.tensor(python_state, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the global RNG states written by `capture_rng_state` (missing parts are skipped).

    Raises:
        ValueError: the saved CUDA states are for a different number of devices.
    """
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "numpy" in state:
        saved = state["numpy"]
        np.random.set_state(
            (
                saved["bit_generator"],
                saved["keys"].numpy().astype(np.uint32),
                saved["position"],
                saved["has_gauss"],
                saved["cached_gaussian"],
            )
        )
    if "python" in state:
        saved = state["python"]
        internal_state = tuple(int(value) for value in saved["state"].tolist())
        random.setstate((saved["version"], internal_state, saved["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        if len(state["cuda"]) != torch.cuda.device_count():
            raise ValueError(
                f"rng.cuda holds {len(state['cuda'])} device states but "
                f"{torch.cuda.device_count()} CUDA devices are visible"
            )
        torch.cuda.set_rng_state_all(state["cuda"])
