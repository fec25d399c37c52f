"""The project's own import graph, read from the source with ``ast`` (nothing is imported):
module → the repository modules it imports, at module level or inside functions."""

from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "schemas", "stages")


def module_files() -> dict[str, Path]:
    """Every module of the repository's packages: dotted name → file."""
    out = {}
    for top in PACKAGES:
        for p in sorted((ROOT / top).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """``pipeline.hands.store`` → itself; ``pipeline.hands.store.read_hand`` → the module."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


@lru_cache(maxsize=None)
def imports_of(module: str) -> frozenset[tuple[str, str, int]]:
    """(imported module, imported name or '', line) of every repository import in ``module``."""
    modules = module_files()
    tree = ast.parse(modules[module].read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                m = _resolve(a.name, modules)
                if m:
                    out.add((m, "", node.lineno))
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if full in modules:                     # `from pipeline.hands import store`
                    out.add((full, "", node.lineno))
                else:
                    m = _resolve(node.module, modules)
                    if m:
                        out.add((m, a.name, node.lineno))
    return frozenset(out)


def closure(module: str) -> set[str]:
    """``module`` and every repository module it imports, transitively (package ``__init__``
    modules of each included)."""
    modules = module_files()
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        parts = m.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts)) if ".".join(parts[:i])
                 in modules]
        todo += [t for t, _, _ in imports_of(m)]
    return seen
