"""Split files: ``{"train": [...], "validate": [...]}`` lists of object names → object → split."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.core.errors import InputError
from schemas.grasps import SPLITS


def read_split(path: Path) -> dict[str, str]:
    """``{"train": [...], "validate": [...]}`` → object → split (InputError when malformed)."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("split file does not exist", path=path,
                         fix="pass --split FILE.json or set grasps.split in params.yaml") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg})", path=path, line=e.lineno,
                         fix="fix the JSON syntax") from None
    allowed = [s for s in SPLITS if s != "unassigned"]
    if not isinstance(data, dict) or not set(data) <= set(allowed) or not all(
            isinstance(v, list) and all(isinstance(o, str) for o in v) for v in data.values()):
        raise InputError(f"must be an object with lists of object names under {allowed}",
                         path=path, fix='write {"train": ["ycb+pear", ...], "validate": [...]}')
    out: dict[str, str] = {}
    for split, names in data.items():
        for o in names:
            if out.setdefault(o, split) != split:
                raise InputError(f"object {o!r} is in both {out[o]!r} and {split!r}", path=path,
                                 fix="list every object in one split only")
    return out
