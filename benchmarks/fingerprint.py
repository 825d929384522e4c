"""The code a run's result depends on, as one hash (``summary.json``'s ``code``): a study or a
reproduction reruns a finished run only when that code changed, so that a changed line costs the runs
of the methods that import it, not the whole study, and a result is never silently kept from code
that is no longer there.

The hash covers the project's modules reachable by imports from the run machinery and the method's
own modules: every import statement, at module level or inside a function, relative ones resolved.
Each module enters by its syntax tree without docstrings, so that editing a comment, a docstring or
the layout reruns nothing. Third-party packages are not walked: their versions are in
``summary.json``'s ``versions`` (a Python of another minor version dumps its trees differently:
its runs count as other code). Written by hand rather than with ``modulefinder``: the one parse
gives both the imports and the tree to hash, and ``modulefinder`` walks the whole standard library
and every dependency too.
"""

from __future__ import annotations

import ast
import hashlib
from collections.abc import Iterable
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("fusion", "factors", "baselines", "benchmarks")  # the project's own top-level packages
RUN_MODULES = ("benchmarks.runner", "benchmarks.parallel")  # what every run executes besides its method


def module_file(name: str, root: Path = ROOT) -> Path | None:
    """The source file of the project module ``name`` (a package's ``__init__.py``), None if it is
    not one of the project's."""
    if name.split(".")[0] not in PACKAGES:
        return None
    base = root.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _module_name(path: Path, root: Path) -> str | None:
    try:
        parts = list(path.resolve().relative_to(root.resolve()).with_suffix("").parts)
    except ValueError:
        return None  # outside the project (a plug-in's file)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def _parsed(path: Path, root: Path) -> tuple[frozenset[str], str]:
    """A source file's project imports (dotted names, each candidate ``package.module`` of a
    ``from package import name`` too) and the digest of its tree without docstrings."""
    name = _module_name(path, root) or ""
    return _analysed(path.read_text(encoding="utf-8"), name if path.name == "__init__.py" else name.rpartition(".")[0])


@cache
def _analysed(text: str, package: str) -> tuple[frozenset[str], str]:
    tree = ast.parse(text)
    imports = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imports |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's package up
                base = package.split(".")[:len(package.split(".")) - node.level + 1] if package else []
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            imports.add(target)
            imports |= {f"{target}.{alias.name}" for alias in node.names}
    digest = hashlib.sha256(ast.dump(_strip_docstrings(tree)).encode()).hexdigest()
    return frozenset(i for i in imports if i.split(".")[0] in PACKAGES), digest


def sources(entries: Iterable[str | Path], root: Path = ROOT) -> dict[str, str]:
    """Every source file reachable from ``entries`` (module names, or files such as a plug-in's) by
    project imports, with its digest, keyed by its path relative to ``root`` (absolute outside it)."""
    def with_packages(name: str) -> list[Path | None]:  # a module and the packages it is in (run first)
        parts = name.split(".")
        return [module_file(".".join(parts[:i]), root) for i in range(1, len(parts) + 1)]

    todo = [p for e in entries for p in (with_packages(e) if isinstance(e, str) else [Path(e)])]
    found: dict[str, str] = {}
    while todo:
        path = todo.pop()
        if path is None:
            continue
        path = path.resolve()
        key = (path.relative_to(root.resolve()) if path.is_relative_to(root.resolve()) else path).as_posix()
        if key in found:
            continue
        imports, found[key] = _parsed(path, root.resolve())
        for name in imports:
            todo += with_packages(name)
    return found


def fingerprint(entries: Iterable[str | Path], root: Path = ROOT) -> str:
    """One hash of the code reachable from ``entries`` (``sources``), 16 hex digits."""
    text = "\n".join(f"{key} {digest}" for key, digest in sorted(sources(entries, root).items()))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
