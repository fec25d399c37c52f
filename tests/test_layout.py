"""The code's floors: ``core → geometry → schemas → store → {hands, objects} → {grasps, synthesis,
physics, shape} → somo → evaluation → {design, report, view} → stages → cli``. No import goes up a
floor, packages import each other without cycles, no stage imports another stage, and no bench
script or test imports a private name of the library."""

from __future__ import annotations

import ast
from pathlib import Path

from import_graph import ROOT, imports_of, module_files

FLOORS = {
    "pipeline.core": 0, "pipeline.geometry": 1, "schemas": 2, "pipeline.store": 3,
    "pipeline.hands": 4, "pipeline.objects": 4,
    "pipeline.grasps": 5, "pipeline.synthesis": 5, "pipeline.physics": 5, "pipeline.shape": 5,
    "pipeline.somo": 6, "pipeline.evaluation": 7, "pipeline.design": 8, "pipeline.report": 8,
    "pipeline.view": 8, "stages": 9, "stages.cli": 10, "stages.launcher": 11,
}


def package_of(module: str) -> str:
    """The floor-bearing package of a module (the longest key of FLOORS it lies in)."""
    best = ""
    for p in FLOORS:
        if (module == p or module.startswith(p + ".")) and len(p) > len(best):
            best = p
    assert best, f"{module} lies in no floor: add its package to FLOORS in tests/test_layout.py"
    return best


def test_every_module_has_a_floor_and_no_import_goes_up():
    bad = []
    for m in module_files():
        if m in ("pipeline",):
            continue
        floor = FLOORS[package_of(m)]
        for target, _, line in imports_of(m):
            if target == "pipeline":
                continue
            if FLOORS[package_of(target)] > floor:
                bad.append(f"{m}:{line} imports {target} (floor {FLOORS[package_of(target)]} "
                           f"> {floor})")
    assert not bad, "imports that go up a floor:\n" + "\n".join(bad)


def test_no_cycle_between_packages():
    edges: dict[str, set[str]] = {}
    for m in module_files():
        if m == "pipeline":
            continue
        a = package_of(m)
        for target, _, _ in imports_of(m):
            if target != "pipeline" and package_of(target) != a:
                edges.setdefault(a, set()).add(package_of(target))
    # depth-first search for a back edge
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(p: str) -> list[str] | None:
        state[p] = 1
        stack.append(p)
        for q in sorted(edges.get(p, ())):
            if state.get(q) == 1:
                return stack[stack.index(q):] + [q]
            if q not in state and (c := visit(q)):
                return c
        stack.pop()
        state[p] = 2
        return None

    for p in sorted(edges):
        if p not in state:
            cycle = visit(p)
            assert cycle is None, "package cycle: " + " → ".join(cycle)


def test_no_stage_imports_another_stage():
    shared = {"stages", "stages.common", "stages.cli"}
    bad = [f"{m}:{line} imports {t}" for m in module_files() if m.startswith("stages.")
           and m not in shared for t, _, line in imports_of(m)
           if t.startswith("stages.") and t not in shared]
    assert not bad, "\n".join(bad)


def test_bench_and_tests_import_no_private_name():
    modules = module_files()
    bad = []
    for folder in ("bench", "tests"):
        for p in sorted((ROOT / folder).glob("*.py")):
            for node in ast.walk(ast.parse(p.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and \
                        node.module.split(".")[0] in ("pipeline", "schemas", "stages"):
                    bad += [f"{Path(p).relative_to(ROOT)}:{node.lineno} {node.module}.{a.name}"
                            for a in node.names if a.name.startswith("_")]
                if isinstance(node, ast.Attribute) and node.attr.startswith("_") and \
                        not node.attr.startswith("__") and isinstance(node.value, ast.Name) \
                        and node.value.id in ("stage", "cf", "rt", "hg"):
                    bad.append(f"{Path(p).relative_to(ROOT)}:{node.lineno} "
                               f"{node.value.id}.{node.attr}")
    assert modules and not bad, "private names used outside the library:\n" + "\n".join(bad)


def test_every_code_path_the_docs_name_exists():
    """params.yaml, dvc.yaml, the README and the docs pages point users at files
    (``pipeline/physics/stability.py Protocol``); a path a move left behind sends them nowhere."""
    import re

    missing = []
    docs = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").rglob("*.md"))
    assert docs, "no docs pages"
    for doc in ("params.yaml", "dvc.yaml", "README.md", *docs):
        text = (ROOT / doc).read_text()
        for m in re.finditer(r"\b((?:pipeline|stages|schemas|bench|tests)/[\w/]*\.py)\b", text):
            if not (ROOT / m.group(1)).is_file():
                missing.append(f"{doc}: {m.group(1)}")
    assert not missing, "paths named in the docs that do not exist:\n" + "\n".join(missing)


def test_console_script_target_imports_nothing():
    """``somo-data``'s target module imports no library: spawned workers re-run the console
    script before their task, and with ``stages.cli`` as its target each one imported torch,
    typer and every stage first (``stages/launcher.py``)."""
    import subprocess
    import sys
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["somo-data"] == "stages.launcher:main"
    code = ("import sys, stages.launcher; print(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('torch', 'typer', 'numpy', 'stages', 'pipeline')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "['stages', 'stages.launcher']"
