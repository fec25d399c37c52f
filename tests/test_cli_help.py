"""``somo-data --help`` is for people: plain words, the usual metavars, the params.yaml keys
each option defaults to."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

COMMANDS = ["", "hands", "hands check", "hands build", "hands generate", "hands variant",
            "objects build", "import", "export", "grasps validate", "prior", "augment", "filter",
            "encoder pretrain", "encoder load", "embed", "view"]
# every help page from the real entry point (``somo-data`` = stages.cli:main), in one process
SCRIPT = """
import contextlib, io, json, sys
from stages.cli import main
out = {}
for words in json.loads(sys.argv[1]):
    buf = io.StringIO()
    sys.argv = ["somo-data", *words.split(), "--help"]
    with contextlib.redirect_stdout(buf):
        try:
            main()
        except SystemExit as e:
            assert e.code in (0, None), (words, e.code)
    out[words] = buf.getvalue()
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    r = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(COMMANDS)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("words", COMMANDS)
def test_help_has_plain_words_and_usual_metavars(helps, words):
    text = helps[words]
    assert "Usage: somo-data" in text
    assert "``" not in text
    for typed in ("<bool>", "<str>", "<int>", "<float>", "<path>", "<list["):
        assert typed not in text, (typed, text)


def test_help_shows_params_defaults_and_metavars(helps):
    text = " ".join(helps["filter"].split())            # the help wraps at 80 columns
    assert "[params: filter.input]" in text            # brackets are text, not markup
    assert "--workers INTEGER" in text and "--grasps PATH" in text and "--hand TEXT" in text
    assert "--dataset-mode / --no-dataset-mode" in text
