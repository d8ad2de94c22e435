"""Checkpoint files: the format, safe loading of every supported layout, atomic writes.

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
import os
import pickle
import re
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import torch

from stabledrive.checkpoint import mmengine
from stabledrive.outputs import open_output, write_bytes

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

# typing.Union, not `|`: this alias is evaluated at import, and the agent path runs on 3.9.
PathLike = Union[str, os.PathLike[str]]


class Stage(str, enum.Enum):
    """Where in the training protocol (SPEC §4) a checkpoint was written."""

    BASE = "base"  # (0) base planner without memory
    SMM_INIT = "smm-init"  # (1) θ_init, SMM added to the base planner
    SMM = "smm"  # (2) SMM-only branch, endpoint T0
    MSTS = "msts"  # (2) SMM + MSTS branch, endpoint T1 (scaffold still attached)
    MOMENTUM = "momentum"  # MomAD-style momentum baseline (MomAD†)
    RETIRED = "retired"  # (3) T1-off: T1 with the scaffold dropped
    MERGED = "merged"  # (4) fixed midpoint of two endpoints
    PERCEPTION = "perception"  # camera detector (backbone, neck, sparse detector), SPEC §9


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


class OptionalDependencyError(ValueError):
    """An optional extra of stabledrive is needed and not installed."""


SAFETENSORS_HINT = "pip install 'stabledrive[safetensors]'"


def _require_safetensors(action: str) -> None:
    try:
        import safetensors  # noqa: F401 - optional dependency, imported lazily
    except ImportError:
        raise OptionalDependencyError(
            f"{action} needs the optional 'safetensors' package: {SAFETENSORS_HINT}") from None


class StateDictMismatchError(ValueError):
    """Two state dicts cannot be merged: names, shapes, dtypes or non-floating values differ.

    The message is one line: each problem counted with its first few names. Code that wants
    every name reads ``problems``.

    Attributes:
        problems: every name of each problem, keyed by what is wrong as the message says it
            (e.g. ``"names only in A"``, ``"shape mismatches (A vs B)"``), in the order found.
        sources: what the message starts with ("" or e.g. ``"A = a.pt, B = b.pt: "``).
    """

    def __init__(self, problems: Mapping[str, Sequence[str]], sources: str = "") -> None:
        self.problems = {what: list(names) for what, names in problems.items() if names}
        self.sources = sources
        found = "; ".join(f"{len(names)} {what}: {name_list(names)}"
                          for what, names in self.problems.items())
        super().__init__(f"{sources}cannot merge state dicts: {found}")

    def from_sources(self, sources: str) -> StateDictMismatchError:
        """The same problems, the message starting with ``sources`` (the files A and B are)."""
        return StateDictMismatchError(self.problems, sources)


# --------------------------------------------------------------------------------------------
# Small helpers


def name_list(names: Sequence[str]) -> str:
    """The first few names, quoted, and how many were left out: ``['a', 'b', ... and 3 more]``.

    For error messages about state-dict keys or config fields.
    """
    shown = ", ".join(repr(name) for name in names[:_NAMES_SHOWN])
    hidden = len(names) - _NAMES_SHOWN
    return f"[{shown}{f', ... and {hidden} more' if hidden > 0 else ''}]"


def check_state_dict_fits(expected: Mapping[str, Any], found: Mapping[str, Any],
                          source: str) -> None:
    """Refuse, in one line, tensors that ``load_state_dict(strict=True)`` would reject.

    Args:
        expected: the receiving module's ``state_dict()``.
        found: the tensors to load.
        source: what they come from (the message starts with it).

    Raises:
        CheckpointError: names missing or unexpected, or shapes that differ (counted, the first
            few named), e.g. a checkpoint of another version of a module.
    """
    missing = [name for name in expected if name not in found]
    unexpected = [name for name in found if name not in expected]
    shapes = [f"{name} {tuple(found[name].shape)} (expected {tuple(expected[name].shape)})"
              for name in expected
              if name in found and tuple(found[name].shape) != tuple(expected[name].shape)]
    problems = [f"{len(names)} {what} {name_list(names)}" for what, names in
                (("missing", missing), ("unexpected", unexpected), ("of another shape", shapes))
                if names]
    if problems:
        raise CheckpointError(f"{source}: the tensors do not fit the model of its config "
                              f"(another version of the code?): {'; '.join(problems)}")


def _type_name(value: Any) -> str:
    kind = type(value)
    if kind.__module__ == "builtins":
        return kind.__qualname__
    return f"{kind.__module__}.{kind.__qualname__}"


def element_count(state_dict: Mapping[str, torch.Tensor]) -> int:
    """The number of scalars in all tensors of ``state_dict`` (parameters and buffers alike)."""
    return sum(tensor.numel() for tensor in state_dict.values())


def unwrapped_name(name: str) -> str:
    """A state-dict key as the unwrapped module names it: leading "module." / "_orig_mod."
    prefixes and "_orig_mod" path components of compiled submodules removed."""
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
        clean = unwrapped_name(name)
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


def validated_checkpoint(obj: Any, context: str) -> dict[str, Any]:
    """A shallow copy of `obj` checked against the stabledrive checkpoint layout.

    "format" is filled in when absent and "stage" is normalised to its string value. `context`
    prefixes every error message (it names the file or the operation).

    Raises:
        CheckpointError: a key is missing or unknown, or a value has the wrong type (the
            message names its key path, e.g. ``extra.metrics.l2``).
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


