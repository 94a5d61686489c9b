"""Entry points (`python -m experiments.<name>`)."""

from __future__ import annotations

import sys


def command_args(argv: list[str] | None, doc: str | None) -> list[str] | None:
    """A command's `key=value` arguments (default `sys.argv[1:]`), or None once `doc` is printed for -h/--help."""
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ("-h", "--help") for a in argv):
        print(doc)
        return None
    return argv


def main_of(body, argv: list[str] | None, doc: str | None) -> int:
    """A command's exit status: 0 after --help, `body(argv)`'s status, or 2 with `error: ...` for a ValueError."""
    argv = command_args(argv, doc)
    if argv is None:
        return 0
    try:
        return body(argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def split_env_args(argv: list[str]) -> tuple[tuple[str, ...], list[str]]:
    """(the `env.<option>=<value>` arguments, the command's own arguments), each in their given order."""
    return tuple(a for a in argv if a.startswith("env.")), [a for a in argv if not a.startswith("env.")]


def check_run_dir(run_dir: str) -> None:
    """ValueError unless `run_dir` is given and exists (a run directory or a policy folder)."""
    import os

    if not run_dir:
        raise ValueError("run_dir= is required (a run directory or a policy folder such as pretrained/otd3)")
    if not os.path.exists(run_dir):
        raise ValueError(f"run_dir={run_dir!r} does not exist")
