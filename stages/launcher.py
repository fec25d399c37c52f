"""The ``somo-data`` console script's target: :func:`main` imports the command line only when
it is called.

pip's generated ``somo-data`` script imports its target module at the top, and every worker
process started with ``spawn`` (the filter's simulators, augment's synthesis workers) re-runs
that script as ``__mp_main__`` before it unpickles its task. With :mod:`stages.cli` as the target
each worker first imported typer, torch and every stage (≈ 4.5 s of CPU per worker on this
machine): ``somo-data filter`` on 2 cores simulated 9.6 grasps/s where the same command through
``python -c`` did 21.5. This module imports nothing, so a worker costs its own imports only.
"""

from __future__ import annotations


def main() -> None:
    """Run the ``somo-data`` command line (:func:`stages.cli.main`)."""
    from stages.cli import main as cli_main

    cli_main()
