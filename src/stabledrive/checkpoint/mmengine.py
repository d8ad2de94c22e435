"""What OpenMMLab 2.x (mmengine) checkpoints hold beside tensors, made readable without code.

mmengine's ``Runner.save_checkpoint`` writes ``{"meta", "state_dict", "message_hub",
"optimizer", "param_schedulers"}``. Besides tensors and builtins, ``meta`` and ``message_hub``
carry numpy scalars and arrays (e.g. a hook's best score, ``runtime_info`` values) and
``message_hub["log_scalars"]`` maps names to ``mmengine.logging.history_buffer.HistoryBuffer``
objects (their state: ``_log_history`` / ``_count_history`` arrays and ``max_length``).

``torch.load(weights_only=True)`` refuses all of these. :data:`SAFE_GLOBALS` is an allowlist for
``torch.serialization.safe_globals`` (torch >= 2.5): numpy's array / scalar / dtype
reconstructors, which build values from bytes, and an attribute-only stand-in for
``HistoryBuffer``. The weights-only unpickler then rebuilds these and nothing else: no mmengine
import, no ``__reduce__`` of a foreign class, no code from the file. :func:`to_plain` turns the
result into tensors and JSON-ready builtins.
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch

HISTORY_BUFFER = "mmengine.logging.history_buffer.HistoryBuffer"


class HistoryBufferRecord:
    """Stand-in for mmengine's ``HistoryBuffer``: the unpickler only fills its ``__dict__``.

    It has no ``__setstate__`` and no behaviour, so loading runs none of mmengine's code.
    """

    def as_dict(self) -> dict[str, Any]:
        """The buffer's state as builtins: ``log_history``, ``count_history``, ``max_length``."""
        state = vars(self)
        return {"log_history": to_plain(state.get("_log_history", [])),
                "count_history": to_plain(state.get("_count_history", [])),
                "max_length": to_plain(state.get("max_length"))}


def _numpy_globals() -> list[tuple[Any, str]]:
    """numpy's pickle reconstructors under the module names numpy 1.x and 2.x write."""
    reconstruct = np.ndarray(0).__reduce__()[0]  # multiarray._reconstruct, whatever its module
    scalar = np.float64(0).__reduce__()[0]  # multiarray.scalar
    out: list[tuple[Any, str]] = []
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out += [(reconstruct, f"{module}._reconstruct"), (scalar, f"{module}.scalar")]
    out += [(np.ndarray, "numpy.ndarray"), (np.dtype, "numpy.dtype")]
    # numpy >= 1.25 pickles a dtype's class by name (numpy.dtypes.Float64DType, ...).
    for code in "?bhilqBHILQefdgFDGUSVMm":
        kind = type(np.dtype(code))
        out.append((kind, f"{kind.__module__}.{kind.__qualname__}"))
    return out


#: (object, qualified name) pairs for ``torch.serialization.safe_globals``.
SAFE_GLOBALS: list[tuple[Any, str]] = _numpy_globals() + [(HistoryBufferRecord, HISTORY_BUFFER)]
#: The names of :data:`SAFE_GLOBALS` (left out when a refusal lists what a file needs).
SAFE_GLOBAL_NAMES = frozenset(name for _, name in SAFE_GLOBALS)


def allowlisted() -> contextlib.AbstractContextManager[Any]:
    """A context in which ``torch.load(weights_only=True)`` also rebuilds :data:`SAFE_GLOBALS`
    (a no-op on torch < 2.5, which has no ``safe_globals``: such files are then refused)."""
    safe_globals = getattr(torch.serialization, "safe_globals", None)
    return safe_globals(SAFE_GLOBALS) if safe_globals is not None else contextlib.nullcontext()


def needs_allowlist(names: list[str]) -> bool:
    """Whether every global a refused file needs is in :data:`SAFE_GLOBALS` (so only an old
    torch, without ``safe_globals``, refused it)."""
    return bool(names) and all(name in SAFE_GLOBAL_NAMES for name in names)


def to_plain(value: Any) -> Any:
    """``value`` with numpy scalars as Python scalars, numpy arrays as lists and
    :class:`HistoryBufferRecord` as its dict; tensors, builtins and containers kept (mapping
    and sequence types preserved)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, HistoryBufferRecord):
        return value.as_dict()
    if isinstance(value, dict):
        return type(value)((key, to_plain(item)) for key, item in value.items())
    if isinstance(value, (list, tuple)):
        return type(value)(to_plain(item) for item in value)
    return value

