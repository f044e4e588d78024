"""Tools beside the trainer, each a ``python -m brax_safe.tools.<name>`` command: the jobs
runner (GPU and CPU batches), and what makes the results pages.

Every tool words its errors as ``train.py`` does: one line, ``<command>: error: <what>``,
and exit status 2 (:class:`Parser` for its flags, :func:`fail` for the rest)."""

from __future__ import annotations

import argparse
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
