"""The code a stage runs, as part of its cache key.

A stage names the first-party modules it runs (its `code` roots); the modules they import from the project's
own packages are followed transitively. Each module's source is hashed without its docstrings and comments
(the hash of its abstract syntax tree), so that rewording a comment leaves every work folder fresh while a
changed line of code makes the stages that run it, and the stages downstream of them, stale.

The runner's own machinery (this module, the runner, the CLI, the executor, hashing and atomic writes) is
not part of any key: it decides when a stage runs, not what it computes.
"""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path

FIRST_PARTY = ("adjustment", "matching", "orthophoto", "pipeline")
# modules that schedule stages but do not shape their outputs
# (pipeline.stages is the registry that imports every stage: following it would give every stage all the code)
NOT_IN_KEY = frozenset({"pipeline", "pipeline.codehash", "pipeline.runner", "pipeline.cli", "pipeline.__main__",
                        "pipeline.executor", "pipeline.hashing", "pipeline.atomic", "pipeline.stages"})

CODE_ROOT = Path(__file__).resolve().parent.parent


def _module_file(root: Path, module: str) -> Path | None:
    base = root.joinpath(*module.split("."))
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    return None


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None),
                                                                      ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def source_digest(path: Path) -> tuple[str, ast.AST]:
    """SHA-256 of a module's code without docstrings and comments, and its tree."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    dumped = ast.dump(_strip_docstrings(tree), annotate_fields=False, include_attributes=False)
    return hashlib.sha256(dumped.encode()).hexdigest(), tree


def _imports(module: str, is_package: bool, tree: ast.AST) -> set[str]:
    """First-party modules a module imports (anywhere in its body, lazy imports included)."""
    out: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1])
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in out if m.split(".")[0] in FIRST_PARTY}


class CodeHasher:
    """Digests of the first-party modules reachable from a stage's roots, computed once per module."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else CODE_ROOT
        self._digest: dict[str, str | None] = {}
        self._deps: dict[str, set[str]] = {}

    def _visit(self, module: str) -> None:
        if module in self._digest:
            return
        path = _module_file(self.root, module)
        if path is None:  # `from pkg import name` where name is not a module
            self._digest[module] = None
            self._deps[module] = set()
            return
        digest, tree = source_digest(path)
        self._digest[module] = digest
        self._deps[module] = _imports(module, path.name == "__init__.py", tree)

    def closure(self, roots: tuple[str, ...]) -> dict[str, str]:
        """{source path relative to the code root: digest} of every module the roots run."""
        seen: set[str] = set()
        todo = list(roots)
        while todo:
            m = todo.pop()
            if m in seen:
                continue
            seen.add(m)
            if m in NOT_IN_KEY:
                continue
            self._visit(m)
            todo.extend(self._deps[m] - seen)
            parent = m.rpartition(".")[0]  # importing a.b runs a/__init__.py
            if parent and parent not in seen:
                todo.append(parent)
        out = {}
        for m in sorted(seen):
            if m in NOT_IN_KEY or self._digest.get(m) is None:
                continue
            path = _module_file(self.root, m)
            out[path.relative_to(self.root).as_posix()] = self._digest[m]
        return out
