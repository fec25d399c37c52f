"""The documentation cannot drift from the code: ``docs/cli.md`` is the commands' own help
(regenerated here by ``docs/gen_cli.py``), the site builds with ``mkdocs build --strict``, and
the README keeps the commands CI runs and every command of the entry point."""

from __future__ import annotations

import difflib
import importlib.util
import re
import subprocess
import sys

import pytest
from import_graph import ROOT

from stages.cli import COMMANDS, Entry

README = ROOT / "README.md"


def gen_cli():
    """``docs/gen_cli.py`` as a module."""
    spec = importlib.util.spec_from_file_location("gen_cli", ROOT / "docs" / "gen_cli.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_reference_is_the_commands_help():
    gen = gen_cli()
    committed = gen.PAGE.read_text(encoding="utf-8")
    fresh = gen.render()
    diff = "".join(difflib.unified_diff(committed.splitlines(True), fresh.splitlines(True),
                                        "docs/cli.md (committed)", "docs/cli.md (the commands)",
                                        n=1))
    assert fresh == committed, ("docs/cli.md differs from the commands' --help: run "
                                f"`python docs/gen_cli.py` and commit it\n{diff[:4000]}")


def test_cli_reference_has_every_command_once():
    pages = gen_cli().help_pages()
    paths = [p for p, _ in pages]
    assert len(paths) == len(set(paths))
    assert paths[0] == "somo-data"
    assert {p.split()[1] for p in paths[1:]} == set(COMMANDS)
    for path, text in pages:
        assert text.startswith(f"Usage: {path} "), (path, text[:80])


def test_a_changed_help_makes_the_reference_stale(monkeypatch):
    """What the comparison above guards against: a command's help edited without the page."""
    gen = gen_cli()
    committed = gen.PAGE.read_text(encoding="utf-8")
    import stages.filter

    monkeypatch.setattr(stages.filter.filter_grasps, "__doc__",
                        "The filter stage, described differently.")
    assert gen.render() != committed
    monkeypatch.undo()
    entry = COMMANDS["report"]
    monkeypatch.setitem(COMMANDS, "report", Entry(entry.module, entry.attr, "Another line."))
    assert gen.render() != committed
    assert gen.main(["--check"]) == 1


def test_mkdocs_build_strict(tmp_path):
    """Every page is in the nav, every link and anchor between pages resolves."""
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    pytest.importorskip("material", reason="mkdocs-material is not installed "
                                           "(pip install -e '.[docs]')")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                        str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for page in ("index.html", "cli/index.html", "benchmarks/index.html"):
        assert (tmp_path / "site" / page).is_file(), page


def test_readme_is_short_and_keeps_the_ci_commands():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250, "the README is for users; depth goes to docs/"
    ci = (ROOT / ".ci" / "run").read_text()
    for cmd in ('python3.11 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]"',
                "python -m pytest -q", "dvc repro"):
        assert cmd in text, cmd
        assert cmd.split(" && ")[-1] in ci, cmd


def test_readme_command_table_names_every_command():
    text = README.read_text(encoding="utf-8")
    table = text.split("## Command line", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"^\| `somo-data ([\w-]+)", table, flags=re.M))
    assert named == set(COMMANDS), sorted(named ^ set(COMMANDS))


def test_docs_pages_are_all_in_the_nav():
    import yaml

    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]

    def pages(item):
        if isinstance(item, str):
            yield item
        elif isinstance(item, list):
            for i in item:
                yield from pages(i)
        elif isinstance(item, dict):
            for v in item.values():
                yield from pages(v)

    listed = set(pages(nav))
    on_disk = {p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md")}
    assert listed == on_disk, sorted(listed ^ on_disk)
