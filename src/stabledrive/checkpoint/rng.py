"""Random-number state for exact resumption, stored so it loads with ``weights_only=True``."""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray
import torch


def _numpy_state() -> tuple[str, NDArray[np.uint32], int, int, float]:
    """numpy's legacy global state as its 5-tuple (``get_state`` is typed as a union)."""
    state = np.random.get_state(legacy=True)
    assert isinstance(state, tuple)
    return state


def capture_rng_state() -> dict[str, Any]:
    """The global RNG states (torch CPU, every CUDA device, numpy, Python) as "rng" payload.

    Everything is stored as tensors and plain scalars, so it loads with weights_only=True. The
    states are rank-local: under DDP each rank saves and restores its own.
    """
    bit_generator, keys, position, has_gauss, cached_gaussian = _numpy_state()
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
