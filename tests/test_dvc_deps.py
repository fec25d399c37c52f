"""Every DVC stage's code deps cover the code it runs: the transitive import closure (within the
repository) of the module that implements its command must lie in its ``deps`` — a file named
there, or a folder that holds it. A new import that a stage's deps do not cover fails here
instead of leaving ``dvc repro`` "up to date" over artifacts made by other code."""

from __future__ import annotations

import ast
import re

import typer
import yaml
from import_graph import ROOT, closure, module_files

SOMO = "somo-data"


def command_module(words: list[str]) -> str:
    """The module whose function ``somo-data WORDS…`` runs (the command table of the entry
    point, then the typer app of a command group)."""
    from stages.cli import COMMANDS, target

    assert words and words[0] in COMMANDS, f"`{SOMO} {' '.join(words)}`: no such command"
    group = target(words[0])
    if not isinstance(group, typer.Typer):
        assert len(words) == 1, f"`{SOMO} {' '.join(words)}`: {words[0]} has no sub-commands"
        return group.__module__
    for w in words[1:]:
        for c in group.registered_commands:
            if (c.name or c.callback.__name__) == w:
                return c.callback.__module__
        for g in group.registered_groups:
            if g.name == w:
                group = g.typer_instance
                break
        else:
            raise AssertionError(f"`{SOMO} {' '.join(words)}`: no command {w!r}")
    raise AssertionError(f"`{SOMO} {' '.join(words)}` names a group, not a command")


def stage_commands() -> dict[str, tuple[list[str], list[str]]]:
    """DVC stage → (command words after somo-data, deps)."""
    spec = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    out = {}
    for name, st in spec.items():
        body = st.get("do", st)
        words = []
        for w in body["cmd"].split()[1:]:
            if w.startswith("-") or "$" in w:
                break
            words.append(w)
        assert body["cmd"].split()[0] == SOMO, f"stage {name}: command is not {SOMO}"
        out[name] = (words, [str(d) if isinstance(d, str) else next(iter(d))
                             for d in body.get("deps", [])])
    return out


def docstring_only(path) -> bool:
    """An ``__init__.py`` with nothing but a docstring runs no code."""
    body = ast.parse(path.read_text()).body
    return all(isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant) for n in body)


def uncovered(module: str, deps: list[str]) -> list[str]:
    files = module_files()
    missing = []
    for m in sorted(closure(module)):
        rel = files[m].relative_to(ROOT).as_posix()
        if files[m].name == "__init__.py" and docstring_only(files[m]):
            continue
        if not any(rel == d or rel.startswith(d.rstrip("/") + "/") for d in deps):
            missing.append(rel)
    return missing


def test_every_stage_runs_a_real_command():
    stages = stage_commands()
    assert {"hands", "objects", "prior", "augment", "filter", "encoder", "embed"} <= set(stages)
    for name, (words, _) in stages.items():
        assert command_module(words).startswith("stages."), name


def test_code_deps_cover_each_stage_import_closure():
    problems = []
    for name, (words, deps) in stage_commands().items():
        missing = uncovered(command_module(words), deps)
        if missing:
            problems.append(f"stage {name} (`{SOMO} {' '.join(words)}`) imports code its deps "
                            f"do not list: {', '.join(missing)}")
    assert not problems, "\n".join(problems)


def test_code_deps_name_existing_paths():
    for name, (_, deps) in stage_commands().items():
        for d in deps:
            if re.match(r"(pipeline|stages|schemas)(/|$)", d):
                assert (ROOT / d).exists(), f"stage {name}: dep {d} does not exist"


def test_dvcignore_keeps_bytecode_out_of_the_deps():
    lines = (ROOT / ".dvcignore").read_text().split()
    assert {"__pycache__/", "*.pyc"} <= set(lines)


def _outputs() -> list[tuple[str, str, dict]]:
    """(stage, path, flags) of every out, metric and plot a stage declares."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    rows = []
    for name, st in stages.items():
        for key in ("outs", "metrics", "plots"):
            for o in st.get(key, []):
                path, flags = (o, {}) if isinstance(o, str) else next(iter(o.items()))
                rows.append((name, path, flags or {}))
    return rows


def test_every_output_is_cached_and_ignored_by_git():
    """A ``dvc repro`` leaves ``git status`` clean: each output is in DVC's cache (a
    ``cache: false`` output is meant to be committed to git) and listed in the ``.gitignore``
    DVC keeps beside it, which the repository tracks (a fresh clone has it before any run)."""
    for stage, path, flags in _outputs():
        assert flags.get("cache", True), f"{stage}: {path} is cache: false"
        p = ROOT / path
        ignore = p.parent / ".gitignore"
        assert ignore.is_file(), f"{stage}: no {ignore.relative_to(ROOT)} (run dvc repro, commit it)"
        assert f"/{p.name}" in ignore.read_text().split(), f"{stage}: {path} not in {ignore}"
