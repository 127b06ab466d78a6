"""One cell of a sweep: its task (made by the driver), its run (on whichever worker gets it), its record.

The task carries the cell's whole scenario (validated, as data), so a worker on another machine needs
corral installed and nothing else. The run is launch.run.execute, the path ``corral run`` takes,
into a scratch folder that is removed afterwards: the record keeps the summary (verdict included).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
import tempfile
import time
from pathlib import Path

from protocol.scenario import Scenario, ScenarioError

__all__ = ["make_task", "refused_record", "run_cell", "run_cell_in_thread", "row", "TIMING_COLUMNS"]

TIMING_COLUMNS = ("wall_s", "rtf", "started_at", "cell_wall_s", "worker")
"""Columns that say when, where and how fast a cell ran: the only ones two runs of a sweep differ in."""


def _head(cell) -> dict:
    return {"cell": cell.id, "index": cell.index, "params": dict(cell.params), "seed": cell.seed}


def refused_record(cell, reason: str) -> dict:
    """A cell whose scenario the validator refused: a result (stored, never re-run), not a crash."""
    return {**_head(cell), "status": "refused", "error": reason, "summary": None}


def make_task(cell, base: Scenario, *, engine: str, scenario_file: str) -> tuple[dict | None, dict | None]:
    """(task, None) for a cell to run, or (None, its refused record)."""
    try:
        sc = base.replace(**dict(cell.params))
    except ScenarioError as err:
        return None, refused_record(cell, str(err))
    return {**_head(cell), "engine": engine, "scenario_file": scenario_file, "scenario": sc}, None


def run_cell(task: dict) -> dict:
    """Run one task; returns its record. ``interrupted`` is set when a stop signal cut the run short:
    a stop is not an outcome of the cell, so the driver does not store it (a resume runs it again)."""
    from launch.bench.teams import write_scenario
    from launch.run import execute
    from protocol.plumbing.lifetime import Interrupted

    started, t0 = _dt.datetime.now(_dt.timezone.utc), time.perf_counter()
    record = {k: task[k] for k in ("cell", "index", "params", "seed")}
    summary, interrupted = None, False
    with tempfile.TemporaryDirectory(prefix="corral-sweep-") as tmp:
        path = write_scenario(task["scenario"], Path(tmp) / "scenario.toml")
        try:
            _, _, summary = execute(command="run", scenario=str(path), engine=task["engine"], seed=task["seed"],
                                    out=Path(tmp) / task["cell"], quiet=True)
            summary["scenario_file"] = task["scenario_file"]  # not the scratch copy's path
            status, error = summary["status"], summary.get("error")
            interrupted = str(error).startswith(Interrupted.__name__)
        except ScenarioError as err:  # refused by the run's own checks (e.g. followers that cannot be placed)
            status, error = "refused", str(err)
        except Interrupted as err:
            status, error, interrupted = "failed", str(err), True
        except Exception as err:  # noqa: BLE001 - a cell that crashes is a result of the sweep, not its end
            status, error = "failed", f"{type(err).__name__}: {err}"
    record.update(status=status, error=error, summary=summary, started_at=started.isoformat(timespec="milliseconds"),
                  cell_wall_s=time.perf_counter() - t0, worker=f"{socket.gethostname()}:{os.getpid()}")
    if interrupted:
        record["interrupted"] = True
    return record


def run_cell_in_thread(task: dict) -> dict:
    """:func:`run_cell` off the main thread, for local pool workers: there the run installs no signal
    handlers, so SIGTERM (the driver's stop, or the kernel's when the driver dies) ends the worker at once."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as one:
        return one.submit(run_cell, task).result()


def _scalar(v):
    return v if v is None or isinstance(v, (str, int, float, bool)) else json.dumps(v, sort_keys=True)


def row(cell, record: dict | None) -> dict:
    """One row of the table: the cell, its parameters (a column per dotted field), seed, status, every
    summary field (nested ones as JSON text), each claim's pass as ``verdict.<claim>``, and the timings."""
    out = {"cell": cell.id, "index": cell.index, **{f: _scalar(v) for f, v in cell.params}, "seed": cell.seed,
           "status": "pending" if record is None else record["status"],
           "error": None if record is None else record.get("error")}
    record = record or {}
    for key, value in (record.get("summary") or {}).items():
        if key == "verdict":
            out.update({f"verdict.{claim}": c.get("pass") for claim, c in value.items()})
        elif key not in out:
            out[key] = _scalar(value)
    for key in TIMING_COLUMNS:
        if key in record:
            out[key] = record[key]
    return out
