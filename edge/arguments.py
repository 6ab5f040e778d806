"""Command-line values checked where argparse reads them, and a parser whose errors are
one line.

`float()` reads "nan", "inf" and "-1" as numbers, and argparse's `type=float` lets them
through: a frame timeout of nan never expires, an infinite one hangs, a negative
chessboard square is nonsense that surfaces much later as an OpenCV error. Every numeric
option of every command takes its type from `Number` instead, so a bad value is one line
naming the option, exit 2, before the command starts.
"""

from __future__ import annotations

import argparse
import math
import threading
from dataclasses import dataclass
from typing import NoReturn

#: the longest wait the platform's locks take: a longer duration or timeout in seconds
#: would raise OverflowError in the first wait on it
LONGEST_WAIT_S = threading.TIMEOUT_MAX


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are `PROG: message` on one line and exit 2 (the
    standard one prints its usage first). Subparsers are of the same class."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message}\n")


@dataclass(frozen=True)
class Number:
    """An argparse `type`: a finite number (a whole one with `whole`) within the bounds
    given, else ArgumentTypeError naming what it wants."""

    above: float | None = None
    at_least: float | None = None
    at_most: float | None = None
    whole: bool = False

    def __call__(self, text: str) -> float | int:
        try:
            value: float | int = int(text) if self.whole else float(text)
        except ValueError:
            kind = "whole number" if self.whole else "number"
            raise argparse.ArgumentTypeError(f"not a {kind}: {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if self.above is not None and not value > self.above:
            raise argparse.ArgumentTypeError(f"must be above {self.above:g}, got {text!r}")
        if self.at_least is not None and value < self.at_least:
            raise argparse.ArgumentTypeError(
                f"must be at least {self.at_least:g}, got {text!r}")
        if self.at_most is not None and value > self.at_most:
            raise argparse.ArgumentTypeError(f"must be at most {self.at_most:g}, got {text!r}")
        return value


#: a count of things (scenes, frames, epochs, threads): 1 or more
COUNT = Number(at_least=1, whole=True)
#: a random generator's seed (numpy refuses negative ones)
SEED = Number(at_least=0, whole=True)
#: a duration or timeout in seconds
SECONDS = Number(above=0.0, at_most=LONGEST_WAIT_S)


@dataclass(frozen=True)
class Numbers:
    """An argparse `type`: `count` finite numbers separated by commas (e.g. X,Y,Z), as a
    list; `what` says what they are in the message."""

    count: int
    what: str

    def __call__(self, text: str) -> list[float]:
        try:
            values = [float(part) for part in text.split(",")]
        except ValueError:
            values = []
        if len(values) != self.count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"wants {self.what}, {self.count} finite numbers "
                                             f"separated by commas, got {text!r}")
        return values
