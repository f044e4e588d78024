"""Tools beside the trainer, each a ``python -m brax_safe.tools.<name>`` command: the jobs
runner (GPU and CPU batches), and what makes the results pages.

Every tool words its errors as ``train.py`` does: one line, ``<command>: error: <what>``,
and exit status 2 (:class:`Parser` for its flags, :func:`fail` for the rest)."""

from __future__ import annotations

import argparse
import json
import sys


def prog(name: str) -> str:
    """The command that runs tool ``name``, as its errors and help name it."""
    return f"python -m brax_safe.tools.{name}"


def fail(name: str, message: str) -> int:
    """Prints tool ``name``'s error line; returns the exit status (2)."""
    print(f"{prog(name)}: error: {message}", file=sys.stderr)
    return 2


class Parser(argparse.ArgumentParser):
    """A tool's flags: a bad one gets one line and exit 2 (argparse's own prints the
    usage first). ``name``: the tool's module name (``prog`` is made from it)."""

    def __init__(self, name: str | None = None, **kwargs):
        if name is not None:  # a subcommand's parser comes with its own prog
            kwargs["prog"] = prog(name)
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(**kwargs)

    def error(self, message):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def in_turns(rates: dict, repeats: int) -> dict[str, list[float]]:
    """Each ``rates[name](round)`` (a rate, already compiled) once per round, the names in
    turn, so that a busy machine slows each alike: the rounds' rates by name."""
    rounds = {name: [] for name in rates}
    for r in range(repeats):
        for name, rate in rates.items():
            rounds[name].append(round(rate(r), 1))
    return rounds


def write_rows(path: str, name: str, argv: list[str] | None, rows: list[dict]) -> None:
    """A benchmark tool's ``--json``: its command, rows, machine and versions."""
    import platform

    import jax

    from brax_safe import runs

    with open(path, "w") as f:
        json.dump({"command": " ".join([prog(name), *(sys.argv[1:] if argv is None else argv)]),
                   "rows": rows,
                   "machine": {"cpu": platform.processor() or platform.machine(),
                               "device": str(jax.devices()[0])},
                   "versions": runs.versions()}, f, indent=1)
