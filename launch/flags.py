"""Command-line flags every corral parser shares: one-line errors, and the checked value types."""

from __future__ import annotations

import argparse
import math

__all__ = ["Parser", "seed", "seconds", "workers"]


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line naming the flag (exit 2), without the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _integer(text: str, *, least: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{value} is not {what} (an integer >= {least})")
    return value


def seed(text: str) -> int:
    """--seed: an integer >= 0 (numpy's SeedSequence takes no negative seed)."""
    return _integer(text, least=0, what="a seed")


def workers(text: str) -> int:
    """--jobs: a number of worker processes, >= 1."""
    return _integer(text, least=1, what="a number of workers")


def seconds(text: str) -> float:
    """A duration or timeout [s]: finite and > 0 (nan would switch a timeout off, 0 fire at once)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} s: must be finite and > 0")
    return value
