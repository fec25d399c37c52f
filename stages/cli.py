"""``somo-data``: the command-line entry point. Each sub-command lives in its stage module."""

from __future__ import annotations

import typer

from stages import hands, objects, prior

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Build, check and use dexterous-grasp datasets for many robot hands.")
app.add_typer(hands.app, name="hands")
app.add_typer(objects.app, name="objects")
app.command("prior")(prior.prior)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
