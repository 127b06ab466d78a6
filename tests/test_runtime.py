"""The distributed runtime: real processes over Zenoh on loopback, really spawned and really killed.

Every wait here is on a condition (a log line, a file, a process exit) and is
bounded in time; nothing asserts speed.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from launch.analysis.verdict import EXIT_CODES
from launch.engines.inprocess import run_inprocess
from protocol.keys import RunKeys, follower_name
from protocol.scenario import load_scenario
from protocol.plumbing.ports import free_loopback_endpoint
from protocol.plumbing.resources import STAGE_CPU_ENV

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
N = 5


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != STAGE_CPU_ENV}
    env["PYTHONPATH"] = str(ROOT)
    return {**env, **extra}


def _launch(out: Path, *, duration: float, run_id: str, scenario: str = "paper-tuned", seed: int = 1,
            extra: tuple = (), env: dict | None = None) -> subprocess.Popen:
    cmd = [PY, "-m", "launch.cli", "run", "--engine", "processes", "--scenario", scenario, "--seed", str(seed),
           "--duration", str(duration), "--out", str(out), "--quiet", "--run-id", run_id, *extra]
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(**(env or {})), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _log(out: Path) -> str:
    try:
        return (out / "run.log").read_text()
    except FileNotFoundError:
        return ""


def _pids(out: Path) -> dict[str, int]:
    return {role: int(pid) for role, pid in re.findall(r"^\[(\w+)\] up: pid (\d+)", _log(out), re.M)}


def _joined(out: Path) -> bool:
    return "all 5 followers joined" in _log(out)


def _sim_time(out: Path) -> float:
    """The latest sim time the server reported (its progress lines in run.log)."""
    times = re.findall(r"^\[server\] @progress ([0-9.]+)", _log(out), re.M)
    return float(times[-1]) if times else -1.0


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] == "Z"
    except FileNotFoundError:
        return True


def _policies(pid: int) -> dict[str, set[int]]:
    """Scheduling policy of each thread of ``pid``, by thread name: {"main": {policy}, "app-0": {...}, ...}."""
    out: dict[str, set[int]] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            name = "main" if int(tid) == pid else Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            out.setdefault(name, set()).add(os.sched_getscheduler(int(tid)))
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that just ended
    return out


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    try:
        o, e = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        o, e = proc.communicate()
        raise AssertionError(f"the launcher did not exit within {timeout} s:\n{e[-3000:]}")
    return proc.returncode, o, e


def test_processes_engine_matches_inprocess_bit_for_bit(tmp_path):
    """The processes engine's trajectory is the in-process one, with each follower timing the stages of its
    tick (CORRAL_STAGE_CPU=1): the timing changes no number, and each follower's report carries it."""
    from agents.runtime import STAGES

    out = tmp_path / "run"
    proc = _launch(out, duration=1.0, run_id="digest", env={STAGE_CPU_ENV: "1"})
    code, stdout, stderr = _finish(proc, 240)
    assert code == EXIT_CODES["degraded"], stderr[-3000:]  # 1 s: too short to be contained
    s = json.loads((out / "summary.json").read_text())
    assert s["engine"] == "processes" and s["status"] == "degraded" and s["collisions"] == 0
    assert s["verdict"]["no_refusals"]["pass"] and s["verdict"]["collision_free"]["pass"]
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": 1.0})
    rec, counters, _, err = run_inprocess(sc, seed=1)
    assert err is None
    assert s["trajectory_digest"] == rec.digest
    assert s["steps"] == sc.steps and s["distance_breaches"] == counters["distance_breaches"]
    # nothing refused anywhere; every process's end-of-run report read (protocol/reports.py)
    assert s["refused"] == {r: {} for r in ["server"] + [f"f{i}" for i in range(1, N + 1)]}
    assert s["report_errors"] == {} and s["process_errors"] == {}
    assert sorted(s["follower_cpu_s"]) == [f"f{i}" for i in range(1, N + 1)] and len(s["peak_rss_mib"]) == N + 1
    # every follower's mean main-thread CPU per step of each stage, in tick order, each positive and finite
    stages = s["follower_stage_cpu_us"]
    assert sorted(stages) == [f"f{i}" for i in range(1, N + 1)]
    for role, us in stages.items():
        assert list(us) == list(STAGES) and all(0.0 < v < math.inf for v in us.values()), (role, us)
        assert sum(us.values()) <= s["follower_cpu_s"][role] / (sc.steps + 1) * 1e6  # the main thread's part
    # 1 + N distinct OS processes, none of them this one, and none left behind
    pids = s["processes"]
    assert sorted(pids) == sorted(["server"] + [f"f{i}" for i in range(1, N + 1)])
    assert len(set(pids.values())) == N + 1 and os.getpid() not in pids.values()
    assert _pids(out) == pids  # each process reported its own pid: they really ran
    assert all(_gone(p) for p in pids.values())
    assert s["exit_codes"] == {r: 0 for r in pids}


