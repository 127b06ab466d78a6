"""Command-line flags every corral process shares: one-line errors, checked value types, and the
Zenoh, security and supervision flags each process of a run takes (so each is defined once)."""

from __future__ import annotations

import argparse
import math

__all__ = ["Parser", "seed", "seconds", "workers", "add_zenoh", "add_secure", "add_supervision"]


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line naming the flag (exit 2), without the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")

    def parse_supervised(self, argv):
        """parse_args, then die with the launcher that started this process (its --parent-pid), if one did."""
        args = self.parse_args(argv)
        if getattr(args, "parent_pid", None) is not None:
            from protocol.plumbing.lifetime import die_with_parent

            die_with_parent(args.parent_pid)
        return args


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


def add_zenoh(ap: argparse.ArgumentParser, *, listen: str = "append", gossip: bool = True) -> None:
    """--listen, --connect, --zenoh-config (and --no-gossip): how the process joins the run's Zenoh network.
    ``listen``: "append" (repeatable), "one" (a single endpoint) or "" (none)."""
    if listen == "append":
        ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="peer mode: listen here")
    elif listen == "one":
        ap.add_argument("--listen", default=None, metavar="ENDPOINT",
                        help="peer mode: listen here (default: an ephemeral loopback port)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="client mode: a Zenoh router's endpoint (repeatable)")
    if gossip:
        ap.add_argument("--no-gossip", action="store_true",
                        help="peer mode: no gossip scouting; the links are exactly the ones given")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE", help="a full Zenoh configuration (JSON5)")


def add_secure(ap: argparse.ArgumentParser, who: str) -> None:
    """--secure DIR and --auth: authenticate as ``who`` and enforce the run's access rules (docs/security.md)."""
    ap.add_argument("--secure", default=None, metavar="DIR",
                    help=f"authenticate as {who} with DIR's identity and enforce the run's access rules "
                         "(docs/security.md); without it the links are open")
    ap.add_argument("--auth", choices=("tls", "usrpwd"), default="tls", help="with --secure: mTLS or user/password")


def add_supervision(ap: argparse.ArgumentParser, *, report: bool = True) -> None:
    """--report FILE (the end-of-run report) and the launcher's hidden --parent-pid."""
    if report:
        ap.add_argument("--report", default=None, metavar="FILE",
                        help="write the end-of-run report here (JSON, protocol/reports.py), however the run ends")
    ap.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
