"""The NAVSIM agent path stays Python 3.9 code (NAVSIM's official environment: Python 3.9,
torch 2.0.1), while the rest of stabledrive may use 3.10+.

The path: every stabledrive module that importing ``stabledrive.navsim.agent`` (and its alias
``stabledrive.integrations.navsim``) runs, plus ``stabledrive.models.loading``, which the
agent imports to load a checkpoint; the training path adds ``stabledrive.navsim.camera_agent``
(the camera training agent) and the training modules it imports, and
``stabledrive.navsim.train`` (the stream trainer, run in NAVSIM's environment). Module-level
imports are followed; imports inside functions are not (they run only when their function does,
e.g. the training scaffold for T1-on).

Three checks: the sources parse with the 3.9 grammar; an AST scan finds no 3.10-only construct
that the 3.9 grammar accepts but 3.9 fails on at run time (``X | Y`` between types outside
annotations or in annotations evaluated at run time, ``zip(strict=)``, ``dataclass(slots=,
kw_only=)``, ``itertools.pairwise``, ...); and a real Python 3.9 byte-compiles every file when
one is installed (``python3.9`` on PATH, ``$STABLEDRIVE_PYTHON39``, or a pyenv 3.9).
"""

from __future__ import annotations

import ast
import glob
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"
ENTRY_POINTS = ("stabledrive.navsim.agent", "stabledrive.integrations.navsim",
                "stabledrive.models.loading")
#: The NAVSIM camera training agent runs there too, with the training modules it imports, and so
#: does the stream trainer (`python -m stabledrive.navsim.train` in NAVSIM's environment).
TRAINING_ENTRY_POINTS = ENTRY_POINTS + ("stabledrive.navsim.camera_agent",
                                        "stabledrive.navsim.train")
PATHS = {"inference": ENTRY_POINTS, "training": TRAINING_ENTRY_POINTS}
PY39 = (3, 9)

#: Calls with keywords that 3.10 added: (function name, keyword).
NEW_KEYWORDS = {("zip", "strict"), ("dataclass", "slots"), ("dataclass", "kw_only"),
                ("field", "kw_only"), ("bisect", "key"), ("bisect_left", "key"),
                ("bisect_right", "key"), ("insort", "key"), ("insort_left", "key"),
                ("insort_right", "key")}
#: Attributes that 3.10+ added to the standard library: (module or type name, attribute).
NEW_ATTRIBUTES = {("itertools", "pairwise"), ("types", "UnionType"), ("types", "NoneType"),
                  ("types", "EllipsisType"), ("typing", "TypeAlias"), ("typing", "ParamSpec"),
                  ("typing", "Concatenate"), ("typing", "TypeGuard"), ("typing", "Self"),
                  ("typing", "LiteralString"), ("typing", "Never"), ("sys", "orig_argv"),
                  ("int", "bit_count"), ("dataclasses", "KW_ONLY")}
NEW_BUILTINS = {"aiter", "anext", "ExceptionGroup", "BaseExceptionGroup"}
TYPE_NAMES = {"int", "float", "str", "bytes", "bool", "complex", "list", "dict", "tuple",
              "set", "frozenset", "type", "object"}


def module_file(name: str) -> Path | None:
    path = SRC.joinpath(*name.split("."))
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    return path.with_suffix(".py") if path.with_suffix(".py").is_file() else None


def _module_level_imports(tree: ast.Module, name: str, is_package: bool) -> set[str]:
    package = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                found.add(base)
                found.update(f"{base}.{alias.name}" for alias in node.names)
            elif isinstance(node, (ast.If, ast.Try)):
                if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                    continue  # never runs
                for block in ("body", "orelse", "finalbody"):
                    visit(getattr(node, block, []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)

    visit(tree.body)
    return {m for m in found if m == "stabledrive" or m.startswith("stabledrive.")}


def agent_path(entry_points: tuple[str, ...] = ENTRY_POINTS) -> dict[str, Path]:
    """Module name -> file of everything the agent path of ``entry_points`` runs."""
    seen: dict[str, Path] = {}
    todo = list(entry_points)
    while todo:
        name = todo.pop()
        path = module_file(name)
        if path is None or name in seen:
            continue  # a name imported from a module rather than a module
        seen[name] = path
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # parent packages
        tree = ast.parse(path.read_text(), str(path))
        todo += sorted(_module_level_imports(tree, name, path.name == "__init__.py"))
    return seen


def _is_type_operand(node: ast.expr) -> bool:
    """Whether an operand of ``|`` denotes a type (so ``a | b`` is a 3.10 union)."""
    if isinstance(node, ast.Constant):
        return node.value is None
    if isinstance(node, ast.Subscript):
        return _is_type_operand(node.value)
    if isinstance(node, ast.Name):  # builtin types and CamelCase classes, not CONSTANTS
        return node.id in TYPE_NAMES or (node.id[:1].isupper() and not node.id.isupper())
    if isinstance(node, ast.Attribute):
        return node.attr[:1].isupper() and not node.attr.isupper()
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr):
        return _is_type_operand(node.left) or _is_type_operand(node.right)
    return False


