"""The README's code blocks, run as a reader would: every ```python block in order in one namespace,
in a scratch directory that sees `pretrained/`; every `python -m experiments.<command> ...` line of a
```bash block parsed by that command (its keys and values checked, run directories looked up),
and the export lines run (the deployment snippet loads what they write). pip and pytest lines are
what .ci/run itself does."""

from __future__ import annotations

import os
import re
import shlex
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
PARSED = ("train", "evaluate", "benchmark", "reproduce", "compare", "sensor_terms")  # Checked by their `parse`: they train, evaluate or read benchmarks.
RUN = ("export",)  # Seconds: run for real.


def blocks(lang: str) -> list[str]:
    with open(README) as f:
        text = f.read()
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def commands() -> list[list[str]]:
    """Each bash line's words, comments dropped, `cmd && cmd` split."""
    out = []
    for block in blocks("bash"):
        for line in block.splitlines():
            for part in line.split("#", 1)[0].split("&&"):
                if part.strip():
                    out.append(shlex.split(part))
    return out


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    os.symlink(os.path.join(ROOT, "pretrained"), tmp_path / "pretrained")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    return tmp_path


def test_readme_has_blocks():
    assert len(blocks("python")) >= 2 and len(commands()) >= 10


@pytest.mark.slow  # Default-suite budget (issue 17): loads, rolls out and exports pretrained policies; -m slow runs it.
def test_readme_commands_and_snippets(scratch, capsys):
    import importlib

    for words in commands():
        if words[:2] == ["pip", "install"] or words[:3] == ["python", "-m", "pytest"]:
            continue
        assert words[:2] == ["python", "-m"] and words[2].startswith("experiments."), f"unknown README command {words}"
        name = words[2].split(".", 1)[1]
        mod = importlib.import_module(f"experiments.{name}")
        if name in RUN:
            assert mod.main(words[3:]) == 0, f"README command failed: {' '.join(words)}"
        else:
            assert name in PARSED, f"README command {name} is neither parsed nor run by this test"
            mod.parse(words[3:])  # A ValueError names the stale key or value.
    namespace: dict = {"__name__": "__readme__"}
    for code in blocks("python"):
        exec(compile(code, README, "exec"), namespace)  # noqa: S102  (our own README, the point of the test)
    assert os.path.exists(scratch / "rollout.png")
    assert "goals reached" in capsys.readouterr().out
