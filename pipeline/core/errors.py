"""One exception family for somo-data.

Library code raises these; only the CLI (``stages/cli.py``) turns them into a single
``error: …`` line and exit code 2. Every message names the offending file (and line when the
parser knows it) and says what to fix.
"""

from __future__ import annotations

from pathlib import Path


class SomoError(Exception):
    """Base of every error somo-data raises on purpose.

    Args:
        what: what is wrong, one sentence.
        path: the file or folder concerned (shown first).
        line: 1-based line in ``path`` when known.
        fix: what the user should do about it.
    """

    def __init__(self, what: str, *, path: str | Path | None = None, line: int | None = None,
                 fix: str | None = None) -> None:
        self.what = what
        self.path = Path(path) if path is not None else None
        self.line = line
        self.fix = fix
        super().__init__(self.message())

    def message(self) -> str:
        where = ""
        if self.path is not None:
            where = f"{self.path}"
            if self.line is not None:
                where += f":{self.line}"
            where += ": "
        text = where + self.what
        if self.fix:
            text += f" — {self.fix}"
        return " ".join(text.split())  # always one line


class InputError(SomoError):
    """Bad user input: a file, folder, option or parameter that cannot be used."""


class URDFError(InputError):
    """A URDF that cannot be turned into a hand (XML, tree structure, joints, limits)."""


class MeshNotFoundError(URDFError):
    """A mesh referenced by a URDF cannot be found in any of the places searched."""


class HandFolderError(InputError):
    """A hand folder without a usable URDF, or with a bad ``hand.yaml``."""


class ParamsError(InputError):
    """A missing or ill-typed value in ``params.yaml`` or on the command line."""


class SchemaError(SomoError):
    """An artifact (Zarr store, Parquet file) that does not match its declared schema."""
