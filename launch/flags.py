"""Command-line flags every corral parser shares: one-line errors, and the checked value types."""

from __future__ import annotations

import argparse
import math

__all__ = ["Parser", "seed", "seconds"]


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line naming the flag (exit 2), without the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def seed(text: str) -> int:
    """--seed: an integer >= 0 (numpy's SeedSequence takes no negative seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is not a seed (an integer >= 0)")
    return value


def seconds(text: str) -> float:
    """A duration or timeout [s]: finite and > 0 (nan would switch a timeout off, 0 fire at once)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} s: must be finite and > 0")
    return value
