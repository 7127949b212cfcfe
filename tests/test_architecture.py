"""The house rules that can be read off the source: privacy across packages, module size.

Both checks parse every ``.py`` file under ``kdbirl/``, ``baselines/`` and ``scripts/``
with :mod:`ast` (nothing is imported), so they are fast and see code that is never run.

- A name that starts with ``_`` (a module or an attribute, dunders excepted) is private
  to the package that defines it. A module may import a private name only from its own
  package: ``kdbirl/envs/gridworld.py`` may use ``kdbirl.envs._x`` but not
  ``kdbirl._x``, ``baselines._x`` or ``torch._C``.
- A module over ``MAX_LINES`` lines must say why in its module docstring, in a sentence
  starting with ``Size:``.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKED_DIRS = ("kdbirl", "baselines", "scripts")
MAX_LINES = 500

# Modules other helpers are restructuring at the time of writing; the integrator removes
# each entry once its restructuring has landed.
SIZE_ALLOW: set[str] = set()


@dataclass(frozen=True)
class PrivateUse:
    """One use of a private name from outside the package that owns it."""

    file: str
    line: int
    name: str
    owner: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.name} is private to {self.owner or '<top level>'}"


def _is_private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def module_name(path: Path, root: Path) -> tuple[str, bool]:
    """Dotted module name of ``path`` under ``root`` and whether it is a package ``__init__``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    is_init = parts[-1] == "__init__"
    if is_init:
        parts = parts[:-1]
    return ".".join(parts), is_init


def own_package(module: str, is_init: bool) -> str:
    """The package a module belongs to (a package's ``__init__`` belongs to itself)."""
    return module if is_init else module.rpartition(".")[0]


def is_module_file(dotted: str) -> bool:
    """Whether ``dotted`` names a plain module (a ``.py`` file, not a package) of this repository."""
    path = ROOT.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() and not (path / "__init__.py").is_file()


def private_owner(dotted: str, is_module: Callable[[str], bool] = is_module_file) -> str | None:
    """The package that owns the first private component of ``dotted``, or None if public.

    A private module or package belongs to the package holding it; a private attribute
    of a plain module belongs to that module's package, of a package to the package.
    ``kdbirl._validate.check_int`` -> ``kdbirl``; ``kdbirl.planning._helper`` -> ``kdbirl``;
    ``kdbirl.likelihood._fast`` -> ``kdbirl.likelihood`` (a package); ``torch._C`` -> ``torch``;
    ``kdbirl.io.atomic_write_text`` -> None.
    """
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if _is_private(part):
            holder = ".".join(parts[:i])
            return holder.rpartition(".")[0] if holder and is_module(holder) else holder
    return None


def _resolve_relative(node: ast.ImportFrom, package: str) -> str:
    if not node.level:
        return node.module or ""
    base = package.split(".") if package else []
    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
    return ".".join(base + ([node.module] if node.module else []))


def private_uses(
    source: str, file: str, module: str, is_init: bool, is_module: Callable[[str], bool] = is_module_file
) -> list[PrivateUse]:
    """Every private name ``source`` imports (or reaches through an imported module) from a
    package other than its own.

    Args:
        source: the module's text.
        file: path shown in messages.
        module: its dotted name (``kdbirl.envs.gridworld``).
        is_init: whether it is a package's ``__init__.py``.
        is_module: whether a dotted name is a plain module (default: look in this repository).
    """
    package = own_package(module, is_init)
    tree = ast.parse(source, filename=file)
    found: list[PrivateUse] = []
    module_aliases: dict[str, str] = {}  # local name -> dotted module it is bound to

    def check(dotted: str, line: int) -> None:
        owner = private_owner(dotted, is_module)
        if owner is not None and owner != package:
            found.append(PrivateUse(file, line, dotted, owner))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                check(alias.name, node.lineno)
                if alias.asname:
                    module_aliases[alias.asname] = alias.name
                else:
                    top = alias.name.split(".")[0]
                    module_aliases[top] = top
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_relative(node, package)
            for alias in node.names:
                if alias.name == "*":
                    check(base, node.lineno)
                    continue
                dotted = f"{base}.{alias.name}" if base else alias.name
                check(dotted, node.lineno)
                module_aliases[alias.asname or alias.name] = dotted

    # ``import kdbirl.likelihood as L; L._helper(...)`` reaches a private name too.
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            bound = module_aliases.get(node.value.id)
            if bound is not None and _is_private(node.attr):
                check(f"{bound}.{node.attr}", node.lineno)
    return found