@pytest.mark.slow
def test_a_killed_follower_stops_the_run_with_its_name(tmp_path):
    out = tmp_path / "run"
    proc = _launch(out, duration=20.0, run_id="kill")
    _wait_for(lambda: _sim_time(out) >= 0.25, 120, "the run to be under way")
    pids = _pids(out)
    # the default scheduling, "pinned" (protocol.plumbing.scheduling.SCHEDULING): every follower thread SCHED_BATCH,
    # and all of follower i's threads on the (i mod C)-th CPU; the server's Zenoh threads SCHED_BATCH, its
    # main thread (each step's serial section) SCHED_OTHER, and the server free to run anywhere
    cpus = sorted(os.sched_getaffinity(0))
    for role, pid in pids.items():
        pol = _policies(pid)
        zenoh_threads = set().union(*(p for name, p in pol.items() if name.startswith("app")))
        assert zenoh_threads == {os.SCHED_BATCH}, (role, pol)
        assert pol["main"] == {os.SCHED_OTHER if role == "server" else os.SCHED_BATCH}, (role, pol)
        placed = {frozenset(os.sched_getaffinity(int(t))) for t in os.listdir(f"/proc/{pid}/task")}
        if role == "server":
            assert frozenset(os.sched_getaffinity(pid)) == frozenset(cpus)
        else:
            assert placed == {frozenset({cpus[(int(role[1:]) - 1) % len(cpus)]})}, (role, placed)
    os.kill(pids["f3"], signal.SIGKILL)
    code, _, stderr = _finish(proc, 60)
    assert code == EXIT_CODES["failed"]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "f3" in s["error"] and "died" in s["error"]
    assert 0 < s["steps"] < 10_000  # the partial run is saved, and it never reached the tail (t >= 10 s):
    assert s["estimate_error_tail_m"] is None and "no sample in the tail" in s["why_null"]["estimate_error_tail_m"]
    assert s["verdict"]["estimate_error"]["pass"] is None
    assert (out / "timeseries.npz").stat().st_size > 0
    assert "f3" in stderr  # the launcher tells the user
    assert all(_gone(p) for p in pids.values()), "a process was left behind"


@pytest.mark.slow
def test_a_stopped_follower_is_detected_within_the_stall_timeout(tmp_path):
    out = tmp_path / "run"
    timeout = 1.0
    proc = _launch(out, duration=20.0, run_id="stall", extra=("--stall-timeout", str(timeout)))
    _wait_for(lambda: _joined(out), 120, "the followers to join")
    pids = _pids(out)
    os.kill(pids["f2"], signal.SIGSTOP)
    t_stop = time.monotonic()
    try:
        _wait_for(lambda: "[server] stopped:" in _log(out), 30, "the server to report the stall")
        detected = time.monotonic() - t_stop
        code, _, _ = _finish(proc, 60)
    finally:
        if not _gone(pids["f2"]):
            os.kill(pids["f2"], signal.SIGKILL)
    s = json.loads((out / "summary.json").read_text())
    assert code != 0 and s["status"] == "failed"
    assert "f2" in s["error"] and "stalled" in s["error"]
    assert detected < timeout + 2.0  # the stall timeout plus log forwarding, not the 10 s Zenoh lease
    assert all(_gone(p) for p in pids.values())


