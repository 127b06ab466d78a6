"""corral sweep: the SPEC and its refusals, cells that run what they claim, refused cells as results,
resuming after a kill, the Dask cluster's table against the local workers' (docs/sweep.md)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from launch.analysis.metrics import SUMMARY_KEYS
from launch.bench.teams import write_scenario
from launch.run import execute
from launch.sweep import main, sweep
from launch.sweep.cell import TIMING_COLUMNS
from launch.sweep.figures import breached
from launch.sweep.spec import MAX_CELLS, load_spec, make_cells
from protocol.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SHORT_S = 0.3  # simulated seconds per cell: a few hundred ms of wall each


def _spec(tmp_path: Path, body: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text('schema = "corral.sweep/1"\nscenario = "paper-tuned"\n' + body)
    return path


def _table(out: Path):
    """The table without the columns that say when and where a cell ran."""
    t = pq.read_table(out / "sweep.parquet")
    return t.drop_columns([c for c in TIMING_COLUMNS if c in t.column_names])


def _done_lines(out: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for line in (out / "sweep.log").read_text().splitlines():
        parts = line.split()
        if parts[1] == "done":
            counts[parts[2]] = counts.get(parts[2], 0) + 1
    return counts


@pytest.mark.parametrize("body, field", [
    ('seeds = [1]\nseedz = 3\n', "seedz: unknown key"),
    ('seeds = [1]\nengine = "warp"\n', "engine: 'warp' is not one of"),
    ('seeds = [1, 1]\n', "seeds: a seed is repeated"),
    ('seeds = []\n', "seeds"),
    ('seeds = [-1]\n', "seeds"),
    ('seeds = {first = 5, last = 2}\n', "last = 2 is below first = 5"),
    ('seeds = [1]\nduration_s = -1.0\n', "duration_s"),
    ('seeds = [1]\nduration_s = nan\n', "duration_s"),
    ('seeds = [1]\n[grid]\n"cyber.kr" = [1.0]\n', "grid.cyber.kr: no such field"),
    ('seeds = [1]\n[grid]\n"cyber.k_r" = [1.0, 1.0]\n', "grid.cyber.k_r: a value is repeated"),
    ('seeds = [1]\n[grid]\n"cyber.k_r" = []\n', "grid.cyber.k_r"),
    ('seeds = [1]\n[grid]\n"seed" = [1, 2]\n', "grid.seed: not sweepable"),
    ('seeds = [1]\nduration_s = 1.0\n[grid]\n"run.duration_s" = [1.0, 2.0]\n', "grid.run.duration_s: also set"),
    ('seeds = [1]\n[sample]\ncells = 2\nseed = 1\n[sample.ranges]\n"cyber.k_r" = {low = 3.0, high = 1.0}\n',
     "sample.ranges.cyber.k_r"),
    ('seeds = [1]\n[sample]\ncells = 2\nseed = 1\n[sample.ranges]\n"cyber.k_r" = {low = 1.0, high = 2.0, choices = [1]}\n',
     "sample.ranges.cyber.k_r"),
    ('seeds = [1]\n[sample]\ncells = 2\nseed = 1\n[sample.ranges]\n"cyber.nope" = {low = 1.0, high = 2.0}\n',
     "sample.ranges.cyber.nope: no such field"),
    ('seeds = [1]\n[grid]\n"cyber.k_r" = [1.5]\n[heatmap]\nrows = "cyber.k_r"\ncolumns = "team.followers"\n',
     "heatmap: 'team.followers' is neither"),
    (f'seeds = {{first = 0, last = {MAX_CELLS}}}\n', f"over {MAX_CELLS}"),
    ('seeds = [1\n', "not valid TOML"),
])
def test_a_bad_spec_is_refused_with_one_line_naming_the_field(tmp_path, capsys, body, field):
    spec = _spec(tmp_path, body)
    assert main([str(spec), "--out", str(tmp_path / "out"), "--jobs", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and field in err, err
    assert not (tmp_path / "out").exists()  # refused before anything was made


def test_bad_flags_exit_2_naming_the_flag(tmp_path, capsys):
    with pytest.raises(SystemExit) as ex:
        main([str(tmp_path / "s.toml"), "--out", str(tmp_path), "--jobs", "0"])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--jobs" in err
    with pytest.raises(SystemExit):
        main([str(tmp_path / "s.toml"), "--out", str(tmp_path), "--jobs", "2", "--cluster", "tcp://127.0.0.1:1"])


def test_cells_are_the_grid_times_the_sample_times_the_seeds_and_the_draw_is_seeded(tmp_path):
    path = _spec(tmp_path, 'seeds = {first = 3, last = 5}\n[grid]\n"cyber.k_r" = [1.5, 2.0]\n'
                           '[sample]\ncells = 4\nseed = 7\n[sample.ranges]\n'
                           '"physical.k_v" = {low = 5.0, high = 15.0}\n"team.followers" = {low = 4, high = 6}\n'
                           '"cyber.k" = {low = 1.0, high = 100.0, log = true}\n'
                           '"physical.gamma" = {choices = [0.0, 2.0]}\n')
    spec, base = load_spec(path)
    cells = make_cells(spec)
    assert len(cells) == 2 * 4 * 3
    assert [c.seed for c in cells[:3]] == [3, 4, 5]
    assert len({c.id for c in cells}) == len(cells)
    for c in cells:
        p = dict(c.params)
        assert p["cyber.k_r"] in (1.5, 2.0)
        assert 5.0 <= p["physical.k_v"] <= 15.0 and isinstance(p["physical.k_v"], float)
        assert p["team.followers"] in (4, 5, 6) and isinstance(p["team.followers"], int)
        assert 1.0 <= p["cyber.k"] <= 100.0
        assert p["physical.gamma"] in (0.0, 2.0)
    assert [c.id for c in make_cells(load_spec(path)[0])] == [c.id for c in cells]  # same SPEC, same cells


@pytest.mark.slow
def test_a_cell_runs_what_it_claims_the_same_trajectory_as_corral_run(tmp_path):
    spec = _spec(tmp_path, f'duration_s = {SHORT_S}\nseeds = [2]\n[grid]\n"physical.k_v" = [10.0, 7.0]\n')
    code, rep = sweep(spec, tmp_path / "out", jobs=1, figures=False)
    assert code == 0 and rep["ran"] == 2
    rows = pq.read_table(tmp_path / "out" / "sweep.parquet").to_pylist()
    base = load_scenario("paper-tuned", duration_s=SHORT_S)
    for r in rows:
        sc = base.replace(**{"physical.k_v": r["physical.k_v"]})
        _, _, direct = execute(command="run", scenario=str(write_scenario(sc, tmp_path / "sc.toml")), seed=2,
                               out=tmp_path / f"direct-{r['index']}")
        assert r["trajectory_digest"] == direct["trajectory_digest"]
        assert r["status"] == direct["status"] and r["seed"] == 2 and r["engine"] == "inprocess"
    assert rows[0]["trajectory_digest"] != rows[1]["trajectory_digest"]  # the gain reached the run
    # k_v = 10 is paper-tuned itself: the same digest as `corral run --scenario paper-tuned`
    _, _, plain = execute(command="run", scenario="paper-tuned", seed=2, duration=SHORT_S, out=tmp_path / "plain")
    assert rows[0]["trajectory_digest"] == plain["trajectory_digest"]


@pytest.mark.slow
def test_the_table_has_every_summary_field_the_verdict_and_the_cell(tmp_path):
    spec = _spec(tmp_path, f'duration_s = {SHORT_S}\nseeds = [1]\n[grid]\n"physical.k_v" = [10.0, -1.0]\n')
    code, rep = sweep(spec, tmp_path / "out", jobs=1, figures=True)
    assert code == 0
    out = tmp_path / "out"
    t = pq.read_table(out / "sweep.parquet")
    cols = set(t.column_names)
    assert {"cell", "index", "physical.k_v", "seed", "status", "error"} <= cols
    assert set(SUMMARY_KEYS) - {"verdict"} <= cols
    claims = json.loads(next((out / "cells").glob("*.json")).read_text())
    run = [r for r in t.to_pylist() if r["status"] != "refused"][0]
    summary = json.loads((out / "cells" / f"{run['cell']}.json").read_text())["summary"]
    assert {f"verdict.{c}" for c in summary["verdict"]} <= cols
    for claim, c in summary["verdict"].items():
        assert run[f"verdict.{claim}"] == c["pass"]
    csv = pacsv.read_csv(out / "sweep.csv")
    assert csv.num_rows == t.num_rows == 2 and csv.column_names == t.column_names
    assert claims["cell"] in t.column("cell").to_pylist()
    md = (out / "sweep.md").read_text().splitlines()  # grouped by the one swept field
    assert any(ln.startswith("| -1 | 1 | 0 / 0 / 0 / 1 |") for ln in md), md
    assert any(ln.startswith(f"| 10 | 1 | {int(run['status'] == 'ok')} / {int(run['status'] == 'degraded')} / 0 / 0 |")
               for ln in md), md
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["breaches.png", "distributions.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in (out / "figures").iterdir())


def test_a_refused_cell_is_a_result_with_its_reason_and_is_not_run_again(tmp_path):
    spec = _spec(tmp_path, f'duration_s = {SHORT_S}\nseeds = [1]\n[grid]\n"physical.k_v" = [10.0, -1.0]\n'
                           '"team.radius_m" = [0.2, 5.0]\n')
    out = tmp_path / "out"
    code, rep = sweep(spec, out, jobs=1, figures=False)
    assert code == 0 and rep["done"] == 4
    rows = {(r["physical.k_v"], r["team.radius_m"]): r for r in pq.read_table(out / "sweep.parquet").to_pylist()}
    assert rows[(10.0, 0.2)]["status"] in ("ok", "degraded")
    for key in ((-1.0, 0.2), (-1.0, 5.0)):  # the validator's refusal, before any run
        assert rows[key]["status"] == "refused" and "physical.k_v" in rows[key]["error"]
    # R = 5 m passes the schema; the run's own check cannot place the followers: refused, by its field
    assert rows[(10.0, 5.0)]["status"] == "refused" and rows[(10.0, 5.0)]["trajectory_digest"] is None
    code, rep = sweep(spec, out, jobs=1, figures=False)
    assert code == 0 and rep["ran"] == 0
    assert set(_done_lines(out).values()) == {1}


def test_another_spec_into_the_same_out_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    first = _spec(tmp_path, 'duration_s = 0.05\nseeds = [1]\n', "a.toml")
    assert main([str(first), "--out", str(out), "--jobs", "1", "--quiet", "--no-figures"]) == 0
    other = _spec(tmp_path, 'duration_s = 0.05\nseeds = [2]\n', "b.toml")
    assert main([str(other), "--out", str(out), "--jobs", "1", "--quiet"]) == 2
    assert "holds a sweep of another SPEC" in capsys.readouterr().err


def test_breached_counts_collisions_and_every_funnel():
    clean = {"collisions": 0, "consensus_breaches": 0, "distance_breaches": 0, "velocity_breaches": 0}
    assert not breached(clean)
    for key in clean:
        assert breached({**clean, key: 1})


def test_the_committed_example_spec_loads():
    spec, base = load_spec(ROOT / "scenarios" / "sweeps" / "gains.toml")
    cells = make_cells(spec)
    assert base.name == "paper-tuned" and spec.engine == "inprocess"
    assert len(cells) == 3 * 4 and {dict(c.params)["physical.k_v"] for c in cells} == {4.0, 10.0, 20.0}


def _start(spec: Path, out: Path, jobs: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "launch.cli", "sweep", str(spec), "--out", str(out),
                             "--jobs", str(jobs)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for_cells(proc: subprocess.Popen, out: Path, n: int, bound_s: float = 300.0) -> None:
    deadline = time.monotonic() + bound_s
    while len(list((out / "cells").glob("*.json"))) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"fewer than {n} cells finished in {bound_s} s"
        time.sleep(0.05)


def _kill_and_resume(tmp_path: Path, *, jobs: int, sig: int) -> None:
    """Kill a sweep once 2 cells are in, restart it: finished cells untouched, the table as an uninterrupted run's."""
    spec = _spec(tmp_path, f'duration_s = {SHORT_S}\nseeds = {{first = 1, last = 8}}\n')
    out = tmp_path / "out"
    proc = _start(spec, out, jobs)
    _wait_for_cells(proc, out, 2)
    import psutil

    workers = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == (3 if sig == signal.SIGTERM else -signal.SIGKILL), err
    gone, alive = psutil.wait_procs(workers, timeout=60)
    assert not alive, f"workers left behind: {alive}"
    before = {p.name: p.read_bytes() for p in (out / "cells").glob("*.json")}
    assert 2 <= len(before) < 8, "the kill came after the sweep's end: nothing left to resume"
    proc = _start(spec, out, jobs)
    stdout, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert "%|" not in err  # no progress bar when stderr is not a terminal
    after = {p.name: p.read_bytes() for p in (out / "cells").glob("*.json")}
    assert len(after) == 8
    assert all(after[name] == data for name, data in before.items())  # finished cells were not run again
    assert set(_done_lines(out).values()) == {1}  # every cell finished once over both invocations
    starts = [ln for ln in (out / "sweep.log").read_text().splitlines() if " start " in ln]
    assert f"8 cells, {len(before)} done, {8 - len(before)} to run" in starts[-1]
    ref = tmp_path / "ref"
    assert sweep(spec, ref, jobs=1, figures=False)[0] == 0
    assert _table(out).equals(_table(ref))