def save_torch(path: PathLike, obj: Any) -> None:
    """``torch.save(obj)`` to ``path`` through `stabledrive.outputs.open_output`.

    A regular file is replaced only once the new one is complete; a FIFO or character device
    is written through. Raises the ``OSError`` of a failed write (``No space left on device``,
    ``File too large``) naming ``path``, not the ``RuntimeError`` torch's zip writer turns it
    into.
    """
    with open_output(path, "wb") as handle:
        try:
            torch.save(obj, handle)
        except RuntimeError as error:
            if isinstance(error.__context__, OSError):
                raise error.__context__ from None
            raise


def save_safetensors(path: PathLike, tensors: Mapping[str, torch.Tensor],
                     metadata: dict[str, str]) -> None:
    """Write ``tensors`` (name -> tensor) and ``metadata`` as a .safetensors file at ``path``.

    Needs the optional safetensors package (imported here, lazily); written through
    `stabledrive.outputs.write_bytes`.

    Raises:
        OptionalDependencyError: safetensors is not installed.
    """
    _require_safetensors(f"writing {path}")
    from safetensors.torch import save as safetensors_bytes

    # safetensors refuses non-contiguous tensors (the merged tensors never share storage).
    contiguous = {name: tensor.contiguous() for name, tensor in tensors.items()}
    write_bytes(path, safetensors_bytes(contiguous, metadata))


def save_checkpoint(path: PathLike, payload: Mapping[str, Any]) -> None:
    """Validate `payload` and write it atomically as a stabledrive checkpoint.

    Args:
        path: destination file, written through `stabledrive.outputs.open_output`: parent
            folders are created; an existing file is replaced only once the new one is
            completely written and fsynced; a symlink is followed; a FIFO or device written
            through.
        payload: the checkpoint dict (module docstring). "format" may be omitted (it is filled
            in); "stage" may be a `Stage` or its string. Not mutated.

    Raises:
        CheckpointError: a required key is missing, a key is unknown, or some value would not
            load with ``torch.load(weights_only=True)``; the message names the key path, e.g.
            ``extra.metrics.l2``. Nothing is written in that case.
    """
    path = Path(path)
    checkpoint = validated_checkpoint(payload, f"cannot save checkpoint {path}")
    try:
        checkpoint["planner"] = strip_wrapper_prefixes(checkpoint["planner"])
        if checkpoint.get("scaffold") is not None:
            checkpoint["scaffold"] = strip_wrapper_prefixes(checkpoint["scaffold"])
    except CheckpointError as error:
        raise CheckpointError(f"cannot save checkpoint {path}: {error}") from None
    save_torch(path, checkpoint)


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
        with mmengine.allowlisted():  # numpy values and mmengine history buffers, built safely
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        names = _unsafe_globals(path, error) if "Weights only load failed" in str(error) else []
        if mmengine.needs_allowlist(names):
            raise UnsafeCheckpointError(
                f"refusing to load {path}: it holds numpy values or mmengine history buffers "
                f"({', '.join(names[:_NAMES_SHOWN])}), which torch {torch.__version__} cannot "
                "rebuild safely; torch >= 2.5 (torch.serialization.safe_globals) reads them"
            ) from None
        names = [name for name in names if name not in mmengine.SAFE_GLOBAL_NAMES]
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
    return validated_checkpoint(obj, f"{path} is not a valid stabledrive checkpoint")


