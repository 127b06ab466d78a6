"""The team engine (every follower's step kernels in one compiled pass) against the in-process engine
(one follower at a time through agents/driver.py): the same trajectory bit for bit, the same counters,
the same outputs; a controller it does not run is refused before anything runs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from launch.bench.teams import generated_team, write_scenario
from launch.engines.inprocess import run_inprocess
from launch.engines.team import run_team
from launch.run import execute
from protocol.scenario import load_scenario


def _both(sc, seed: int = 1) -> tuple:
    """(inprocess, team) runs of ``sc``: each (digest, counters, recorder)."""
    runs = []
    for run in (run_inprocess, run_team):
        rec, counters, _, error = run(sc, seed=seed)
        assert error is None, error
        runs.append((rec.digest, counters, rec))
    return tuple(runs)


def _assert_same(sc, seed: int = 1) -> None:
    (d_in, c_in, r_in), (d_team, c_team, r_team) = _both(sc, seed)
    assert d_team == d_in
    assert c_team == c_in  # every counter and worst ratio, merged over the team
    for key in ("estimates", "distance_error", "velocity_funnel", "consensus_ratio"):
        np.testing.assert_array_equal(np.array(r_team.series[key]), np.array(r_in.series[key]), err_msg=key)


@pytest.mark.parametrize("overrides", [
    {},  # complementary leader filter, measured velocities
    {"physical.gamma": 0.0},  # the ablation of eq. (9)'s adaptation
    {"sensing.leader_filter.kind": "none"},  # raw leader averages
    {"sensing.leader_filter.kind": "tracking_differentiator", "sensing.leader_velocity": "differentiator"},
], ids=["paper-tuned", "gamma0", "raw-leaders", "differentiator"])
@pytest.mark.slow
def test_team_engine_gives_the_inprocess_trajectory_bit_for_bit(overrides):
    _assert_same(load_scenario("paper-tuned").replace(**{"run.duration_s": 3.0, **overrides}))


@pytest.mark.slow
def test_team_engine_on_the_paper_as_printed_with_its_breaches():
    """Section 4 as printed breaches its funnels (recoveries, eq. 2's re-sized edges): still bit for bit."""
    sc = load_scenario("paper").replace(**{"run.duration_s": 2.0})
    (_, c_in, _), (_, c_team, _) = _both(sc)
    assert c_in["consensus_breaches"] + c_in["distance_breaches"] + c_in["velocity_breaches"] > 0
    _assert_same(sc)


@pytest.mark.slow
def test_team_engine_on_twenty_followers():
    """A generated 20-follower team (ring plus chords, 1-2 observed leaders each): G^f neighbours read
    in neighbour order, degrees differing across edges."""
    sc = generated_team(load_scenario("paper-tuned"), followers=20, seed=20).replace(**{"run.duration_s": 2.0})
    assert len({len(nb) for nb in sc.neighbors}) > 1
    _assert_same(sc, seed=3)


@pytest.mark.slow
def test_team_engine_full_paper_tuned_run():
    _assert_same(load_scenario("paper-tuned").replace(**{"run.duration_s": 20.0}))


def test_team_run_writes_the_inprocess_outputs(tmp_path):
    outs = {}
    for engine in ("inprocess", "team"):
        code, out, summary = execute(command="run", scenario="paper-tuned", engine=engine, duration=0.5,
                                     out=tmp_path / engine)
        saved = json.loads((out / "summary.json").read_text())
        assert saved["engine"] == engine and "verdict" in saved
        outs[engine] = (code, saved, np.load(out / "timeseries.npz"))
    (c_in, s_in, ts_in), (c_team, s_team, ts_team) = outs["inprocess"], outs["team"]
    assert c_team == c_in
    assert s_team["trajectory_digest"] == s_in["trajectory_digest"]
    assert s_team["verdict"] == s_in["verdict"]
    assert sorted(ts_team.files) == sorted(ts_in.files)
    for key in ts_in.files:
        np.testing.assert_array_equal(ts_team[key], ts_in[key], err_msg=key)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["prescribed_time", "prescribed_time_repulsive"])
def test_team_engine_refuses_a_baseline_controller_naming_the_field(tmp_path, kind):
    scenario = write_scenario(load_scenario("paper-tuned").replace(**{"controller.kind": kind}),
                              tmp_path / "baseline.toml")
    r = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--engine", "team", "--scenario", str(scenario),
                        "--duration", "0.1", "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].count("controller.kind") == 1, r.stderr
    assert not (tmp_path / "out").exists()


