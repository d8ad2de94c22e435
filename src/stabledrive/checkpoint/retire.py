"""Train–retire: T1 → T1-off by dropping the MSTS scaffold and the training state (SPEC §4
step 3)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


from stabledrive.checkpoint.io import (
    CheckpointError,
    DEFAULT_SCAFFOLD_PREFIX,
    Stage,
    TRAINING_STATE_KEYS,
    element_count,
    name_list,
    unwrapped_name,
    validated_checkpoint,
)


def retire(
    checkpoint: Mapping[str, Any], scaffold_prefix: str = DEFAULT_SCAFFOLD_PREFIX,
    require_scaffold: bool = True,
) -> dict[str, Any]:
    """Turn an MSTS-trained endpoint (T1) into its deployable form T1-off (SPEC §4 step 3).

    Drops exactly the scaffold tensors ("scaffold") and the training state ("optimizer",
    "scheduler", "rng"); "config", "step" and every planner tensor are kept unchanged, so T1-off
    has the same state-dict keys, shapes and dtypes as the SMM-only endpoint T0.

    Args:
        checkpoint: a stabledrive checkpoint dict (e.g. from `load_checkpoint`); not mutated.
        scaffold_prefix: planner keys starting with it (after unwrapping) are scaffold tensors
            that leaked into the planner, which is refused.
        require_scaffold: refuse a checkpoint without scaffold tensors (retiring a T0 or base
            checkpoint is a mistake: it would "succeed" and change nothing but the stage).

    Returns:
        A new checkpoint with stage "retired" and extra["retire"] recording the source stage,
        the dropped keys, and the number of scaffold tensors and of their elements
        ("scaffold_parameters": parameters and buffers, which a state dict cannot tell apart).

    Raises:
        CheckpointError: not a valid checkpoint, the planner holds scaffold-prefixed keys, or
            (``require_scaffold``) it has no scaffold.
    """
    if not scaffold_prefix:
        raise ValueError("scaffold_prefix must be a non-empty string")
    retired = validated_checkpoint(checkpoint, "cannot retire")
    leaked = [name for name in retired["planner"]
              if unwrapped_name(name).startswith(scaffold_prefix)]
    if leaked:
        raise CheckpointError(
            f"cannot retire: {len(leaked)} planner keys start with the scaffold prefix "
            f"{scaffold_prefix!r}: {name_list(leaked)}. Scaffold tensors belong under 'scaffold', "
            "never in the planner state dict."
        )
    scaffold = retired.pop("scaffold", None) or {}
    if require_scaffold and not scaffold:
        raise CheckpointError(
            f"cannot retire: this {retired['stage']!r} checkpoint has no MSTS scaffold; retire "
            f"takes an msts (T1) endpoint, whose scaffold it drops")
    dropped = ["scaffold"] if scaffold else []
    dropped += [key for key in TRAINING_STATE_KEYS if key in retired]
    for key in TRAINING_STATE_KEYS:
        retired.pop(key, None)
    record = {
        "from_stage": retired["stage"],
        "dropped": dropped,
        "scaffold_tensors": len(scaffold),
        "scaffold_parameters": element_count(scaffold),
    }
    retired["planner"] = dict(retired["planner"])
    retired["stage"] = Stage.RETIRED.value
    retired["extra"] = {**retired.get("extra", {}), "retire": record}
    return retired
