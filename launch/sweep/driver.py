"""``corral sweep SPEC.toml --out DIR``: the cells run on local workers or a Dask cluster, a file per
finished cell, then the table and the figures (docs/sweep.md).

    OUT/sweep.json        the SPEC as read and its digest: a resume with another SPEC is refused
    OUT/cells/<id>.json   one per finished cell, written atomically when it finishes (the resume point)
    OUT/sweep.log         one line per invocation and per finished cell, appended
    OUT/sweep.parquet     the table (and OUT/sweep.csv), rebuilt from the cell files at every end
    OUT/sweep.md          the cells grouped by the heatmap's axes: what they measured, which claims failed
    OUT/figures/          distributions.png, breaches.png

Exit codes: 0 every cell has its result (whatever the cells' verdicts: they are in the table), 2 a
refused SPEC, flag or --out, 3 stopped by a signal or cells that could not be run (run it again to resume).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as _dt
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path

from protocol.plumbing import flags
from launch.analysis.outputs import write_json_atomic
from launch.analysis.verdict import EXIT_CODES
from launch.sweep.cell import make_task, row, run_cell, run_cell_in_thread
from launch.sweep.spec import Cell, load_spec, make_cells, spec_digest
from protocol.plumbing.lifetime import StopSignals
from protocol.scenario import ScenarioError

__all__ = ["main", "sweep", "read_records", "write_table", "POLL_S"]

POLL_S = 0.25
"""How often the driver looks for a stop signal while cells run [s]."""

_STATUSES = ("ok", "degraded", "failed", "refused")


class _Stopped(Exception):
    pass


def _log(out: Path, line: str) -> None:
    stamp = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
    with open(out / "sweep.log", "a", encoding="utf-8") as f:
        f.write(f"{stamp} {line}\n")


def _claim_out(out: Path, spec_file: Path, spec, digest: str, n_cells: int) -> None:
    """Make OUT for this SPEC, or check that OUT holds a sweep of this very SPEC (to resume it)."""
    meta = out / "sweep.json"
    if out.exists() and not out.is_dir():
        raise ScenarioError(f"--out {out}: exists and is not a folder")
    if meta.exists():
        try:
            held = json.loads(meta.read_text()).get("spec_digest")
        except (OSError, ValueError, AttributeError):
            raise ScenarioError(f"--out {out}: {meta.name} is unreadable: not a sweep folder?") from None
        if held != digest:
            raise ScenarioError(f"--out {out}: holds a sweep of another SPEC or base scenario "
                                f"(digest {str(held)[:12]} != {digest[:12]}): use another --out")
        return
    if out.is_dir() and any(out.iterdir()):
        raise ScenarioError(f"--out {out}: a folder with files in it and no {meta.name}: not a sweep to resume")
    try:
        (out / "cells").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ScenarioError(f"--out {out}: cannot make this folder: {err.strerror}") from None
    write_json_atomic(meta, {"schema": "corral.sweep-out/1", "spec_digest": digest, "spec_file": str(spec_file),
                             "cells": n_cells, "spec": spec.model_dump(by_alias=True)})


def _of_cell(rec, cell: Cell) -> bool:
    """A cell file as the driver writes it, of this cell (the file is input: check it before use)."""
    if not (isinstance(rec, dict) and rec.get("cell") == cell.id and rec.get("status") in _STATUSES):
        return False
    summary = rec.get("summary")
    return (rec.get("seed") == cell.seed and rec.get("params") == json.loads(json.dumps(dict(cell.params)))
            and (summary is None or isinstance(summary, dict) and isinstance(summary.get("verdict", {}), dict)
                 and all(isinstance(c, dict) for c in summary.get("verdict", {}).values())))


def read_records(out: Path, cells: list[Cell]) -> tuple[dict[str, dict], int]:
    """({cell id: record} of the finished cells in OUT/cells/, files unreadable or not of their cell)."""
    records, bad = {}, 0
    for cell in cells:
        path = out / "cells" / f"{cell.id}.json"
        if not path.exists():
            continue
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            rec = None
        if _of_cell(rec, cell):
            records[cell.id] = rec
        else:
            bad += 1  # run again: its record is rewritten whole
    return records, bad


def _column(values: list):
    import pyarrow as pa

    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError):  # mixed kinds: one text column
        return pa.array([None if v is None else json.dumps(v) for v in values], type=pa.string())


def write_table(out: Path, cells: list[Cell], records: dict[str, dict]) -> list[dict]:
    """OUT/sweep.parquet and OUT/sweep.csv, a row per cell in the SPEC's order (status ``pending``
    for a cell with no result yet); returns the rows."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    rows = [row(c, records.get(c.id)) for c in cells]
    names = list(dict.fromkeys(k for r in rows for k in r))
    table = pa.table({k: _column([r.get(k) for r in rows]) for k in names})
    for path, write in ((out / "sweep.parquet", pq.write_table), (out / "sweep.csv", pacsv.write_csv)):
        tmp = path.with_name(f".{path.name}.tmp")
        write(table, tmp)
        os.replace(tmp, path)
    return rows


