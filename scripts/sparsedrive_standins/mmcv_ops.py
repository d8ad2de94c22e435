"""Import stand-in for ``mmcv.ops`` and its submodules (own code).

mmcv 1.7.2 is installed without its compiled ops (``MMCV_WITH_OPS=0``), but ``mmdet.models``
imports many names from ``mmcv.ops`` and ``mmcv.ops.<submodule>`` at module load (RoI align, NMS,
deformable convolutions, ...). None of them is used by SparseDrive's ResNet/FPN/heads. ``install``
makes every ``mmcv.ops*`` module a stand-in whose every attribute is a placeholder class that can
be named or subclassed but refuses to be built or called.
"""

import importlib.abc
import importlib.machinery
import sys
import types
from typing import Any, Optional, Sequence


def placeholder(name: str) -> type:
    """A class named ``name`` that raises when instantiated."""

    def refuse(self: Any, *args: Any, **kwargs: Any) -> None:
        raise NotImplementedError(f"mmcv.ops.{name} needs the compiled mmcv ops (stand-in)")

    return type(name, (), {"__init__": refuse, "__call__": refuse})


class PlaceholderModule(types.ModuleType):
    """A module whose every public attribute is a ``placeholder`` class."""

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        return placeholder(name)


class PlaceholderFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``mmcv.ops`` and every ``mmcv.ops.*`` name to a ``PlaceholderModule``."""

    def find_spec(
        self, fullname: str, path: Optional[Sequence[str]], target: Any = None
    ) -> Optional[importlib.machinery.ModuleSpec]:
        if fullname == "mmcv.ops" or fullname.startswith("mmcv.ops."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        module = PlaceholderModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        return None


def install() -> None:
    """Put the finder first on ``sys.meta_path`` (before ``mmcv.ops`` is imported)."""
    sys.meta_path.insert(0, PlaceholderFinder())
