"""Read plain pickles that hold only containers, numpy arrays and torch tensors, never code.

The result and info files of SparseDrive/MomAD are written with ``mmcv.dump`` (``pickle``,
protocol 2). Unpickling calls whatever callable the file names, so :func:`load_restricted`
resolves only the globals that rebuild data (:data:`ALLOWED_GLOBALS`), whatever the protocol
(0-5) and under the Python 2 module names protocols 0-2 write (``__builtin__``, ``copy_reg``):

* numpy arrays, dtypes and scalars (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``,
  ``_frombuffer``); ``bytes`` (``_codecs.encode`` with latin-1, or ``bytes()`` for an empty
  one: how protocols 0-2 store them, e.g. the data of an empty array) and the other data
  builtins (``bytearray``, ``set``, ``frozenset``, ``complex``, ``slice``, ``range``), each
  behind a stand-in that accepts only the arguments pickle itself writes;
* ``collections.OrderedDict`` and ``collections.defaultdict`` (its factory a data type);
* torch tensors: ``torch._utils._rebuild_tensor_v2`` and ``torch.storage._load_from_bytes``,
  replaced by stand-ins that rebuild the tensor from its storage and read the storage bytes
  with ``torch.load(weights_only=True)``. A whole ``torch.save`` file (zip, or the legacy
  pickle sequence) is read by ``torch.load(weights_only=True)`` with the same allowlist.

Any other global is refused before anything is called, with its dotted name in the message.
"""

from __future__ import annotations

import collections
import contextlib
import io
import pickle
import re
import warnings
from pathlib import Path
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

if TYPE_CHECKING:  # imported on first use: reading a pickle of arrays needs no torch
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
    import torch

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
    import torch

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


def _bytes(*args: object) -> bytes:
    """``bytes`` as protocols 0-2 call it: ``bytes()`` for b"" (never ``bytes(size)``)."""
    if args == ():
        return b""
    if len(args) == 1 and isinstance(args[0], (bytes, list)):
        return bytes(args[0])
    raise UnsafePickleError(f"bytes is allowed only as bytes() or bytes(list) (got "
                            f"{[type(a).__name__ for a in args]})")


def _bytearray(*args: object) -> bytearray:
    """``bytearray`` as pickle writes it: from bytes, a latin-1 str, or nothing."""
    if args == ():
        return bytearray()
    if len(args) == 1 and isinstance(args[0], (bytes, list)):
        return bytearray(args[0])
    if len(args) == 2 and isinstance(args[0], str):
        return bytearray(_latin1_encode(args[0], str(args[1])))
    raise UnsafePickleError(f"bytearray is allowed only from bytes or a latin-1 str (got "
                            f"{[type(a).__name__ for a in args]})")


def _from_items(kind: type) -> Callable[..., Any]:
    """``set`` / ``frozenset`` as protocols 0-3 write them: from one list of items."""
    def build(items: object = ()) -> Any:
        if not isinstance(items, (list, tuple)):
            raise UnsafePickleError(f"{kind.__name__} is allowed only from a list (got "
                                    f"{type(items).__name__})")
        return kind(items)
    return build


def _numbers(kind: type) -> Callable[..., Any]:
    """``complex`` / ``slice`` / ``range``: from plain numbers (or None) only."""
    def build(*args: object) -> Any:
        if len(args) > 3 or not all(a is None or isinstance(a, (int, float)) for a in args):
            raise UnsafePickleError(f"{kind.__name__} is allowed only from numbers (got "
                                    f"{[type(a).__name__ for a in args]})")
        return kind(*args)
    return build


#: The factories a ``defaultdict`` may carry: data types, called with no argument.
DEFAULTDICT_FACTORIES = (None, list, dict, set, tuple, int, float, str, collections.OrderedDict)


def _defaultdict(factory: object = None, *args: object) -> collections.defaultdict[Any, Any]:
    """``collections.defaultdict`` whose factory is a data type (not any callable)."""
    if not any(factory is allowed for allowed in DEFAULTDICT_FACTORIES) or args:
        raise UnsafePickleError(f"defaultdict is allowed only with a data-type factory "
                                f"(got {factory!r})")
    return collections.defaultdict(factory)  # type: ignore[call-overload]


