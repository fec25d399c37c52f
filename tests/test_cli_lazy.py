"""``somo-data`` answers at once: the entry point imports a command's stage module only when that
command runs or shows its help, and a stage module imports its libraries (torch, numpy, the
simulators …) inside the command that uses them (``stages/cli.py``). Checked on what the real
entry point imports, in a fresh interpreter each — as the launcher test does — not on a time."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from import_graph import ROOT

from stages.cli import COMMANDS, HELP

# ``somo-data WORDS --help`` for each WORDS of argv[1] through the console script's target, in
# this one interpreter; prints the modules loaded afterwards (the help pages go to a buffer)
SCRIPT = """
import contextlib, io, json, sys
from stages.launcher import main
pages = []
for words in json.loads(sys.argv[1]):
    sys.argv = ["somo-data", *words, "--help"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            main()
        except SystemExit as e:
            assert e.code in (0, None), (words, e.code)
    pages.append(buf.getvalue())
print(json.dumps({"modules": sorted(sys.modules), "pages": pages}))
"""
OWN = ("stages", "pipeline", "schemas")
ENTRY = {"stages", "stages.launcher", "stages.cli"}
# library modules a command's options may name: no third-party import among them
NAMES_ONLY = {"pipeline", "pipeline.core", "pipeline.core.atomic", "pipeline.core.devices",
              "pipeline.core.errors", "pipeline.core.executors", "pipeline.core.params",
              "pipeline.core.paths", "pipeline.core.provenance", "pipeline.physics",
              "pipeline.physics.engines"}


def run(*helps: list[str]) -> dict:
    r = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(list(helps))], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def top_level(modules: list[str]) -> set[str]:
    """The third-party packages among ``modules``."""
    tops = {m.split(".")[0] for m in modules}
    return {t for t in tops if t not in sys.stdlib_module_names and not t.startswith("_")
            and t not in OWN}


@pytest.fixture(scope="module")
def cli_itself() -> set[str]:
    """What building the command line costs anyway: typer (and what it loads) and params.yaml's
    reader."""
    code = "import sys, stages.cli, yaml; print('\\n'.join(sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       check=True)
    return top_level(r.stdout.split())


def test_top_level_help_imports_no_stage(cli_itself):
    out = run([])
    own = {m for m in out["modules"] if m.split(".")[0] in OWN}
    assert own == ENTRY, sorted(own - ENTRY)
    assert top_level(out["modules"]) <= cli_itself, sorted(top_level(out["modules"]) - cli_itself)
    page = out["pages"][0]
    assert HELP in page
    listed = [line.split()[0] for line in page.split("Commands:")[1].splitlines()
              if line.startswith("  ") and not line.startswith("    ")]
    assert listed == list(COMMANDS)
    for entry in COMMANDS.values():
        assert entry.help in " ".join(page.split()), entry.help


@pytest.mark.parametrize("words", [["filter"], ["sample"], ["hands", "check"], ["loo"]])
def test_a_command_help_imports_its_stage_alone(words, cli_itself):
    out = run(words)
    own = {m for m in out["modules"] if m.split(".")[0] in OWN}
    stage = COMMANDS[words[0]].module
    assert own - NAMES_ONLY - ENTRY == {"stages.common", stage}, sorted(own)
    assert top_level(out["modules"]) <= cli_itself, sorted(top_level(out["modules"]) - cli_itself)
    assert f"Usage: somo-data {' '.join(words)} " in out["pages"][0]


def all_commands() -> list[list[str]]:
    """Every command and group of the entry point, by its words."""
    from stages.cli import command

    def walk(cmd, words):
        yield words
        ctx = cmd.context_class(cmd, info_name="somo-data")
        for name in getattr(cmd, "list_commands", lambda ctx: [])(ctx):
            yield from walk(cmd.get_command(ctx, name), [*words, name])

    return list(walk(command(), []))[1:]


def test_no_help_loads_a_heavy_library(cli_itself):
    """Every help page in one interpreter: however many stage modules are loaded, none of them
    loads torch, numpy, pyarrow, a simulator … at import."""
    helps = all_commands()
    assert len(helps) > len(COMMANDS)                     # the groups' commands are in it
    out = run(*helps)
    assert top_level(out["modules"]) <= cli_itself, sorted(top_level(out["modules"]) - cli_itself)
    for words, page in zip(helps, out["pages"]):
        assert f"Usage: somo-data {' '.join(words)}" in page


def test_each_command_is_built_from_its_table_row():
    from stages.cli import command

    root = command()
    ctx = root.context_class(root, info_name="somo-data")
    for name, entry in COMMANDS.items():
        cmd = root.get_command(ctx, name)
        assert cmd.name == name and cmd.short_help == entry.help
    assert root.get_command(ctx, "no-such-command") is None


def test_an_unknown_command_is_a_usage_error_with_a_suggestion():
    r = subprocess.run([sys.executable, "-c", "from stages.launcher import main; main()",
                        "filtr"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "No such command 'filtr'. Did you mean 'filter'?" in r.stderr


def test_bad_input_through_the_entry_point_is_one_error_line(tmp_path):
    """A lazily loaded command keeps the stage's error contract: exit 2, one ``error:`` line."""
    missing = tmp_path / "missing.parquet"
    r = subprocess.run([sys.executable, "-c", "from stages.launcher import main; main()",
                        "grasps", "stats", str(missing)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(missing) in lines[0], \
        r.stderr
