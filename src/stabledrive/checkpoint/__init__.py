"""Checkpoints: the file format, safe loading, train–retire, the fixed midpoint, inspection.

* `io`: the stabledrive checkpoint format, safe reading of ours / plain PyTorch / mmengine /
  safetensors files (never arbitrary unpickling), writing (`save_checkpoint`, `save_torch`,
  `save_safetensors`), `Stage`, errors, and the small public helpers the siblings share
  (`read_model_file`, `ModelFile`, `validated_checkpoint`, `name_list`, `element_count`,
  `unwrapped_name`);
* `retire`: T1 → T1-off (drop the MSTS scaffold and the training state);
* `merge`: θ = (1 − α)·T0 + α·T1-off over matched tensors, mismatches are errors;
* `inspect`: a JSON-ready summary of a model file;
* `rng`: the global RNG state for exact resumption.

May import: torch, numpy, the standard library and `stabledrive.outputs` only (no model, data
or training code), so every other package can use it.
"""

from stabledrive.checkpoint.inspect import inspect_checkpoint
from stabledrive.checkpoint.io import (
    CHECKPOINT_FORMAT,
    DEFAULT_SCAFFOLD_PREFIX,
    TRAINING_STATE_KEYS,
    WRAPPER_PREFIXES,
    CheckpointError,
    CheckpointKind,
    Stage,
    StateDictMismatchError,
    UnsafeCheckpointError,
    check_state_dict_fits,
    load_checkpoint,
    load_state_dict_any,
    save_checkpoint,
    strip_wrapper_prefixes,
)
from stabledrive.checkpoint.merge import MergeReport, merge_checkpoints, merge_state_dicts
from stabledrive.checkpoint.retire import retire
from stabledrive.checkpoint.rng import capture_rng_state, restore_rng_state
from stabledrive.outputs import file_sha256  # re-exported: callers hash the files they load

__all__ = [
    "CHECKPOINT_FORMAT",
    "DEFAULT_SCAFFOLD_PREFIX",
    "TRAINING_STATE_KEYS",
    "WRAPPER_PREFIXES",
    "CheckpointError",
    "CheckpointKind",
    "MergeReport",
    "Stage",
    "StateDictMismatchError",
    "UnsafeCheckpointError",
    "capture_rng_state",
    "check_state_dict_fits",
    "file_sha256",
    "inspect_checkpoint",
    "load_checkpoint",
    "load_state_dict_any",
    "merge_checkpoints",
    "merge_state_dicts",
    "restore_rng_state",
    "retire",
    "save_checkpoint",
    "strip_wrapper_prefixes",
]