def _builtin_globals() -> dict[tuple[str, str], Callable[..., Any]]:
    """The data builtins, under ``builtins`` and the ``__builtin__`` of protocols 0-2."""
    table: dict[str, Callable[..., Any]] = {
        "bytes": _bytes, "bytearray": _bytearray, "set": _from_items(set),
        "frozenset": _from_items(frozenset), "complex": _numbers(complex),
        "slice": _numbers(slice), "range": _numbers(range), "xrange": _numbers(range),
        # defaultdict(list)'s factory is pickled as the type itself: resolve the type only.
        "list": list, "dict": dict, "tuple": tuple, "int": int, "float": float, "str": str,
    }
    return {(module, name): function for module in ("builtins", "__builtin__")
            for name, function in table.items()}


ALLOWED_GLOBALS: dict[tuple[str, str], Callable[..., Any]] = {
    **_numpy_globals(),
    **_builtin_globals(),
    ("_codecs", "encode"): _latin1_encode,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("collections", "defaultdict"): _defaultdict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
}
#: The allowlist handed to ``torch.load(weights_only=True)`` for whole torch.save files: torch
#: rebuilds its own tensors, and needs the numpy dtype classes to restore a dtype's state.
_TORCH_SAFE_GLOBALS: list[Any] = [
    *((function, f"{module}.{name}") for (module, name), function in ALLOWED_GLOBALS.items()
      if not module.startswith("torch")),
    *{type(np.dtype(code)) for code in "?bhilqpBHILQPefdgFDGSUMm"}]
_ZIP_MAGIC = b"PK\x03\x04"
#: The first pickle of a legacy (non-zip) ``torch.save`` file (``torch.serialization``'s).
TORCH_LEGACY_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C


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


def _torch_load(path: Path) -> Any:
    """A whole ``torch.save`` file (zip or legacy) through ``torch.load(weights_only=True)``."""
    import torch

    try:
        with warnings.catch_warnings(), torch.serialization.safe_globals(_TORCH_SAFE_GLOBALS):
            warnings.simplefilter("ignore")
            return torch.load(path, weights_only=True, map_location="cpu")
    except UnsafePickleError:
        raise
    except pickle.UnpicklingError as error:
        named = re.search(r"GLOBAL ([\w.]+)", str(error))
        reason = re.search(r"WeightsUnpickler error:\s*(.+)", str(error))
        what = (f"global {named.group(1)}" if named else
                f"its content ({reason.group(1).strip()})" if reason else "its content")
        raise UnsafePickleError(f"refusing {what} in a torch.save file (read with torch.load("
                                f"weights_only=True), which takes torch.save's default pickle "
                                f"protocol 2; nothing was run)") from None


def load_restricted(path: str | Path) -> Any:
    """Unpickle ``path`` with only the :data:`ALLOWED_GLOBALS`; one clear error otherwise.

    A plain pickle of any protocol is read here; a ``torch.save`` file (a zip, or the legacy
    format whose first pickle is torch's magic number) by ``torch.load(weights_only=True)``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with _unreadable_named(str(path)):
        with open(path, "rb") as f:
            if f.read(4) == _ZIP_MAGIC:
                return _torch_load(path)
            f.seek(0)
            value = _RestrictedUnpickler(f).load()
        if type(value) is int and value == TORCH_LEGACY_MAGIC_NUMBER:
            return _torch_load(path)
        return value


def loads_restricted(data: bytes, name: str) -> Any:
    """Unpickle the plain pickle ``data`` (e.g. a gzip file's content) with only the
    :data:`ALLOWED_GLOBALS`; errors name ``name`` (the file it came from)."""
    with _unreadable_named(name):
        return _RestrictedUnpickler(io.BytesIO(data)).load()


@contextlib.contextmanager
def _unreadable_named(name: str) -> Iterator[None]:
    """Any error of unpickling inside the block becomes one `UnsafePickleError` naming ``name``."""
    try:
        yield
    except UnsafePickleError as error:
        raise UnsafePickleError(f"{name}: {error}") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, RuntimeError) as error:
        raise UnsafePickleError(f"{name}: not a readable pickle of arrays and tensors "
                                f"({type(error).__name__}: {error})") from None