def test_the_world_detects_as_its_vectorised_test_did():
    """sim_server.world.detections_within against the vectorised test it replaced (numpy's einsum distances),
    with d_r exactly at a pair's distance and one ulp below: the same rows, columns and counts."""
    from sim_server.world import detections_within

    rng = np.random.default_rng(1)
    for trial in range(300):
        n, m = int(rng.integers(1, 40)), 4
        pos = rng.normal(size=(n, 3)) * 10 ** rng.uniform(-2, 2)
        centres = np.vstack([pos, rng.normal(size=(m, 3))])
        diff = pos[:, None, :] - centres[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        at = float(rng.choice(dist[dist > 0]))
        for d_r in (at, float(np.nextafter(at, 0.0))):
            hit, col = np.nonzero((dist <= d_r) & ~np.eye(n, n + m, dtype=bool))
            counts, columns = np.empty(n, dtype=np.int64), np.empty(n * (n + m), dtype=np.int64)
            found = detections_within(pos, centres, d_r, counts, columns)
            assert np.array_equal(columns[:found], col), trial
            assert np.array_equal(counts, np.bincount(hit, minlength=n)), trial


def test_the_recorders_least_distances_are_the_vectorised_ones():
    """launch.analysis.metrics.min_distances (compiled, no (B, N^2) temporary) against numpy over every pair."""
    from launch.analysis.metrics import min_distances

    def least(d):  # sqrt of the least (d0^2 + d1^2) + d2^2 over the pairs, per sample
        q = d * d
        s2 = (q[..., 0] + q[..., 1] + q[..., 2]).reshape(d.shape[0], -1)
        return np.sqrt(s2.min(axis=1)) if s2.shape[1] else np.full(d.shape[0], np.inf)

    rng = np.random.default_rng(2)
    for n in (5, 20, 1, 0):
        P, L = rng.normal(size=(64, n, 3)), rng.normal(size=(64, 4, 3))
        a, b = np.triu_indices(n, 1)
        ff, fl = min_distances(P, L)
        np.testing.assert_array_equal(ff, least(P[:, a] - P[:, b]))
        np.testing.assert_array_equal(fl, least(P[:, :, None, :] - L[:, None, :, :]))


_AOT_PROBE = """
import json, sys
from agents.controllers import make_controller
from protocol.scenario import load_scenario
import agents.jit, agents.runtime, agents.flight, agents.__main__
make_controller(scenario=load_scenario("paper-tuned"), follower=0)
loaded = sorted({m.split(".")[0] for m in sys.modules} & {"numba", "llvmlite", "scipy"})
print(json.dumps({"ahead": agents.jit.compiled_ahead(), "loaded": loaded}))
"""

_AOT_DIGEST = """
from launch.engines.inprocess import run_inprocess
from protocol.scenario import load_scenario
import agents.jit
assert agents.jit.compiled_ahead()
print(run_inprocess(load_scenario(%r).replace(**{"run.duration_s": 1.0}), seed=1)[0].digest)
"""


def _with_aot(code: str) -> str:
    import os

    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, CORRAL_AOT="1"))
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_a_follower_process_runs_its_kernels_compiled_ahead_without_numba():
    """agents.aot: what a follower process imports and builds loads no numba, llvmlite nor scipy."""
    from agents.aot import ensure

    assert ensure()
    assert json.loads(_with_aot(_AOT_PROBE)) == {"ahead": True, "loaded": []}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-tuned", "paper"])
def test_the_kernels_compiled_ahead_give_the_jit_trajectory(name):
    """The same source through numba.pycc: the follower's step bit for bit (the processes engine's followers
    run these; tests/test_runtime.py holds its digest to the in-process engine's too)."""
    from agents.aot import ensure

    assert ensure()
    rec, _, _, error = run_inprocess(load_scenario(name).replace(**{"run.duration_s": 1.0}), seed=1)
    assert error is None
    assert _with_aot(_AOT_DIGEST % name) == rec.digest


@pytest.mark.slow
def test_a_hundred_follower_processes_join_and_give_the_team_engines_trajectory(tmp_path):
    """Issue 20 point 5: N = 100 follower processes at 100 Hz (secure, graph links) join and run in lockstep,
    each within 80 MiB of peak RSS, and give the team engine's trajectory bit for bit. At a fixed join period
    (0.02 s) 100 joining followers left the server too little CPU to complete their links (none joined in
    300 s); launch.engines.processes scales it with N."""
    from launch.engines.processes import LaunchOptions, run_processes

    sc = generated_team(load_scenario("paper-tuned"), followers=100, seed=100, control_rate_hz=100.0)
    path = write_scenario(sc.replace(**{"run.duration_s": 0.3}), tmp_path / "team-n100.toml")
    sc = load_scenario(str(path))
    code, summary = run_processes(sc, scenario_arg=str(path), seed=sc.seed, duration=None, out=tmp_path / "run",
                                  quiet=True, options=LaunchOptions(stall_timeout_s=30.0))
    assert summary.get("error") is None, summary.get("error")
    assert summary["steps"] == sc.steps
    rss = summary["peak_rss_mib"]
    followers = [v for k, v in rss.items() if k.startswith("f")]
    assert len(followers) == 100 and max(followers) <= 80.0, max(followers)
    rec, _, _, error = run_team(sc, seed=sc.seed)
    assert error is None
    assert summary["trajectory_digest"] == rec.digest