def _results(tasks, *, jobs: int, cluster: str | None, stop: StopSignals):
    """Yield (task, record or the exception that lost it) as cells finish; _Stopped on a stop signal.

    ``tasks``: an iterator, drawn from as workers free up (a window of twice the workers in flight),
    so a large sweep holds few scenarios in memory and a stop has few cells to cancel."""
    if jobs == 1 and cluster is None:
        for task in tasks:
            if stop.received:
                raise _Stopped
            yield task, run_cell(task)  # a signal here ends the run early: its record says interrupted
        return
    if cluster is not None:
        from distributed import Client

        try:
            client = Client(cluster, timeout="20s")
        except (OSError, TimeoutError, ValueError) as err:
            raise ScenarioError(f"--cluster {cluster}: cannot reach the scheduler: {err}") from None
        pool, fn = client.get_executor(pure=False), run_cell
        window = max(8, 2 * sum(client.nthreads().values()))
    else:
        import multiprocessing as mp

        pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                      initializer=_worker_init, initargs=(os.getpid(),))
        fn, client, window = run_cell_in_thread, None, 2 * jobs
    futures: dict = {}
    try:
        while True:
            while len(futures) < window and (task := next(tasks, None)) is not None:
                futures[pool.submit(fn, task)] = task
            if not futures:
                return
            if stop.received:
                raise _Stopped
            done, _ = cf.wait(futures, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
            for f in done:
                task = futures.pop(f)
                try:
                    result = f.result()
                except Exception as err:  # noqa: BLE001 - a lost worker: the cell stays pending
                    result = err
                yield task, result
    finally:
        _close(pool, client, list(futures))


def _close(pool, client, futures) -> None:
    for f in futures:
        f.cancel()
    if client is not None:
        pool.shutdown(wait=False)  # cancels what still runs on the cluster
        client.close()
        return
    # Python 3.11's executor has no public way to end running workers (3.14: terminate_workers)
    for proc in list(getattr(pool, "_processes", {}).values()):
        if proc.is_alive():
            proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


def _worker_init(parent: int) -> None:
    import signal

    from protocol.plumbing.lifetime import die_with_parent

    die_with_parent(parent)  # a driver killed with SIGKILL leaves no worker behind
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle


def sweep(spec_file: Path, out: Path, *, jobs: int = 1, cluster: str | None = None, quiet: bool = True,
          figures: bool = True) -> tuple[int, dict]:
    """Run (or resume) the sweep of ``spec_file`` into ``out``; returns (exit code, report).

    Raises ScenarioError for a refused SPEC or --out (nothing run).
    """
    from tqdm import tqdm

    spec, base = load_spec(spec_file)
    cells = make_cells(spec)
    out = Path(out)
    _claim_out(out, Path(spec_file), spec, spec_digest(spec, base), len(cells))
    with StopSignals() as stop:
        records, bad = read_records(out, cells)
        todo = [c for c in cells if c.id not in records]
        backend = f"cluster {cluster}" if cluster else f"{jobs} local worker(s)"
        _log(out, f"start pid {os.getpid()}: {len(cells)} cells, {len(records)} done, {len(todo)} to run on {backend}"
             + (f" ({bad} unreadable cell files)" if bad else ""))
        bar = tqdm(total=len(cells), initial=len(records), unit="cell", dynamic_ncols=True,
                   disable=quiet or not sys.stderr.isatty())
        counts = Counter(r["status"] for r in records.values())

        def keep(record: dict) -> None:
            write_json_atomic(out / "cells" / f"{record['cell']}.json", record)
            records[record["cell"]] = record
            counts[record["status"]] += 1
            _log(out, f"done {record['cell']} {record['status']}")
            bar.update(1)
            bar.set_postfix_str(_counts(counts), refresh=False)

        def tasks():
            for cell in todo:
                task, refused = make_task(cell, base, engine=spec.engine, scenario_file=spec.scenario)
                if refused is None:
                    yield task
                else:
                    keep(refused)

        ran, lost, stopped = 0, [], None
        t0 = time.perf_counter()
        results = _results(tasks(), jobs=jobs, cluster=cluster, stop=stop)
        try:
            for task, result in results:
                if isinstance(result, BaseException):
                    lost.append(f"{task['cell']}: {type(result).__name__}: {result}")
                    continue
                if result.pop("interrupted", False):
                    raise _Stopped
                keep(result)
                ran += 1
        except _Stopped:
            stopped = stop.first or "a stop signal"
        finally:
            results.close()  # ends the workers still running
            bar.close()
        wall = time.perf_counter() - t0
        rows = write_table(out, cells, records)
    report = {"cells": len(cells), "done": len(records), "ran": ran, "wall_s": wall, "backend": backend,
              "cells_per_s": ran / wall if ran and wall > 0 else None, "lost": lost, "stopped": stopped,
              "counts": _counts(counts)}
    _log(out, f"end pid {os.getpid()}: ran {ran} in {wall:.1f} s, {len(records)} of {len(cells)} done"
         + (f", stopped by {stopped}" if stopped else "") + (f", {len(lost)} lost" if lost else ""))
    from launch.sweep.figures import sweep_figures, sweep_markdown

    (out / "sweep.md").write_text(sweep_markdown(rows, spec, base, command=f"corral sweep {spec_file} --out {out}"))
    if figures and rows:
        try:
            report["figures"] = [str(p) for p in sweep_figures(out, rows, spec, base)]
        except Exception as err:  # noqa: BLE001 - the figures are a view of the table, not the table
            report["figures_error"] = f"{type(err).__name__}: {err}"
    return (EXIT_CODES["ok"] if len(records) == len(cells) else EXIT_CODES["failed"]), report


def _counts(counts: Counter) -> str:
    return ", ".join(f"{counts[k]} {k}" for k in _STATUSES if counts[k])


def _parser() -> argparse.ArgumentParser:
    ap = flags.Parser(prog="corral sweep", description=__doc__.split("\n")[0])
    ap.add_argument("spec", type=Path, help="the SPEC (TOML; docs/sweep.md)")
    ap.add_argument("--out", type=Path, required=True, help="output folder; the same one again resumes the sweep")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=flags.workers, default=None,
                       help="local worker processes (default: the CPU count)")
    where.add_argument("--cluster", default=None, metavar="ADDRESS",
                       help="a Dask scheduler, e.g. tcp://10.0.0.5:8786 (its workers need corral installed)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--no-figures", action="store_true", help="skip OUT/figures/")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        code, rep = sweep(args.spec, args.out, jobs=args.jobs or os.cpu_count() or 1, cluster=args.cluster,
                          quiet=args.quiet, figures=not args.no_figures)
    except ScenarioError as err:
        print(f"corral sweep: refused: {err}", file=sys.stderr)
        return EXIT_CODES["refused"]
    rate = f" ({rep['cells_per_s']:.3g} cells/s)" if rep["cells_per_s"] else ""
    print(f"sweep: {rep['done']} of {rep['cells']} cells done ({rep['counts'] or 'none'}); this run: "
          f"{rep['ran']} in {rep['wall_s']:.1f} s{rate} on {rep['backend']}")
    print(f"table: {args.out / 'sweep.parquet'} (and sweep.csv)")
    if rep.get("figures"):
        print(f"figures: {args.out / 'figures'}/")
    if rep.get("figures_error"):
        print(f"warning: figures: {rep['figures_error']}", file=sys.stderr)
    for line in rep["lost"]:
        print(f"corral sweep: lost (left pending): {line}", file=sys.stderr)
    if rep["stopped"]:
        print(f"corral sweep: stopped by {rep['stopped']}: run the same command again to resume", file=sys.stderr)
    return code
