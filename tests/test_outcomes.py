"""Honest outcomes (issue 17): the verdict, outputs that survive a killed or signalled run, and a
one-line refusal (exit 2, no traceback, nothing written) for every bad input.

Processes are really spawned, signalled and killed; every wait is on a condition (a checkpoint's
sim time, a log line, an exit), bounded in time; nothing asserts speed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from launch.analysis.figures import load_run
from launch.analysis.metrics import Recorder
from launch.analysis.outputs import STREAM, RunWriter, read_series_stream
from launch.analysis.verdict import EXIT_CODES
from launch.run import MAX_STEPS, check_run, execute
from protocol.scenario import ScenarioError, load_scenario
from tests.test_runtime import PY, ROOT, _env, _finish, _wait_for

PATH_GRAPH = [[2], [1, 3], [2, 4], [3, 5], [4]]  # G^f = the path 1-2-3-4-5: Diam 4


def _corral(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "launch.cli", *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _checkpoint_t(out: Path) -> float:
    """The sim time of the summary.json on disk (a checkpoint while the run goes), -1 if none yet."""
    try:
        return float(json.loads((out / "summary.json").read_text()).get("duration_s") or 0.0)
    except (OSError, ValueError):
        return -1.0


def _log(out: Path) -> str:
    try:
        return (out / "run.log").read_text()
    except FileNotFoundError:
        return ""


def _server_time(out: Path) -> float:
    times = re.findall(r"^\[server\] @progress ([0-9.]+)", _log(out), re.M)
    return float(times[-1]) if times else -1.0


def _pids(out: Path) -> dict[str, int]:
    return {role: int(pid) for role, pid in re.findall(r"^\[(\w+)\] up: pid (\d+)", _log(out), re.M)}


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _report_covers(out: Path, cwd: Path, t_min: float) -> dict:
    """`corral report OUT` reads the run (finished or partial) and its series reach t_min; the summary."""
    r = subprocess.run([PY, "-m", "launch.cli", "report", str(out), "--no-figures"], cwd=cwd, env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-2000:]
    ts, summary = load_run(out)
    assert ts["t"][0] == 0.0 and ts["t"][-1] >= t_min, ts["t"][-1:]
    assert np.all(np.diff(ts["t"]) > 0) and ts["positions"].shape == (len(ts["t"]), 5, 3)
    m = re.search(r"^series +(\d+) samples, t = 0 \.\. ([0-9.]+) s", r.stdout, re.M)
    assert m and float(m.group(2)) == pytest.approx(ts["t"][-1]), r.stdout
    return summary


# ---- the verdict ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_path_graph_ends_degraded_naming_the_claims_it_fails(tmp_path):
    """Issue 17's case: the estimate error stays above Theorem 1's bound over the tail, funnels are
    breached and |u| passes what eq. (10) gives inside its funnel; the run completes: degraded."""
    path = tmp_path / "path.toml"
    text = (ROOT / "scenarios" / "paper-tuned.toml").read_text()
    text, n = re.subn(r"^follower_neighbors = .*$", f"follower_neighbors = {PATH_GRAPH}", text, flags=re.M)
    assert n == 1
    path.write_text(text.replace('name = "paper-tuned"', 'name = "path-graph"'))
    with pytest.raises(ScenarioError, match=r"^cyber.rho_inf: on this G\^f the sampled eq. \(2\) holds an edge at 1.8"):
        load_scenario(path)  # the validator says so before the run (docs/discretization.md); run it anyway:
    path.write_text(path.read_text() + '\n[validation]\naccept = ["sampled_consensus_gap"]\n')
    code, out, s = execute(command="run", scenario=str(path), engine="inprocess", out=tmp_path / "o")
    assert code == EXIT_CODES["degraded"] and s["status"] == "degraded" and s["error"] is None
    v = s["verdict"]
    assert {k for k, c in v.items() if c["pass"] is not True} == {"estimate_error", "funnels", "inputs"}
    assert v["estimate_error"]["theorem1_bound_m"] == pytest.approx(np.sqrt(3) / 2 * 0.01 * 4)
    assert v["estimate_error"]["estimate_error_tail_m"] > v["estimate_error"]["theorem1_bound_m"]
    assert v["funnels"]["consensus_breaches"] > 0 and v["funnels"]["velocity_breaches"] > 0
    assert v["inputs"]["peak_accel_mps2"] > v["inputs"]["limit_mps2"] == pytest.approx(10 * np.log(1e6))
    assert v["collision_free"]["pass"] and v["contained"]["pass"]
    assert json.loads((out / "summary.json").read_text())["verdict"] == json.loads(json.dumps(v))


def test_a_metric_with_no_samples_is_null_with_its_reason():
    sc = load_scenario("paper-tuned")
    rec = Recorder(sc, engine="test", seed=0, steps=sc.steps, dt=sc.dt)
    empty = rec.summary(wall_s=0.0, counters={})
    for key in ("min_distance_m", "estimate_error_tail_m", "peak_accel_mps2", "consensus_breaches"):
        assert empty[key] is None and empty["why_null"][key], key
    lead = np.eye(4, 3) * 3.0
    for k in range(100):  # the first 0.1 s: no sample in the tail (t >= 10 s)
        rec.record(k, k * sc.dt, np.zeros((5, 3)) + np.arange(5)[:, None], lead, estimates=np.zeros((5, 3)),
                   target=np.zeros(3), accel=np.ones((5, 3)))
    s = rec.summary(wall_s=1.0, counters={"consensus_breaches": 0, "distance_breaches": 0, "velocity_breaches": 0})
    assert s["estimate_error_tail_m"] is None
    assert s["why_null"] == {"estimate_error_tail_m": "no sample in the tail (t >= 10 s): the run stopped at t = 0.099 s"}
    assert s["peak_accel_mps2"] == pytest.approx(np.sqrt(3)) and s["consensus_breaches"] == 0


# ---- outputs as the run goes ----------------------------------------------------------------------
def test_the_stream_keeps_every_whole_batch_of_a_writer_killed_mid_write(tmp_path):
    sc = load_scenario("paper-tuned")
    rec = Recorder(sc, engine="test", seed=0, steps=sc.steps, dt=sc.dt)
    writer = RunWriter(tmp_path, rec)
    rng = np.random.default_rng(1)
    for k in range(3000):
        rec.record(k, k * sc.dt, rng.normal(size=(5, 3)), rng.normal(size=(4, 3)), accel=rng.normal(size=(5, 3)))
    writer.close()  # what was queued is written; the last 3000 - 5 * 512 samples are not flushed yet
    whole = read_series_stream(tmp_path / STREAM)
    every = rec.record_every
    assert len(whole["t"]) == len(range(0, 5 * 512, every))
    full = rec.timeseries()
    for key, a in whole.items():
        np.testing.assert_array_equal(a, full[key][:len(a)])
    # cut the file inside its last batch, as a SIGKILL during a write leaves it
    with pa.OSFile(str(tmp_path / STREAM), "rb") as f:
        reader = pa.ipc.open_stream(f)
        sizes = [b.num_rows for b in reader]
    data = (tmp_path / STREAM).read_bytes()
    (tmp_path / STREAM).write_bytes(data[:-200])
    cut = read_series_stream(tmp_path / STREAM)
    assert len(cut["t"]) == sum(sizes[:-1]) and cut["positions"].shape == (sum(sizes[:-1]), 5, 3)
    ckpt = json.loads((tmp_path / "summary.json").read_text())
    assert ckpt["status"] == "failed" and ckpt["error"].startswith("unfinished") and ckpt["samples"] == 5 * 512


@pytest.mark.parametrize("signals", [("SIGTERM",), ("SIGINT", "SIGINT"), ("SIGHUP",), ("SIGKILL",)],
                         ids=lambda s: "+".join(s))
@pytest.mark.slow
def test_a_signalled_inprocess_run_keeps_its_data(tmp_path, signals):
    """SIGTERM, SIGHUP and Ctrl-C twice (20 ms apart) at half of a 10 s run: the run stops, saves
    everything, exits 3 with no traceback. SIGKILL: the stream and the last checkpoint remain."""
    out = tmp_path / "o"
    proc = _corral(["run", "--engine", "inprocess", "--duration", "10", "--out", str(out), "--quiet",
                    "--rerun", "off", "--no-figures"], tmp_path)
    _wait_for(lambda: _checkpoint_t(out) >= 5.0, 240, "the run's checkpoint to pass t = 5 s")
    for i, name in enumerate(signals):
        if i:
            time.sleep(0.02)
        proc.send_signal(getattr(signal, name))
    code, _, stderr = _finish(proc, 120)
    assert "Traceback" not in stderr, stderr[-3000:]
    if signals == ("SIGKILL",):
        assert code == -signal.SIGKILL and not (out / "timeseries.npz").exists()
        summary = _report_covers(out, tmp_path, 4.0)
        assert summary["status"] == "failed" and summary["error"].startswith("unfinished: this is the checkpoint")
        return
    assert code == EXIT_CODES["failed"]
    assert stderr.startswith(f"corral: run failed: Interrupted: {signals[0]} received at t = ")
    summary = _report_covers(out, tmp_path, 5.0)
    assert summary["status"] == "failed" and f"{signals[0]} received" in summary["error"]
    assert (out / "timeseries.npz").exists() and not (out / STREAM).exists()  # finished format


def _launch(out: Path, cwd: Path, *, duration: float, extra: tuple = ()) -> subprocess.Popen:
    return _corral(["run", "--engine", "processes", "--duration", str(duration), "--out", str(out), "--quiet",
                    "--rerun", "off", "--no-figures", "--scheduling", "normal", *extra], cwd)


@pytest.mark.slow
def test_kill_9_of_the_sim_server_halfway_leaves_the_data_readable(tmp_path):
    out = tmp_path / "o"
    proc = _launch(out, tmp_path, duration=10.0)
    _wait_for(lambda: _server_time(out) >= 5.0, 300, "the server to pass t = 5 s")
    pids = _pids(out)
    os.kill(pids["server"], signal.SIGKILL)
    code, _, stderr = _finish(proc, 120)
    assert code == EXIT_CODES["failed"] and "Traceback" not in stderr, stderr[-3000:]
    summary = _report_covers(out, tmp_path, 4.0)
    assert summary["status"] == "failed"
    assert summary["error"].startswith(f"the sim server (pid {pids['server']}) was killed by SIGKILL without its "
                                       "final summary at t = "), summary["error"]
    assert summary["exit_codes"]["server"] == -signal.SIGKILL
    _wait_for(lambda: all(_gone(p) for p in pids.values()), 30, "every process to be gone")


@pytest.mark.slow
def test_sigterm_to_the_launcher_halfway_saves_the_run(tmp_path):
    out = tmp_path / "o"
    proc = _launch(out, tmp_path, duration=10.0)
    _wait_for(lambda: _server_time(out) >= 5.0, 300, "the server to pass t = 5 s")
    pids = _pids(out)
    proc.send_signal(signal.SIGTERM)
    code, _, stderr = _finish(proc, 120)
    assert code == EXIT_CODES["failed"] and "Traceback" not in stderr, stderr[-3000:]
    summary = _report_covers(out, tmp_path, 5.0)
    assert summary["status"] == "failed"
    assert summary["error"].startswith("interrupted: the launcher got SIGTERM; the sim server: SIGTERM received")
    assert (out / "timeseries.npz").exists()
    assert all(_gone(p) for p in pids.values())


@pytest.mark.slow
def test_kill_9_of_the_launcher_leaves_the_run_saved_by_its_server(tmp_path):
    """The kernel sends every child SIGTERM when the launcher dies (PR_SET_PDEATHSIG): the server saves."""
    out = tmp_path / "o"
    proc = _launch(out, tmp_path, duration=10.0)
    _wait_for(lambda: _server_time(out) >= 2.0, 300, "the server to pass t = 2 s")
    pids = _pids(out)
    proc.kill()
    proc.communicate(timeout=30)
    _wait_for(lambda: all(_gone(p) for p in pids.values()), 60, "every process to be gone")
    summary = _report_covers(out, tmp_path, 2.0)
    assert summary["status"] == "failed" and "checkpoint_pid" not in summary  # the server's final summary
    assert summary["error"].startswith(f"the launcher (pid {proc.pid}) died; "), summary["error"]
    assert (out / "timeseries.npz").exists()


@pytest.mark.slow
def test_a_stopped_sim_server_is_detected_within_the_stall_timeout(tmp_path):
    out = tmp_path / "o"
    proc = _launch(out, tmp_path, duration=20.0, extra=("--stall-timeout", "2"))
    _wait_for(lambda: _server_time(out) >= 0.5, 300, "the run to be under way")
    pids = _pids(out)
    os.kill(pids["server"], signal.SIGSTOP)
    code, _, stderr = _finish(proc, 120)
    assert code == EXIT_CODES["failed"] and "Traceback" not in stderr, stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert re.match(rf"the sim server \(pid {pids['server']}\) gave no sign of life for [0-9.]+ s "
                    r"\(stall timeout 2 s\): it is stopped \(SIGSTOP\); the run was stopped", summary["error"]), \
        summary["error"]
    assert summary["status"] == "failed" and summary["steps"] > 0
    assert all(_gone(p) for p in pids.values())


@pytest.mark.slow
def test_ctrl_c_during_start_up_stops_cleanly(tmp_path):
    """Issue 17's case: Ctrl-C while the launcher starts its processes (KeyError traceback before)."""
    out = tmp_path / "o"
    proc = _launch(out, tmp_path, duration=5.0)
    _wait_for(lambda: (out / "run.log").exists(), 120, "the launcher to start its processes")
    proc.send_signal(signal.SIGINT)
    code, _, stderr = _finish(proc, 120)
    assert code == EXIT_CODES["failed"] and "Traceback" not in stderr, stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["error"].startswith("interrupted: the launcher got SIGINT")
    assert summary["estimate_error_tail_m"] is None and summary["why_null"]["estimate_error_tail_m"]
    assert all(_gone(p) for p in _pids(out).values())


