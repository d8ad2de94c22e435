"""No private name crosses a module boundary in ``src/stabledrive``.

A ``_name`` (one leading underscore, not a dunder) is the module's own: another module may
neither import it (``from stabledrive.x import _name``, relative imports too) nor reach it as
an attribute of an imported stabledrive module (``x._name`` after ``import stabledrive.x as x``
or ``from stabledrive import x``). The modules are parsed with `ast`, never imported.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "stabledrive"

#: Cross-module private names allowed, as "importing file: module._name": none. An entry
#: would have to name its owner and the issue that removes it; the test fails on a new use and
#: on an entry whose use is gone.
ALLOWED: set[str] = set()


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@functools.lru_cache(maxsize=None)
def _is_module(name: str) -> bool:
    """Whether dotted ``name`` (``stabledrive.x.y``) is a module or package of the source."""
    relative = Path(*name.split("."))
    return ((PACKAGE.parent / relative).with_suffix(".py").is_file()
            or (PACKAGE.parent / relative / "__init__.py").is_file())


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module of a (possibly relative) ``from ... import``."""
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _dotted(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        parent = _dotted(node.value)
        return None if parent is None else f"{parent}.{node.attr}"
    return None


def private_uses(path: Path) -> list[str]:
    """The cross-module private names ``path`` uses, as "file: module._name" (sorted)."""
    module = _module_name(path)
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    aliases: dict[str, str] = {}  # local name -> the stabledrive module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] != "stabledrive":
                    continue
                if alias.asname:
                    aliases[alias.asname] = alias.name
                else:
                    aliases["stabledrive"] = "stabledrive"
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node, module, path.name == "__init__.py")
            if source.split(".")[0] != "stabledrive":
                continue
            for alias in node.names:
                if _is_module(f"{source}.{alias.name}"):
                    aliases[alias.asname or alias.name] = f"{source}.{alias.name}"
                elif _is_private(alias.name) and source != module:
                    found.add(f"{source}.{alias.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            dotted = _dotted(node.value)
            if dotted is None:
                continue
            head, _, rest = dotted.partition(".")
            if head not in aliases:
                continue
            target = aliases[head] + (f".{rest}" if rest else "")
            if _is_module(target) and target != module:
                found.add(f"{target}.{node.attr}")
    where = path.relative_to(PACKAGE.parent).as_posix()
    return sorted(f"{where}: {name}" for name in found)


def test_no_private_name_crosses_a_module_boundary() -> None:
    uses = {use for path in sorted(PACKAGE.rglob("*.py")) for use in private_uses(path)}
    assert sorted(uses - ALLOWED) == [], "import the public name, or make it public"
    assert sorted(ALLOWED - uses) == [], "a removed use: drop it from ALLOWED"


@pytest.mark.parametrize("source, expected", [
    ("from stabledrive.training.engine import _check_finite\n",
     ["stabledrive/probe.py: stabledrive.training.engine._check_finite"]),
    ("from .training.engine import _check_finite as check\n",
     ["stabledrive/probe.py: stabledrive.training.engine._check_finite"]),
    ("import stabledrive.training.engine as engine\nengine._check_finite\n",
     ["stabledrive/probe.py: stabledrive.training.engine._check_finite"]),
    ("from stabledrive.training import engine\nengine._check_finite(1)\n",
     ["stabledrive/probe.py: stabledrive.training.engine._check_finite"]),
    ("import stabledrive.training.engine\nstabledrive.training.engine._flatten\n",
     ["stabledrive/probe.py: stabledrive.training.engine._flatten"]),
    ("from stabledrive import __version__\nfrom stabledrive.training.engine import save_run\n"
     "x = object()\nx._private\n", []),
])
def test_the_check_sees_every_form(source: str, expected: list[str]) -> None:
    probe = PACKAGE / "probe.py"
    assert not probe.exists()
    try:
        probe.write_text(source)
        assert private_uses(probe) == expected
    finally:
        probe.unlink()


def imported_modules(path: Path) -> set[str]:
    """The stabledrive modules ``path`` imports anywhere (function-local imports too)."""
    module = _module_name(path)
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names
                         if alias.name.split(".")[0] == "stabledrive")
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node, module, path.name == "__init__.py")
            if source.split(".")[0] == "stabledrive":
                found.update(f"{source}.{alias.name}" if _is_module(f"{source}.{alias.name}")
                             else source for alias in node.names)
    return found - {module}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One import cycle (a closed path of module names) per strongly connected loop found."""
    found, done = [], set()

    def visit(name: str, path: list[str]) -> None:
        if name in path:
            found.append(path[path.index(name):] + [name])
            return
        if name in done:
            return
        for target in sorted(graph.get(name, ())):
            visit(target, path + [name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    return found


def test_training_has_no_import_cycle() -> None:
    """``run`` dispatches to the stage modules, which use the engine; nothing imports back up
    (the old cycle loop -> camera_loop -> perception.loop -> loop went through a function-local
    import, so those count)."""
    training = PACKAGE / "training"
    graph = {_module_name(path): {target for target in imported_modules(path)
                                  if target.startswith("stabledrive.training.")}
             for path in training.rglob("*.py")}
    assert cycles(graph) == []
    assert "stabledrive.training.camera_loop" not in graph["stabledrive.training.loop"]


def test_the_cycle_check_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c", "a"]]
