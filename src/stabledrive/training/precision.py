"""Mixed precision of the camera training stages (``train.amp`` = none | bf16 | fp16).

The perception stage and the camera planner stages run their forward pass under
``torch.autocast`` and everything after it -- Hungarian matching, losses, the carried state --
in float32 (`in_float32` casts a forward's outputs back). bf16 works on CUDA and on CPUs;
fp16 needs CUDA and a ``GradScaler`` (its 5-bit exponent underflows small gradients), so it is
refused on a CPU before anything is built or written.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Iterator, TypeVar

import torch
from torch import Tensor

from stabledrive.config import Precision

__all__ = ["autocast", "check_precision", "grad_scaler", "in_float32"]

C = TypeVar("C")


def check_precision(amp: Precision, device: torch.device) -> None:
    """Refuse a precision the device cannot train in (fp16 off CUDA) with one clear error."""
    if amp == Precision.FP16 and device.type != "cuda":
        raise ValueError("train.amp=fp16 needs CUDA (float16 autocast with a gradient scaler); "
                         "on a CPU use train.amp=bf16 or none")


@contextlib.contextmanager
def autocast(amp: Precision, device: torch.device) -> Iterator[None]:
    """The forward pass's precision (``train.amp``; nothing changes for none)."""
    if amp == Precision.NONE:
        yield
        return
    check_precision(amp, device)
    dtype = torch.bfloat16 if amp == Precision.BF16 else torch.float16
    with torch.autocast(device.type, dtype=dtype):
        yield


def grad_scaler(amp: Precision, device: torch.device) -> torch.amp.GradScaler | None:
    """The loss scaler fp16 needs (None for none and bf16, whose range is float32's)."""
    check_precision(amp, device)
    return torch.amp.GradScaler(device.type) if amp == Precision.FP16 else None


def in_float32(container: C) -> C:
    """A frozen dataclass with its floating tensors in float32 (other fields as they are)."""
    changes = {}
    for field in dataclasses.fields(container):  # type: ignore[arg-type]
        value = getattr(container, field.name)
        if isinstance(value, Tensor) and value.is_floating_point():
            changes[field.name] = value.float()
    return dataclasses.replace(container, **changes)  # type: ignore[type-var]
