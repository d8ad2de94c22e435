"""Export the model weights of any supported file as a plain ``{"state_dict": ...}`` file.

The output holds nothing but the name -> tensor dict (the planner's for a stabledrive
checkpoint; the model's for plain, mmengine and safetensors inputs), so other codebases load it
with ``torch.load(path, weights_only=True)["state_dict"]`` or mmengine's ``load_checkpoint``.
An output ending in ``.safetensors`` gets the flat tensors in that format instead.
"""

from __future__ import annotations

from pathlib import Path

from stabledrive.checkpoint.io import (CheckpointKind, PathLike, read_model_file,
                                       save_safetensors, save_torch, strip_wrapper_prefixes)


def export_state_dict(path: PathLike, out_path: PathLike) -> tuple[CheckpointKind, int]:
    """Write the model state dict of ``path`` (read safely, any layout) to ``out_path``.

    Wrapper prefixes ("module.", "_orig_mod.") are removed; the file is written atomically.

    Returns:
        (the input's layout, the number of tensors written).

    Raises:
        ValueError: ``out_path`` is the input.
        CheckpointError / UnsafeCheckpointError / FileNotFoundError: the input cannot be read
            safely.
        OptionalDependencyError: a .safetensors input or output without safetensors installed.
    """
    path, out_path = Path(path), Path(out_path)
    if path.exists() and out_path.exists() and out_path.resolve() == path.resolve():
        raise ValueError(f"{out_path} is the input; export to a new file")
    model_file = read_model_file(path)
    state_dict = strip_wrapper_prefixes(model_file.state_dict)
    if out_path.suffix == ".safetensors":
        save_safetensors(out_path, state_dict, {"source_kind": model_file.kind.value})
    else:
        save_torch(out_path, {"state_dict": state_dict})
    return model_file.kind, len(state_dict)
