"""``somo-data``: the command-line entry point. Each sub-command lives in its stage module.

The commands are one table, :data:`COMMANDS`: name → (stage module, the typer app or function
in it, one-line help). A command's module is imported only when that command runs or shows its
own help (:class:`LazyGroup`), so ``somo-data --help`` imports no stage and ``somo-data filter``
imports the filter stage alone — not torch and every other stage, which took seconds before
any command started. A new command is one row here (``tests/test_cli_lazy.py`` checks the
import sets).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, MutableMapping
from typing import Any, NamedTuple

import typer
from typer.core import TyperGroup

HELP = "Build, check and use dexterous-grasp datasets for many robot hands."


class Entry(NamedTuple):
    module: str           # the stage module that holds the command
    attr: str             # its typer app (a command group) or its command function
    help: str             # the line ``somo-data --help`` lists it with


COMMANDS: dict[str, Entry] = {
    "hands": Entry("stages.hands", "app",
                   "Robot hands: list, check, build the hands store, generate."),
    "objects": Entry("stages.objects", "app",
                     "Objects: list, build the objects store, generate defaults."),
    "import": Entry("stages.grasps", "import_grasps",
                    "CMap-era torch file → grasps Parquet + rejects."),
    "export": Entry("stages.grasps", "export_grasps",
                    "Grasps Parquet → CMap-era torch file (bit-exact round trip)."),
    "grasps": Entry("stages.grasps", "app", "Grasp files: validate, stats."),
    "prior": Entry("stages.prior", "prior",
                   "The prior stage: FK samples of each hand's joint space."),
    "augment": Entry("stages.augment", "augment",
                     "The augment stage: grasps made by energy optimisation."),
    "filter": Entry("stages.filter", "filter_grasps",
                    "The filter stage: every grasp through the stability test."),
    "filter-compare": Entry("stages.filter", "compare_filters",
                            "How two filter outputs of the same grasps agree."),
    "grow": Entry("stages.augment", "grow",
                  "The grow stage: re-optimised copies of every stable grasp."),
    "card": Entry("stages.card", "card",
                  "The card stage: the dataset card of the filtered dataset."),
    "encoder": Entry("stages.encoder", "app",
                     "The shape encoder: pretrain it locally, or load TripoSG's."),
    "embed": Entry("stages.embed", "embed",
                   "The embed stage: encoder tokens of every link and object."),
    "train": Entry("stages.train", "train_model",
                   "The train stage: SOMO's denoiser on GT grasps + the prior."),
    "sample": Entry("stages.sample", "sample",
                    "The sample stage: guided DDIM + IK → a grasps Parquet."),
    "evaluate": Entry("stages.evaluate", "evaluate_model",
                      "The evaluate stage: the paper's tables on held-out objects."),
    "loo": Entry("stages.evaluate", "gather_loo",
                 "Leave-one-out success per hand, from DVC experiments."),
    "report": Entry("stages.report", "report",
                    "The report stage: the evaluation as one HTML page."),
    "view": Entry("stages.view", "view",
                  "An interactive 3D viewer of a grasps file or a hand's prior."),
    "design": Entry("stages.design", "design",
                    "A hand-design study: variants, prior-only fine-tuning, a table."),
}


def target(name: str) -> Any:
    """The typer app or function that the command ``name`` runs (importing its module)."""
    entry = COMMANDS[name]
    return getattr(importlib.import_module(entry.module), entry.attr)


def load_command(name: str) -> Any:
    """The click command of ``name``, built by typer exactly as ``app.add_typer`` /
    ``app.command`` on the root app would build it, with plain metavars."""
    obj = target(name)
    holder = typer.Typer(rich_markup_mode=None, add_completion=False)
    if isinstance(obj, typer.Typer):
        holder.add_typer(obj, name=name, cls=Group)
    else:
        holder.command(name)(obj)
    holder.callback()(_no_options)             # a group, so that `name` is one of its commands
    command = typer.main.get_command(holder).commands[name]
    command.short_help = COMMANDS[name].help
    return plain_metavars(command)


def _no_options() -> None:
    pass


class UnsetHelpIsFalse:
    """A group whose ``--help`` flag, when not given, is False without typer's coercion: typer
    passes an unset flag's None through a pydantic TypeAdapter, and importing pydantic costs
    0.1–0.2 s — more than the rest of ``somo-data filter --help``. A group's flag is unset
    whenever one of its commands runs."""

    def get_help_option(self, ctx: Any) -> Any:
        option = super().get_help_option(ctx)
        if option is not None and option.default is None:
            option.default = False
        return option


class Group(UnsetHelpIsFalse, TyperGroup):
    """A stage module's command group (``somo-data hands …``)."""


class LazyCommands(MutableMapping):
    """A group's ``commands`` that builds a command when it is first looked up: its names
    (listings, "did you mean") come from :data:`COMMANDS` without importing anything."""

    def __init__(self) -> None:
        self.loaded: dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        if name not in self.loaded:
            if name not in COMMANDS:
                raise KeyError(name)
            self.loaded[name] = load_command(name)
        return self.loaded[name]

    def __setitem__(self, name: str, command: Any) -> None:
        self.loaded[name] = command

    def __delitem__(self, name: str) -> None:
        del self.loaded[name]

    def __iter__(self) -> Iterator[str]:
        yield from COMMANDS
        yield from (n for n in self.loaded if n not in COMMANDS)

    def __len__(self) -> int:
        return len(COMMANDS) + sum(n not in COMMANDS for n in self.loaded)


class LazyGroup(UnsetHelpIsFalse, TyperGroup):
    """The root group: commands from :data:`COMMANDS`, each imported on first use; the command
    list of ``--help`` is the table's, so it imports no stage."""

    def __init__(self, **attrs: Any) -> None:
        super().__init__(**attrs)
        self.commands = LazyCommands()

    def list_commands(self, ctx: Any) -> list[str]:
        return list(self.commands)

    def format_commands(self, ctx: Any, formatter: Any) -> None:
        rows = [(n, COMMANDS[n].help if n in COMMANDS else self.commands[n].get_short_help_str())
                for n in self.commands]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


app = typer.Typer(cls=LazyGroup, no_args_is_help=True, add_completion=False,
                  rich_markup_mode=None, help=HELP)
app.callback()(_no_options)


METAVARS = {"str": "TEXT", "int": "INTEGER", "float": "FLOAT", "Path": "PATH", "bool": ""}


def plain_metavars(command):
    """Help for people: the usual metavars (TEXT, INTEGER, FLOAT, PATH; none on a flag) instead
    of typer's ``<str>`` / ``<bool>`` / ``<list[str]>``, on a command and its sub-commands."""
    for p in command.params:
        if p.metavar is not None or not hasattr(p, "bare_type"):
            continue
        if type(p).__name__ == "TyperArgument":
            p.metavar = p.name.upper()                       # usage: somo-data hands check PATH
            p.display_type_rich = lambda ctx=None: None      # no "<path>" after the name
            continue
        t = p.bare_type()
        inner = t[len("list["):-1] if t.startswith("list[") else t
        p.metavar = "" if getattr(p, "is_flag", False) else METAVARS.get(inner, inner.upper())
    for sub in getattr(command, "commands", {}).values():
        plain_metavars(sub)
    return command


def command():
    """The root click group that ``somo-data`` runs."""
    return typer.main.get_command(app)


def main() -> None:
    command()()


if __name__ == "__main__":
    main()
