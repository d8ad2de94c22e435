"""Read plain pickles that hold only containers, numpy arrays and torch tensors, never code.

The result and info files of SparseDrive/MomAD are written with ``mmcv.dump`` (``pickle``,
protocol 2). Unpickling calls whatever callable the file names, so :func:`load_restricted`
resolves only the handful of globals that rebuild data:

* numpy arrays, dtypes and scalars (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``,
  ``_frombuffer``) and ``_codecs.encode`` with latin-1 (how protocol 2 stores ``bytes``);
* torch tensors: ``torch._utils._rebuild_tensor_v2`` and ``torch.storage._load_from_bytes``,
  replaced by stand-ins here that rebuild the tensor from its storage and read the storage bytes
  with ``torch.load(weights_only=True)``;
* ``collections.OrderedDict`` (a tensor's empty backward-hook table).

Any other global is refused before anything is called, with its dotted name in the message.
"""

from __future__ import annotations

import collections
import io
import pickle
import re
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch


class UnsafePickleError(ValueError):
    """A pickle that names a global outside the allowlist, or that is not a readable pickle."""


def _latin1_encode(text: object, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as pickle protocol 2 uses it: bytes stored as latin-1 text."""
    if not isinstance(text, str) or encoding.replace("-", "").lower() != "latin1":
        raise UnsafePickleError(f"_codecs.encode is allowed only on str with latin-1 "
                                f"(got {type(text).__name__}, {encoding!r})")
    return text.encode("latin-1")


def _storage_from_bytes(data: object) -> torch.storage.TypedStorage:
    """A tensor storage from the ``torch.save`` bytes that ``TypedStorage.__reduce__`` embeds."""
    if not isinstance(data, bytes):
        raise UnsafePickleError(f"torch storage: expected bytes, got {type(data).__name__}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TypedStorage deprecation notes, not the user's
            storage = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as error:
        named = re.search(r"GLOBAL ([\w.]+)", str(error))
        what = f"global {named.group(1)}" if named else "its content"
        raise UnsafePickleError(f"refusing {what} inside a tensor storage (read with "
                                f"torch.load(weights_only=True); nothing was run)") from None
    if not isinstance(storage, torch.storage.TypedStorage):
        raise UnsafePickleError(f"torch storage bytes hold a {type(storage).__name__}, "
                                f"not a tensor storage")
    return storage


def _rebuild_tensor(storage: object, offset: int, size: tuple[int, ...],
                    stride: tuple[int, ...], requires_grad: bool = False,
                    backward_hooks: object = None, metadata: object = None) -> torch.Tensor:
    """``torch._utils._rebuild_tensor_v2`` without hooks or autograd state (data only)."""
    if not isinstance(storage, torch.storage.TypedStorage):
        raise UnsafePickleError(f"torch tensor: expected a storage, got "
                                f"{type(storage).__name__}")
    if backward_hooks:
        raise UnsafePickleError("torch tensor: refusing a tensor with backward hooks")
    tensor = torch.empty((0,), dtype=storage.dtype)
    # set_ checks that offset/size/stride stay inside the storage.
    return tensor.set_(storage._untyped_storage, offset, tuple(size), tuple(stride))


def _callable(reduced: str | tuple[Any, ...]) -> Callable[..., Any]:
    assert isinstance(reduced, tuple) and callable(reduced[0])
    return reduced[0]


def _numpy_globals() -> dict[tuple[str, str], Callable[..., Any]]:
    """The numpy rebuild functions under the module names numpy 1.x and 2.x write."""
    # Taken from what numpy itself pickles, so the functions match the installed version.
    reconstruct = _callable(np.empty(0).__reduce__())
    scalar = _callable(np.float64(0).__reduce__())
    frombuffer = _callable(np.empty(0).__reduce_ex__(5))
    table: dict[tuple[str, str], Callable[..., Any]] = {}
    for core in ("numpy.core", "numpy._core"):
        table[(f"{core}.multiarray", "_reconstruct")] = reconstruct
        table[(f"{core}.multiarray", "scalar")] = scalar
        table[(f"{core}.numeric", "_frombuffer")] = frombuffer
    table[("numpy", "ndarray")] = np.ndarray
    table[("numpy", "dtype")] = np.dtype
    return table


ALLOWED_GLOBALS: dict[tuple[str, str], Callable[..., Any]] = {
    **_numpy_globals(),
    ("_codecs", "encode"): _latin1_encode,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refusing to load global {module}.{name}: only containers, numpy arrays/"
                f"scalars and torch tensors are read (nothing in the file was run)") from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refusing a persistent id (not a plain pickle; a torch.save "
                                "file?)")


def load_restricted(path: str | Path) -> Any:
    """Unpickle ``path`` with only the :data:`ALLOWED_GLOBALS`; one clear error otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as f:
        try:
            return _RestrictedUnpickler(f).load()
        except UnsafePickleError as error:
            raise UnsafePickleError(f"{path}: {error}") from None
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
                IndexError, RuntimeError) as error:
            raise UnsafePickleError(f"{path}: not a readable pickle of arrays and tensors "
                                    f"({type(error).__name__}: {error})") from None
