"""``somo-data``: the command-line entry point. Each sub-command lives in its stage module."""

from __future__ import annotations

import typer

from stages import augment as augment_stage
from stages import embed as embed_stage
from stages import encoder as encoder_stage
from stages import filter as filter_stage
from stages import grasps, hands, objects, prior

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Build, check and use dexterous-grasp datasets for many robot hands.")
app.add_typer(hands.app, name="hands")
app.add_typer(objects.app, name="objects")
app.command("import")(grasps.import_grasps)
app.command("export")(grasps.export_grasps)
app.add_typer(grasps.app, name="grasps")
app.command("prior")(prior.prior)
app.command("augment")(augment_stage.augment)
app.command("filter")(filter_stage.filter_grasps)
app.add_typer(encoder_stage.app, name="encoder")
app.command("embed")(embed_stage.embed)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