_INJECT = r"""
import sys, time, zenoh
from protocol.keys import RunKeys
from protocol.scenario import load_scenario
from protocol.transport import zenoh_config
from protocol.trust import Trust
from tests.mavlink_samples import bad_setpoints
keys = RunKeys(sys.argv[1])
samples = bad_setpoints(system=2)
valid = samples.pop("valid")
# f2's own identity (the run's, as a stolen key would be): the only one allowed to put on f2's setpoint key
trust = Trust.for_role(sys.argv[3], "f2", keys=keys, neighbors=load_scenario("paper-tuned").neighbors)
with zenoh.open(zenoh_config(connect=[sys.argv[2]], gossip=False, trust=trust)) as s:
    pub = s.declare_publisher(keys.setpoint(1))
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    for rnd in range(3):
        for b in samples.values():
            pub.put(b)
        pub.put(valid, attachment=b"not a status")  # a valid setpoint without a valid status
        time.sleep(0.05)
    print("injected", flush=True)
"""


@pytest.mark.slow
def test_malformed_setpoints_are_rejected_and_counted(tmp_path):
    out = tmp_path / "run"
    ep = free_loopback_endpoint()
    proc = _launch(out, duration=3.0, run_id="inject", extra=("--listen", ep))
    _wait_for(lambda: _joined(out), 120, "the followers to join")
    inj = subprocess.run([PY, "-c", _INJECT, "inject", ep, str(out / "identities")], cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=60)
    assert "injected" in inj.stdout, inj.stderr[-2000:]
    code, _, stderr = _finish(proc, 240)
    assert code == EXIT_CODES["degraded"], stderr[-3000:]  # refused messages: a claim failed
    assert not json.loads((out / "summary.json").read_text())["verdict"]["no_refusals"]["pass"]
    s = json.loads((out / "summary.json").read_text())
    # a tampered run says so: degraded, naming whose key the refused messages came on, exit non-zero
    assert code != 0 and s["status"] == "degraded" and s["tampering"]["followers"] == ["f2"], s.get("error")
    assert set(s["refused_from"]) == {"f2"} and {role for role, kinds in s["refused"].items() if kinds} == {"server"}
    rejected = {**s["refused"]["server"]["setpoint"], **s["refused"]["server"]["status"]}
    assert sum(rejected.values()) == sum(s["rejected_setpoints"].values())
    for reason in ("wrong_message", "wrong_type_mask", "wrong_frame", "nonfinite", "wrong_target", "undecodable",
                   "bad_magic"):
        assert rejected.get(reason, 0) >= 1, (reason, rejected)
    assert all(s["refused"][f"f{i}"] == {} for i in range(1, N + 1))  # the followers heard none of it
    # the run went on undisturbed: same trajectory as without the intruder
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": 3.0})
    assert s["trajectory_digest"] == run_inprocess(sc, seed=1)[0].digest


def _scenario_with_graph(tmp_path: Path, neighbors: str) -> Path:
    text = (ROOT / "scenarios" / "paper-tuned.toml").read_text()
    text, n = re.subn(r"^follower_neighbors = .*$", f"follower_neighbors = {neighbors}", text, flags=re.M)
    assert n == 1
    path = tmp_path / "ring.toml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_the_follower_graph_decides_who_hears_whom(tmp_path):
    ring = "[[2, 3], [1, 5], [1, 4], [3, 5], [2, 4]]"  # paper's G^f without edge 1-5: still connected
    path = _scenario_with_graph(tmp_path, ring)
    out = tmp_path / "run"
    code, _, stderr = _finish(_launch(out, duration=0.5, run_id="ring", scenario=str(path)), 240)
    assert code == EXIT_CODES["degraded"], stderr[-3000:]  # completed; 0.5 s is too short to be contained
    subs = dict(re.findall(r"^\[(f\d)\] up: pid \d+, subscribed to (.*)$", _log(out), re.M))
    keys = RunKeys("ring")
    sc = load_scenario(path)
    for i in range(N):
        expected = {keys.sensors(i)} | {keys.estimate(j) for j in sc.neighbors[i]}
        assert set(subs[f"f{i + 1}"].split(", ")) == expected
    assert keys.estimate(4) not in subs["f1"] and keys.estimate(0) not in subs["f5"]
    paper = load_scenario("paper-tuned")
    assert 4 in paper.neighbors[0]  # the paper's graph has that edge: the subscriptions differ
    s = json.loads((out / "summary.json").read_text())
    ring_inprocess = run_inprocess(sc.replace(**{"run.duration_s": 0.5}), seed=1)[0].digest
    paper_inprocess = run_inprocess(paper.replace(**{"run.duration_s": 0.5}), seed=1)[0].digest
    assert s["trajectory_digest"] == ring_inprocess != paper_inprocess


