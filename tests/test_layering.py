"""The layering rules of issue 17, checked on the source (ast, nothing is imported).

1. No module touches another module's private (``_name``, not dunder) names: no
   ``from X import _name``, no ``module._name``, and no ``obj._name`` where ``_name`` is defined by
   another project module and not by this one (``store._io`` in dag, ``driver._external`` in cli).
   A module's own privates and ``self._x`` / ``cls._x`` are fine; so are other libraries' privates
   (``fs._strip_protocol``), which no project module defines.
2. The three training stages do not import one another: what they share is in workers.submodel
   and workers.rays (issue 17 item 1).
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("orchestrator", "workers", "citymath", "bench")

# Offenders that other engineers are removing (issue 17 items 1 and 4). This list may only shrink:
# a new offender fails the test, and so does an entry that no longer occurs (delete it then).
KNOWN: set[str] = set()


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def _sources() -> dict[str, tuple[Path, ast.Module]]:
    """Module name -> (path, syntax tree) of every project file."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" not in path.parts:
                out[_module_name(path)] = (path, ast.parse(path.read_text(), str(path)))
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _defined(tree: ast.Module) -> set[str]:
    """Private names a module defines: functions, classes, methods, assigned names and attributes."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, (ast.Name, ast.Attribute)) and isinstance(node.ctx, ast.Store):
            out.add(node.id if isinstance(node, ast.Name) else node.attr)
    return {n for n in out if _private(n)}


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """The absolute module of a (possibly relative) ``from ... import``."""
    if not level:
        return target or ""
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _offenders_in(module: str, path: Path, tree: ast.Module, modules: set[str],
                  defined_elsewhere: set[str]) -> set[str]:
    own = _defined(tree)
    is_package = path.name == "__init__.py"
    aliases: dict[str, str] = {}  # local name -> project module it is bound to
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name in modules:
                    aliases[a.asname] = a.name
                elif not a.asname and a.name.split(".")[0] in {m.split(".")[0] for m in modules}:
                    aliases[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            src = _resolve(module, is_package, node.level, node.module)
            if src.split(".")[0] not in PACKAGES:
                continue
            for a in node.names:
                if _private(a.name) and src != module:
                    found.add(f"from {src} import {a.name}")
                if f"{src}.{a.name}" in modules:
                    aliases[a.asname or a.name] = f"{src}.{a.name}"
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not _private(node.attr):
            continue
        base = node.value
        if isinstance(base, ast.Name) and base.id in ("self", "cls"):
            continue
        target = _module_of(base, aliases, modules)
        if target is not None:
            if target != module:
                found.add(ast.unparse(node))
        elif node.attr in defined_elsewhere and node.attr not in own:
            found.add(ast.unparse(node))
    return found


def _module_of(expr: ast.expr, aliases: dict[str, str], modules: set[str]) -> str | None:
    """The project module an expression names (``ingest``, ``orchestrator.store``), else None."""
    if isinstance(expr, ast.Name):
        return aliases.get(expr.id)
    if isinstance(expr, ast.Attribute):
        head = _module_of(expr.value, aliases, modules)
        if head is not None and f"{head}.{expr.attr}" in modules:
            return f"{head}.{expr.attr}"
    return None


def offenders() -> set[str]:
    """``path: access`` for every cross-module private access in the project."""
    sources = _sources()
    modules = set(sources)
    defined = {m: _defined(tree) for m, (_, tree) in sources.items()}
    out = set()
    for module, (path, tree) in sources.items():
        elsewhere = set().union(*(d for m, d in defined.items() if m != module))
        rel = path.relative_to(ROOT).as_posix()
        out |= {f"{rel}: {text}" for text in _offenders_in(module, path, tree, modules, elsewhere)}
    return out


def test_no_module_touches_another_modules_privates():
    found = offenders()
    new, gone = sorted(found - KNOWN), sorted(KNOWN - found)
    assert not new and not gone, (
        "cross-module private access (make the name public or add a public seam):\n  "
        + "\n  ".join(new)
        + ("\nKNOWN entries that no longer occur (delete them from KNOWN):\n  " + "\n  ".join(gone)
           if gone else ""))


def test_the_checker_sees_each_kind_of_access(tmp_path):
    """The rules above on a small example, so that the real test cannot pass by seeing nothing."""
    src = ("from orchestrator.store import _rmtree\n"
           "from workers import ingest\n"
           "import orchestrator.cli as cli\n"
           "class Mine:\n"
           "    def __init__(self, other):\n"
           "        self._mine = 1\n"
           "        other._mine, self._io, other.__dict__\n"
           "def f(store, driver):\n"
           "    ingest._read(), cli._store(), store._io, driver._external, driver._unknown\n")
    tree = ast.parse(src)
    got = _offenders_in("orchestrator.example", tmp_path / "example.py", tree,
                        {"orchestrator.store", "orchestrator.cli", "workers.ingest", "workers"},
                        {"_io", "_external", "_mine"})
    assert got == {"from orchestrator.store import _rmtree", "ingest._read", "cli._store", "store._io",
                   "driver._external"}


def _imports(tree: ast.Module, module: str, is_package: bool) -> set[str]:
    """Every module a file imports, at any depth (``from workers import refine``: workers.refine)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            src = _resolve(module, is_package, node.level, node.module)
            out.add(src)
            out |= {f"{src}.{a.name}" for a in node.names}
    return out


def test_training_stages_do_not_import_one_another():
    stages = ("workers.train_block", "workers.lod_distill", "workers.refine")
    sources = _sources()
    crossing = {}
    for s in stages:
        path, tree = sources[s]
        hits = _imports(tree, s, False) & (set(stages) - {s})
        if hits:
            crossing[s] = sorted(hits)
    assert not crossing, f"training stages import one another: {crossing}"
