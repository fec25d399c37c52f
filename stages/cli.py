"""``somo-data``: the command-line entry point. Each sub-command lives in its stage module."""

from __future__ import annotations

import typer

from stages import augment as augment_stage
from stages import design as design_stage
from stages import embed as embed_stage
from stages import encoder as encoder_stage
from stages import evaluate as evaluate_stage
from stages import filter as filter_stage
from stages import grasps, hands, objects, prior
from stages import report as report_stage
from stages import sample as sample_stage
from stages import train as train_stage

app = typer.Typer(no_args_is_help=True, add_completion=False, rich_markup_mode=None,
                  help="Build, check and use dexterous-grasp datasets for many robot hands.")
app.add_typer(hands.app, name="hands")
app.add_typer(objects.app, name="objects")
app.command("import")(grasps.import_grasps)
app.command("export")(grasps.export_grasps)
app.add_typer(grasps.app, name="grasps")
app.command("prior")(prior.prior)
app.command("augment")(augment_stage.augment)
app.command("filter")(filter_stage.filter_grasps)
app.command("filter-compare")(filter_stage.compare_filters)
app.add_typer(encoder_stage.app, name="encoder")
app.command("embed")(embed_stage.embed)
app.command("train")(train_stage.train_model)
app.command("sample")(sample_stage.sample)
app.command("evaluate")(evaluate_stage.evaluate_model)
app.command("loo")(evaluate_stage.gather_loo)
app.command("report")(report_stage.report)
app.command("design")(design_stage.design)


METAVARS = {"str": "TEXT", "int": "INTEGER", "float": "FLOAT", "Path": "PATH", "bool": ""}


def plain_metavars(command):
    """Help for people: the usual metavars (TEXT, INTEGER, FLOAT, PATH; none on a flag) instead
    of typer's ``<str>`` / ``<bool>`` / ``<list[str]>``, on every sub-command."""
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


def main() -> None:
    plain_metavars(typer.main.get_command(app))()


if __name__ == "__main__":
    main()