@pytest.mark.slow
def test_ctrl_c_saves_the_partial_run_and_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    proc = _launch(out, duration=20.0, run_id="sigint", extra=("--scheduling", "normal"))
    _wait_for(lambda: _joined(out), 120, "the followers to join")
    pids = _pids(out)
    assert all(set().union(*_policies(p).values()) == {os.SCHED_OTHER} for p in pids.values())  # the kernel's defaults
    proc.send_signal(signal.SIGINT)
    code, _, stderr = _finish(proc, 60)
    assert code == EXIT_CODES["failed"] and "Traceback" not in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["error"].startswith("interrupted: the launcher got SIGINT")
    assert all(_gone(p) for p in pids.values())


@pytest.mark.slow
def test_a_baseline_runs_on_the_processes_engine_too(tmp_path):
    """The comparison baselines sit behind the same step interface: the distributed runtime runs them."""
    text = (ROOT / "scenarios" / "paper-tuned.toml").read_text() + '\n[controller]\nkind = "prescribed_time"\n'
    path = tmp_path / "baseline.toml"
    path.write_text(text)
    out = tmp_path / "run"
    code, _, stderr = _finish(_launch(out, duration=0.3, run_id="baseline", scenario=str(path)), 240)
    assert code == EXIT_CODES["degraded"], stderr[-3000:]  # completed; 0.3 s is too short to be contained
    s = json.loads((out / "summary.json").read_text())
    sc = load_scenario(path).replace(**{"run.duration_s": 0.3})
    assert sc.controller.kind == "prescribed_time"
    baseline = run_inprocess(sc, seed=1)[0].digest
    proposed = run_inprocess(load_scenario("paper-tuned").replace(**{"run.duration_s": 0.3}), seed=1)[0].digest
    assert s["trajectory_digest"] == baseline != proposed
    assert s["follower_stage_cpu_us"] == {}  # not asked (no CORRAL_STAGE_CPU): not timed


@pytest.mark.slow
@pytest.mark.parametrize("topology", ["mesh", "router"])
def test_every_topology_gives_the_same_trajectory(tmp_path, topology):
    """graph (the default, tested above), mesh and router wire the same processes differently:
    the lockstep makes the trajectory independent of that."""
    out = tmp_path / "run"
    code, _, stderr = _finish(_launch(out, duration=0.3, run_id=f"topo-{topology}",
                                      extra=("--topology", topology)), 240)
    assert code == EXIT_CODES["degraded"], stderr[-3000:]  # completed; 0.3 s is too short to be contained
    s = json.loads((out / "summary.json").read_text())
    assert s["topology"] == topology
    ref = run_inprocess(load_scenario("paper-tuned").replace(**{"run.duration_s": 0.3}), seed=1)[0].digest
    assert s["trajectory_digest"] == ref