def _is_tensor_dict(obj: Any) -> bool:
    return (
        type(obj) in _MAPPING_TYPES
        and len(obj) > 0
        and all(type(key) is str and isinstance(value, torch.Tensor) for key, value in obj.items())
    )


@dataclasses.dataclass(frozen=True)
class ModelFile:
    """A model file read safely by `read_model_file`.

    Attributes:
        kind: the file's layout.
        state_dict: its model weights, name -> tensor (our format's "planner").
        container: the whole loaded dict (validated for our format; mmengine's meta made
            JSON-ready); for safetensors the metadata strings.
    """

    kind: CheckpointKind
    state_dict: dict[str, torch.Tensor]
    container: dict[str, Any]


def _read_safetensors(path: Path) -> ModelFile:
    _require_safetensors(f"reading {path}")
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:
            metadata = dict(handle.metadata() or {})
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
    except Exception as error:
        raise CheckpointError(
            f"{path} is not a valid safetensors file (corrupt or truncated?): {error}"
        ) from error
    return ModelFile(CheckpointKind.SAFETENSORS, tensors, metadata)


def read_model_file(path: PathLike) -> ModelFile:
    """Read any supported layout safely (as `load_state_dict_any`) and find its model weights.

    Raises:
        FileNotFoundError / UnsafeCheckpointError / CheckpointError /
        OptionalDependencyError: as `load_state_dict_any`.
    """
    path = Path(path)
    if path.suffix == ".safetensors":
        _require_file(path)
        return _read_safetensors(path)
    obj = _torch_load_safely(path, "cpu")
    if type(obj) in _MAPPING_TYPES and str(obj.get("format", "")).startswith(_FORMAT_FAMILY):
        checkpoint = validated_checkpoint(obj, f"{path} is not a valid stabledrive checkpoint")
        return ModelFile(CheckpointKind.STABLEDRIVE, dict(checkpoint["planner"]), checkpoint)
    if _is_tensor_dict(obj):
        return ModelFile(CheckpointKind.PLAIN, dict(obj), {})
    if type(obj) in _MAPPING_TYPES and type(obj.get("state_dict")) in _MAPPING_TYPES:
        state_dict = obj["state_dict"]
        if not _is_tensor_dict(state_dict):
            not_tensors = [str(name) for name, value in state_dict.items()
                           if type(name) is not str or not isinstance(value, torch.Tensor)]
            problem = (f"{len(not_tensors)} entries are not name -> tensor: "
                       f"{name_list(not_tensors)}" if not_tensors else "it is empty")
            raise CheckpointError(f"{path}: 'state_dict' must map names to tensors; {problem}")
        # meta / message_hub: numpy values and history buffers as builtins (JSON-ready).
        container = {key: value if key == "state_dict" else mmengine.to_plain(value)
                     for key, value in obj.items()}
        return ModelFile(CheckpointKind.MMENGINE, dict(state_dict), container)
    if type(obj) in _MAPPING_TYPES:
        found = f"a dict with keys {name_list([str(key) for key in obj])}"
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
        OptionalDependencyError: a .safetensors file and the safetensors package is not
            installed (``pip install 'stabledrive[safetensors]'``).
    """
    model_file = read_model_file(path)
    return model_file.state_dict, model_file.kind