def _unions(node: ast.AST | None) -> list[ast.BinOp]:
    if node is None:
        return []
    return [n for n in ast.walk(node) if isinstance(n, ast.BinOp) and isinstance(n.op, ast.BitOr)
            and (_is_type_operand(n.left) or _is_type_operand(n.right))]


def _annotations(tree: ast.AST) -> list[ast.expr]:
    out: list[ast.expr] = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            arguments = node.args
            every = arguments.posonlyargs + arguments.args + arguments.kwonlyargs + [
                a for a in (arguments.vararg, arguments.kwarg) if a is not None]
            out += [a.annotation for a in every if a.annotation is not None]
            out += [node.returns] if node.returns is not None else []
        elif isinstance(node, ast.AnnAssign):
            out.append(node.annotation)
    return out


def _call_name(node: ast.Call) -> str:
    function = node.func
    return function.attr if isinstance(function, ast.Attribute) else getattr(function, "id", "")


def py310_constructs(source: str, filename: str = "<source>") -> list[str]:
    """``file:line: what`` for every construct of ``source`` that Python 3.9 cannot run."""
    try:
        tree = ast.parse(source, filename, feature_version=PY39)
    except SyntaxError as error:
        return [f"{filename}:{error.lineno}: not Python 3.9 syntax ({error.msg})"]
    problems: list[tuple[int, str]] = []
    postponed = any(isinstance(n, ast.ImportFrom) and n.module == "__future__"
                    and any(a.name == "annotations" for a in n.names) for n in tree.body)
    annotation_nodes = {id(n) for a in _annotations(tree) for n in ast.walk(a)}
    evaluates_hints = "get_type_hints" in source
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and id(node) not in annotation_nodes and _unions(node):
            if node in _unions(node):
                problems.append((node.lineno, "X | Y between types is evaluated at run time "
                                              "(3.10+); use typing.Union / Optional"))
        elif isinstance(node, ast.Call):
            for keyword in node.keywords:
                if (_call_name(node), keyword.arg) in NEW_KEYWORDS:
                    problems.append((node.lineno, f"{_call_name(node)}({keyword.arg}=) is 3.10+"))
            if isinstance(node.func, ast.Name) and node.func.id in NEW_BUILTINS:
                problems.append((node.lineno, f"{node.func.id}() is 3.10+"))
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and (node.value.id, node.attr) in NEW_ATTRIBUTES:
            problems.append((node.lineno, f"{node.value.id}.{node.attr} is 3.10+"))
        elif isinstance(node, ast.ImportFrom) and any(
                (node.module, a.name) in NEW_ATTRIBUTES for a in node.names):
            problems.append((node.lineno, f"from {node.module} import of a 3.10+ name"))
    class_fields = [item.annotation for node in ast.walk(tree) if isinstance(node, ast.ClassDef)
                    for item in node.body if isinstance(item, ast.AnnAssign)]
    for annotation in _annotations(tree):
        for union in _unions(annotation):
            if not postponed:
                problems.append((union.lineno, "X | Y annotation without `from __future__ "
                                               "import annotations` is evaluated on 3.9"))
    if evaluates_hints:  # typing.get_type_hints evaluates the postponed field annotations
        for annotation in class_fields:
            for union in _unions(annotation):
                problems.append((union.lineno, "X | Y field annotation in a module that "
                                               "evaluates type hints (get_type_hints) fails "
                                               "on 3.9"))
    return [f"{filename}:{line}: {what}" for line, what in sorted(set(problems))]