@pytest.mark.slow
def test_a_follower_that_fails_before_joining_stops_the_run_with_its_name(tmp_path):
    """It holds no liveliness token yet, so the launcher names it (and stops the waiting server)
    well before the server's 60 s startup timeout."""
    out = tmp_path / "run"
    t0 = time.monotonic()
    proc = subprocess.Popen([PY, "-c", _FAIL_F3, str(out)], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    code, _, stderr = _finish(proc, 120)
    elapsed = time.monotonic() - t0
    assert code == EXIT_CODES["failed"]
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["error"].startswith("follower f3 exited with code"), s["error"]
    assert elapsed < 40, elapsed
    assert all(_gone(p) for p in s["processes"].values())


# Runs the launcher with f3's listen endpoint already taken, so f3 fails at zenoh.open.
_FAIL_F3 = """
import socket, sys
from pathlib import Path
import launch.engines.processes as lp
from launch.cli import main
taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
taken.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
taken.bind(("127.0.0.1", 0))
taken.listen(1)
blocked = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
real = lp.free_loopback_endpoint
calls = []
def pick(*a, **k):
    calls.append(1)
    return blocked if len(calls) == 4 else real(*a, **k)   # 1: server, 2..6: f1..f5
lp.free_loopback_endpoint = pick
sys.exit(main(["run", "--engine", "processes", "--duration", "0.5", "--out", sys.argv[1], "--quiet",
               "--rerun", "off", "--no-figures"]))
"""


@pytest.mark.slow
def test_the_transport_floor_probe_steps_every_process_through_the_lockstep():
    """``corral bench``'s floor (launch/bench/floor.py): 1 + N processes complete every step, the synthetic work is spent.

    Nothing about speed: the CPU per step is bounded below by the busy loop it asked for, whatever the machine.
    """
    from launch.bench.floor import run_floor

    sc = load_scenario("paper-tuned")
    r = run_floor(sc, scenario_arg="paper-tuned", steps=100, server_work_us=2000.0, follower_work_us=1000.0,
                  codecs=True, timeout_s=60.0)
    assert r["server_cpu_us"] >= 2000.0
    assert r["follower_cpu_us"] >= 1000.0
    assert r["us_per_step"] >= 2000.0  # the server's own busy loop is on every step's path
    assert r["rtf"] == pytest.approx(100 * sc.dt / (r["us_per_step"] * 1e-6 * 100))


def test_a_follower_refuses_what_is_not_its_neighbours_estimate_and_counts_it_by_kind(monkeypatch):
    """The follower's link (agents/runtime.py gather_estimates), on a live Zenoh session on loopback: on each
    neighbour's key, garbage, an estimate signed by another follower, one of another step and a HELLO come
    before the real estimate; the real one is what reaches the controller, the rest is counted by kind
    and reason (what summary.json's refused.fI shows) and ends in the end-of-run report."""
    import numpy as np
    import zenoh

    from agents.runtime import FollowerProcess
    from protocol import wire
    from protocol.messages import ConsensusMessage
    from protocol.transport import zenoh_config

    monkeypatch.delenv(STAGE_CPU_ENV, raising=False)
    sc = load_scenario("paper-tuned")
    keys, ep = RunKeys("refusals"), free_loopback_endpoint()
    with zenoh.open(zenoh_config(listen=[ep])) as mine, zenoh.open(zenoh_config(connect=[ep])) as theirs:
        proc = FollowerProcess(sc, follower=0, session=mine, keys=keys, timeout_s=20.0, hello_period_s=0.02)
        proc.open()
        try:
            pubs = {j: theirs.declare_publisher(keys.estimate(j), congestion_control=zenoh.CongestionControl.BLOCK)
                    for j in proc.neighbors}
            _wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 20, "the subscriptions")

            def msg(sender, step, x):
                return ConsensusMessage(follower=sender, step=step, estimate=np.full(3, x), drift=np.full(3, x / 10),
                                        degree=len(sc.neighbors[sender]))

            real = {}
            for j, pub in pubs.items():
                real[j] = msg(j, 0, j + 0.5)
                for buf in (b"garbage", wire.encode_estimate(msg(3, 0, 9.0)), wire.encode_estimate(msg(j, 7, 9.0)),
                            wire.encode_hello(j, [0]), wire.encode_estimate(real[j])):
                    pub.put(buf)
            proc.gather_estimates(0, proc.controller)
            estimate, drift, degree = proc.controller.received
            for r, j in enumerate(proc.neighbors):
                assert estimate[r].tolist() == real[j].estimate.tolist() and drift[r].tolist() == real[j].drift.tolist()
                assert degree[r] == real[j].degree
            n = len(proc.neighbors)
            reasons = ("truncated", "wrong_follower", "future_step")
            assert proc.refused == {(follower_name(j), "estimate", r): 1 for j in proc.neighbors for r in reasons}
            assert proc._named_me == set(proc.neighbors)  # the HELLOs were taken as such, not refused
            report = proc.report(None)
            assert report.refused == {"estimate": {r: n for r in reasons}}
            assert report.stage_cpu_us is None  # CORRAL_STAGE_CPU unset: the stages are not timed
        finally:
            proc.close()
