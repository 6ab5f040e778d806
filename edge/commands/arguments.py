"""What the commands share in parsing their arguments: one-line usage errors and the
argument types of counts and positive numbers.

A bad argument is one line on stderr and exit 2, like every other bad input to a
command (argparse alone would print the whole usage before it).
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


def one_line_errors(parser: argparse.ArgumentParser, prog: str) -> None:
    """Make `parser` report a bad argument as `PROG: MESSAGE` on stderr, exit 2."""

    def error(message: str) -> NoReturn:
        print(f"{prog}: {message}", file=sys.stderr)
        raise SystemExit(2)

    parser.error = error  # type: ignore[method-assign]


def count(text: str) -> int:
    """A whole number of at least 1 (scenes, epochs, threads)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive(text: str) -> float:
    """A finite number above 0 (a resolution, a time limit)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {value}")
    return value
