"""Every console script's ``--help``: each option's default shown once, and only where it says something."""

from __future__ import annotations

import importlib
import re
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def _options(help_text: str) -> dict[str, str]:
    """The ``options:`` section as {flag: its help text on one line}."""
    body = help_text.split("options:", 1)[1]
    out: dict[str, str] = {}
    flag = None
    for line in body.splitlines():
        m = re.match(r"^  (-{1,2}[\w-]+)", line)
        if m:
            flag = m.group(1)
            out[flag] = line
        elif flag and line.strip():
            out[flag] += " " + line.strip()
    return out


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_help_names_each_default_once_and_never_none(script, capsys):
    module, func = SCRIPTS[script].split(":")
    with pytest.raises(SystemExit) as exit_:
        getattr(importlib.import_module(module), func)(["--help"])
    assert exit_.value.code == 0
    options = _options(capsys.readouterr().out)
    assert len(options) > 3, options
    for flag, text in options.items():
        assert "(default: None)" not in text and "(default: False)" not in text, (flag, text)
        assert text.count("(default") <= 1, f"{script} {flag} names its default twice: {text}"
    # defaults that are falsy but meaningful are still shown (0 is not None)
    if script == "kdp-record":
        assert "(default: 0)" in options["--seed"]