def test_the_agent_path_is_what_the_agent_imports():
    path = agent_path()
    for name in ("stabledrive.navsim.agent", "stabledrive.models.planner",
                 "stabledrive.models.protocol",
                 "stabledrive.checkpoint.io", "stabledrive.config", "stabledrive.data.maps"):
        assert name in path
    assert "stabledrive.training.loop" not in path  # training stays 3.10+
    training = agent_path(TRAINING_ENTRY_POINTS)
    assert "stabledrive.training.sparsedrive.loop" in training
    assert "stabledrive.training.engine" in training and "stabledrive.cli" not in training


@pytest.mark.parametrize("kind", sorted(PATHS))
def test_the_agent_path_has_no_python_310_only_code(kind):
    problems = [p for name, file in sorted(agent_path(PATHS[kind]).items())
                for p in py310_constructs(file.read_text(), str(file.relative_to(SRC)))]
    assert problems == [], "\n".join(problems)


@pytest.mark.parametrize(("snippet", "found"), [
    ("match x:\n    case 1:\n        pass\n", "not Python 3.9 syntax"),
    ("import os\nPathLike = str | os.PathLike[str]\n", "X | Y between types"),
    ("def f(x):\n    return isinstance(x, int | None)\n", "X | Y between types"),
    ("def f(x: int | None) -> None:\n    pass\n", "without `from __future__"),
    ("from __future__ import annotations\nfrom typing import get_type_hints\n"
     "class C:\n    x: int | None = None\n", "get_type_hints"),
    ("for a, b in zip([1], [2], strict=True):\n    pass\n", "zip(strict=)"),
    ("import itertools\nlist(itertools.pairwise([1, 2]))\n", "itertools.pairwise"),
    ("from dataclasses import dataclass\n@dataclass(slots=True)\nclass C:\n    x: int\n",
     "dataclass(slots=)"),
    ("from typing import TypeAlias\n", "3.10+ name"),
])
def test_the_scan_finds_each_python_310_construct(snippet, found):
    problems = py310_constructs(snippet)
    assert len(problems) == 1 and found in problems[0], problems


@pytest.mark.parametrize("snippet", [
    "from __future__ import annotations\ndef f(x: int | None) -> str | None:\n    return None\n",
    "import numpy as np\nmask = np.ones(3, bool)\nboth = mask | ~mask\nflags = 1 | 4\n",
    "x: 'int | None' = None\n",
])
def test_the_scan_accepts_python_39_code(snippet):
    assert py310_constructs(snippet) == []


def _python39() -> str | None:
    candidates = [os.environ.get("STABLEDRIVE_PYTHON39"), shutil.which("python3.9")]
    candidates += sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.9*/bin/python")))
    for candidate in filter(None, candidates):
        try:
            version = subprocess.run([candidate, "-c", "import sys; print(sys.version_info[:2])"],
                                     capture_output=True, text=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError):
            continue
        if version.strip() == "(3, 9)":
            return candidate
    return None


@pytest.mark.parametrize("kind", sorted(PATHS))
def test_a_real_python_39_byte_compiles_the_agent_path(tmp_path, kind):
    python = _python39()
    if python is None:
        pytest.skip("no Python 3.9 interpreter found (set STABLEDRIVE_PYTHON39)")
    files = [str(f) for f in agent_path(PATHS[kind]).values()]
    script = ("import py_compile, sys\n"
              "for i, f in enumerate(sys.argv[1:]):\n"
              f"    py_compile.compile(f, cfile={str(tmp_path)!r} + f'/{{i}}.pyc', doraise=True)\n")
    result = subprocess.run([python, "-c", script, *files], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr


def test_requires_python_admits_navsims_python():
    import tomllib

    requires = tomllib.loads((SRC.parent / "pyproject.toml").read_text())["project"][
        "requires-python"]
    assert requires.replace(" ", "") == ">=3.9", requires
    assert sys.version_info >= (3, 9)


def test_the_cli_on_python_39_is_one_line_pointing_to_the_agent(monkeypatch, capsys):
    from stabledrive.cli import main

    monkeypatch.setattr(sys, "version_info", (3, 9, 18, "final", 0))
    assert main(["data", "info", "--cache", "x"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Python >= 3.10" in err and "NAVSIM agent" in err