@pytest.mark.slow
def test_a_sweep_killed_with_sigkill_resumes_without_rerunning_finished_cells(tmp_path):
    _kill_and_resume(tmp_path, jobs=1, sig=signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_parallel_sweep_killed_leaves_no_worker_and_resumes(tmp_path, sig):
    _kill_and_resume(tmp_path, jobs=2, sig=sig)


@pytest.mark.slow
def test_a_dask_cluster_gives_the_same_table_as_local_workers(tmp_path):
    from distributed import LocalCluster

    spec = _spec(tmp_path, f'duration_s = {SHORT_S}\nseeds = [1, 2]\n[grid]\n"physical.k_v" = [10.0, 8.0]\n')
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        code, rep = sweep(spec, tmp_path / "dask", cluster=cluster.scheduler_address, figures=False)
    assert code == 0 and rep["ran"] == 4
    assert sweep(spec, tmp_path / "jobs", jobs=2, figures=False)[0] == 0
    dask, jobs = _table(tmp_path / "dask"), _table(tmp_path / "jobs")
    assert dask.equals(jobs)
    assert len(set(dask.column("trajectory_digest").to_pylist())) == 4
    workers = {json.loads(p.read_text())["worker"] for p in (tmp_path / "dask" / "cells").glob("*.json")}
    assert all(w.split(":")[1] != str(os.getpid()) for w in workers)  # run on the cluster's processes


def test_a_cell_file_that_is_not_its_cells_is_run_again(tmp_path):
    spec = _spec(tmp_path, 'duration_s = 0.05\nseeds = [1, 2, 3]\n')
    out = tmp_path / "out"
    assert sweep(spec, out, jobs=1, figures=False)[0] == 0
    files = sorted((out / "cells").glob("*.json"))
    good = files[0].read_bytes()
    forged = json.loads(files[1].read_text())
    forged["seed"] += 10  # another cell's result under this cell's name
    files[1].write_text(json.dumps(forged))
    files[2].write_text('{"cell": ')  # truncated by hand (the driver writes whole files)
    code, rep = sweep(spec, out, jobs=1, figures=False)
    assert code == 0 and rep["ran"] == 2 and files[0].read_bytes() == good
    assert json.loads(files[1].read_text())["seed"] == forged["seed"] - 10
    assert "(2 unreadable cell files)" in (out / "sweep.log").read_text()


@pytest.mark.slow
def test_the_progress_bar_shows_an_eta_on_a_terminal_and_nothing_under_quiet(tmp_path):
    import fcntl
    import pty
    import struct
    import termios

    spec = _spec(tmp_path, 'duration_s = 0.05\nseeds = [1, 2, 3]\n')
    for quiet, out in ((False, tmp_path / "tty"), (True, tmp_path / "quiet")):
        leader, follower = pty.openpty()
        fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a terminal's size
        proc = subprocess.Popen([sys.executable, "-m", "launch.cli", "sweep", str(spec), "--out", str(out),
                                 "--jobs", "1"] + (["--quiet"] if quiet else []), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=follower)
        os.close(follower)
        seen = b""
        while True:  # until the child closes the terminal (bounded by its run: 3 cells of 50 ms)
            try:
                chunk = os.read(leader, 4096)
            except OSError:
                break
            if not chunk:
                break
            seen += chunk
        os.close(leader)
        assert proc.wait(timeout=120) == 0
        text = seen.decode(errors="replace")
        if quiet:
            assert "cell" not in text, text
        else:  # tqdm's line: n/total, elapsed<remaining (the ETA), the rate
            assert "3/3" in text and "<" in text and ("cell/s" in text or "s/cell" in text), text
