"""The end-of-run report of a run's process: one JSON object, in the file the launcher names (``--report FILE``).

The sim server and every follower write one however they end (``error`` says why not cleanly); the
processes launcher reads and checks them: one missing or malformed is a report error, never a crash.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = ["ProcessReport", "ReportError", "Refusals", "REFUSAL_KINDS", "read_reports", "refusals_by_kind"]

REFUSAL_KINDS = ("estimate", "sensors", "setpoint", "status", "hello", "observation")
"""What a process refuses: a neighbour's estimate, its sensors, a setpoint or its status attachment (the
server), a join HELLO, an observation whose numbers the controller will not use (not finite)."""

_Count = Annotated[int, Field(ge=0)]
_NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class ReportError(ValueError):
    """A report could not be read; the message names the file and the field."""


class Refusals(dict):
    """Counts of refused messages: kind (one of REFUSAL_KINDS) -> reason -> count."""

    def count(self, kind: str, reason: str) -> None:
        by_reason = self.setdefault(kind, {})
        by_reason[reason] = by_reason.get(reason, 0) + 1


def refusals_by_kind(by_sender: dict[tuple[str, str, str], int]) -> Refusals:
    """Counts keyed (sender, kind, reason) without the sender: kind -> reason -> count."""
    out = Refusals()
    for (_, kind, reason), n in sorted(by_sender.items()):
        out.setdefault(kind, {})[reason] = out.get(kind, {}).get(reason, 0) + int(n)
    return out


class ProcessReport(BaseModel):
    """What one process of a run says about itself at its end."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, ser_json_inf_nan="constants")

    role: str
    """``server``, or the follower's name ``f1`` .. ``fN``."""
    steps: _Count
    """Steps answered (a follower) or served (the server)."""
    peak_rss_mib: _NonNegative
    """Peak resident memory [MiB] (protocol.plumbing.resources.peak_rss_mib)."""
    loop_cpu_s: _NonNegative | None
    """CPU time of the stepping loop, after the join [s], every thread; None if it never started."""
    counters: dict[str, int | float]
    """The controller's counters (a follower) or the team's merged ones (the server)."""
    refused: dict[Literal[REFUSAL_KINDS], dict[str, _Count]]
    """Refused messages by kind and reason (:class:`Refusals`)."""
    error: str | None
    """Why the process did not end cleanly, or None."""
    stage_cpu_us: dict[str, _NonNegative] | None = None
    """With ``CORRAL_STAGE_CPU=1``: its main thread's mean CPU per step [us] of each stage of its tick, in tick
    order (protocol.plumbing.resources.StageClock; a follower's: agents.runtime.STAGES); else None."""

    def write(self, path: str | Path) -> None:
        Path(path).write_text(self.model_dump_json() + "\n")

    @staticmethod
    def check_path(path: str | Path | None) -> None:
        """Refuse (ValueError naming the flag) a ``--report`` path that could not be written at the end."""
        if path is not None and not Path(path).parent.is_dir():
            raise ValueError(f"--report {path}: no such folder")

    @classmethod
    def read(cls, path: str | Path) -> "ProcessReport":
        """The report in ``path``; ReportError if it is missing or malformed."""
        try:
            text = Path(path).read_text()
        except OSError as err:
            raise ReportError(f"{path}: no report ({err.strerror})") from None
        try:
            return cls.model_validate_json(text)
        except ValidationError as err:
            e = err.errors()[0]
            where = ".".join(str(x) for x in e["loc"]) or "report"
            raise ReportError(f"{path}: {where}: {e['msg']}") from None


def read_reports(paths: dict[str, Path]) -> tuple[dict[str, ProcessReport], dict[str, str]]:
    """Each role's report from its path: (the reports that validate, the errors of those that do not)."""
    got, errors = {}, {}
    for role, path in paths.items():
        try:
            got[role] = ProcessReport.read(path)
        except ReportError as err:
            errors[role] = str(err)
    return got, errors