# ---- every bad input: exit 2, one line naming the field or flag, nothing written ----------------
def _scenario(tmp_path: Path, **fields) -> str:
    """paper-tuned with ``key = value`` lines replaced (TOML values as text)."""
    text = (ROOT / "scenarios" / "paper-tuned.toml").read_text()
    for key, value in fields.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return str(path)


BAD_INPUTS = {
    # case: (arguments given the tmp folder, the message's first line starts with)
    "binary scenario": (lambda d: ["--scenario", _binary(d)], "corral: refused: scenario {d}/bin.toml: not UTF-8 text"),
    "a folder as scenario": (lambda d: ["--scenario", str(d)], "corral: refused: scenario {d}: is a folder"),
    "followers that cannot be placed": (lambda d: ["--scenario", _scenario(d, start_clearance_m="100.0")],
                                        "corral: refused: followers.start_clearance_m: two followers cannot start"),
    "followers the sampler cannot place": (lambda d: ["--scenario", _scenario(d, start_clearance_m="8.0")],
                                           "corral: refused: followers.start_box_m: could not place 5 followers"),
    "--out naming a file": (lambda d: ["--out", _file(d)], "corral: refused: --out {d}/afile: exists and is not a folder"),
    "--seed -1": (lambda d: ["--seed", "-1"], "corral run: argument --seed: -1 is not a seed (an integer >= 0)"),
    "a 300-character name": (lambda d: ["--scenario", _scenario(d, name='"' + "x" * 300 + '"')],
                             "corral: refused: name: 'xxxxxxxx"),
    "a name with a space": (lambda d: ["--scenario", _scenario(d, name='"my run"')],
                            "corral: refused: name: 'my run' must be 1-40 of A-Z a-z 0-9 _ . -"),
    "a name leaving the runs folder": (lambda d: ["--scenario", _scenario(d, name='"../../../outside"')],
                                       "corral: refused: name: '../../../outside' must be"),
    "a degenerate hull": (lambda d: ["--scenario", _scenario(d, edge_m="1e-12")],
                          "corral: refused: leaders.edge_m: the hull's inradius 2.04e-13 m"),
    "a tiny hull": (lambda d: ["--scenario", _scenario(d, edge_m="1.5")],
                    "corral: refused: leaders.edge_m: the hull's inradius 0.306 m (edge 1.5 m) must exceed 2R = 0.4 m"),
    "control_rate_hz = 1": (lambda d: ["--scenario", _scenario(d, control_rate_hz="1.0", record_rate_hz="1.0")],
                            "corral: refused: run.control_rate_hz: 1 Hz cannot hold the funnels; the sampled loop "
                            "needs more than 200 Hz"),
    "control_rate_hz = 1e9": (lambda d: ["--scenario", _scenario(d, control_rate_hz="1e9")],
                              "corral: refused: run.duration_s x run.control_rate_hz: 20 s at 1e+09 Hz is 2e+10 steps"),
    "--duration 1e6": (lambda d: ["--duration", "1e6"], "corral: refused: run.duration_s x run.control_rate_hz: "
                                                        "1e+06 s at 1000 Hz is 1e+09 steps, over 1e+07 (pass --force"),
    "--stall-timeout 0": (lambda d: ["--stall-timeout", "0"], "corral run: argument --stall-timeout: 0 s: must be finite"),
    "--stall-timeout -1": (lambda d: ["--stall-timeout", "-1"], "corral run: argument --stall-timeout: -1 s: must be"),
    "--stall-timeout nan": (lambda d: ["--stall-timeout", "nan"], "corral run: argument --stall-timeout: nan s: must be"),
}


def _binary(d: Path) -> str:
    (d / "bin.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe\x00")
    return str(d / "bin.toml")


def _file(d: Path) -> str:
    (d / "afile").write_text("mine\n")
    return str(d / "afile")


@pytest.mark.slow
@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_a_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, case):
    work = tmp_path / "work" / "a" / "b"
    work.mkdir(parents=True)
    args, first = BAD_INPUTS[case]
    given = args(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    r = subprocess.run([PY, "-m", "launch.cli", "run", *given, "--engine", "inprocess", "--quiet"], cwd=work,
                       env=_env(), capture_output=True, text=True, timeout=180)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith(first.format(d=tmp_path)), lines[0]
    assert r.stdout == ""
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # nothing written, anywhere
    if case == "--out naming a file":
        assert (tmp_path / "afile").read_text() == "mine\n"


def test_force_runs_past_the_step_limit():
    sc = load_scenario("paper-tuned", duration_s=2 * MAX_STEPS / 1000.0)
    with pytest.raises(ScenarioError, match=r"pass --force"):
        check_run(sc, seed=1, out=None)
    check_run(sc, seed=1, out=None, force=True)