def has_size_reason(source: str) -> bool:
    """Whether the module docstring holds a sentence starting with ``Size:``."""
    doc = ast.get_docstring(ast.parse(source)) or ""
    return any(line.lstrip().startswith("Size:") or " Size:" in line for line in doc.splitlines())


def checked_files() -> list[Path]:
    return sorted(p for d in CHECKED_DIRS for p in (ROOT / d).rglob("*.py"))


def test_checked_tree_is_not_empty():
    files = checked_files()
    assert len(files) > 20
    assert ROOT / "kdbirl" / "validate.py" in files


def test_no_private_import_across_packages():
    problems: list[PrivateUse] = []
    for path in checked_files():
        module, is_init = module_name(path, ROOT)
        problems += private_uses(path.read_text(), str(path.relative_to(ROOT)), module, is_init)
    assert not problems, "private names used outside their package:\n" + "\n".join(map(str, problems))


def test_long_modules_say_why():
    offenders = []
    for path in checked_files():
        rel = path.relative_to(ROOT).as_posix()
        source = path.read_text()
        lines = source.count("\n") + 1
        if lines > MAX_LINES and rel not in SIZE_ALLOW and not has_size_reason(source):
            offenders.append(f"{rel}: {lines} lines and no 'Size:' reason in its docstring")
    assert not offenders, "\n".join(offenders)


def test_size_allow_list_names_existing_files():
    for rel in SIZE_ALLOW:
        assert (ROOT / rel).is_file(), f"stale allow-list entry {rel}"


# The checker itself, on small sources: it must catch what it is meant to catch.


@pytest.mark.parametrize(
    ("source", "module", "is_init", "expected"),
    [
        ("from kdbirl._validate import check_int\n", "baselines.avril.model", False, ["kdbirl._validate.check_int"]),
        ("from kdbirl._validate import check_int\n", "kdbirl.envs.gridworld", False, ["kdbirl._validate.check_int"]),
        ("from kdbirl._validate import check_int\n", "kdbirl.demos", False, []),
        ("from kdbirl.planning import _helper\n", "scripts.bench", False, ["kdbirl.planning._helper"]),
        ("from kdbirl.planning import _helper\n", "kdbirl.metrics", False, []),
        ("import torch._C\n", "kdbirl.inference", False, ["torch._C"]),
        ("from ._fast import FastPath\n", "kdbirl.likelihood.ckde", False, []),
        ("from ._fast import FastPath\n", "kdbirl.likelihood", True, []),
        ("from .._validate import check_int\n", "kdbirl.likelihood.ckde", False, ["kdbirl._validate.check_int"]),
        ("import kdbirl.likelihood as L\nL._merge(1)\n", "baselines.birl.method", False, ["kdbirl.likelihood._merge"]),
        ("from kdbirl import likelihood\nlikelihood._merge(1)\n", "scripts.x", False, ["kdbirl.likelihood._merge"]),
        ("from __future__ import annotations\nx = obj.__dict__\n", "baselines.x", False, []),
        ("self._cache = 1\nimport numpy as np\nnp.linalg.norm\n", "kdbirl.x", False, []),
    ],
)
def test_private_use_checker(source, module, is_init, expected):
    plain_modules = {"kdbirl.planning", "kdbirl.likelihood.ckde", "kdbirl.metrics", "scripts.bench"}
    uses = private_uses(source, "<test>", module, is_init, is_module=plain_modules.__contains__)
    assert [u.name for u in uses] == expected


def test_size_reason_is_read_from_the_docstring_only():
    assert has_size_reason('"""A module.\n\nSize: one algorithm that reads best whole."""\nx = 1\n')
    assert not has_size_reason('"""A module."""\n# Size: not in the docstring\n')
    assert not has_size_reason("x = 1\n")
