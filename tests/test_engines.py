"""The in-process engine and the CLI: closed-loop properties, determinism, outputs, failures."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from launch.analysis.verdict import EXIT_CODES
from launch.run import execute
from launch.engines.inprocess import run_inprocess
from launch.analysis.metrics import SUMMARY_KEYS
from protocol.scenario import load_scenario
from sim_server.world import World


@pytest.fixture(scope="module")
def tuned_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuned")
    code, out, summary = execute(command="run", scenario="paper-tuned", out=out)
    return code, out, summary


@pytest.mark.slow
def test_paper_tuned_meets_the_guarantees(tuned_run):
    code, out, s = tuned_run
    assert code == 0 and s["status"] == "ok" and s["error"] is None
    # every claim of the verdict passed, each with its numbers (docs/outcomes.md)
    assert set(s["verdict"]) == {"collision_free", "contained", "estimate_error", "funnels", "inputs", "no_refusals"}
    assert all(c["pass"] is True for c in s["verdict"].values()), s["verdict"]
    assert s["verdict"]["estimate_error"]["estimate_error_tail_m"] == s["estimate_error_tail_m"]
    assert s["verdict"]["contained"]["contained_from_s"] <= s["tail_from_s"] == 10.0
    assert s["why_null"] == {}
    assert s["finite"] is True
    assert s["collisions"] == 0 and s["min_distance_m"] > 2 * 0.2
    assert s["contained_from_s"] is not None and s["contained_from_s"] <= 10.0
    assert s["estimate_error_tail_m"] <= s["theorem1_bound_m"]
    assert s["consensus_breaches"] == 0
    assert s["steps"] == 20000 and s["duration_s"] == pytest.approx(20.0)


@pytest.mark.slow
def test_outputs_hold_every_summary_key_and_the_figure_signals(tuned_run):
    _, out, s = tuned_run
    data = json.loads((out / "summary.json").read_text())
    assert set(SUMMARY_KEYS) <= set(data)
    assert data["engine"] == "inprocess" and data["scenario"] == "paper-tuned" and data["seed"] == 1
    assert len(data["trajectory_digest"]) == 64
    ts = np.load(out / "timeseries.npz")
    n_rec = int(20.0 * 100) + 1
    for key, shape in [("t", (n_rec,)), ("positions", (n_rec, 5, 3)), ("leaders", (n_rec, 4, 3)),
                       ("estimates", (n_rec, 5, 3)), ("distance_error", (n_rec, 5)),
                       ("distance_funnel", (n_rec, 5)), ("min_distance", (n_rec,)),
                       ("max_centre_distance", (n_rec,))]:
        assert ts[key].shape == shape, key
    # Fig. 6: every recorded distance error inside its (adapted) funnel when no breach was counted
    if data["distance_breaches"] == 0:
        assert (ts["distance_error"] < ts["distance_funnel"]).all()
    # Fig. 7: the recorded minimum distance never goes below the summary's
    assert ts["min_distance"].min() >= data["min_distance_m"] - 1e-12


@pytest.mark.slow
def test_paper_as_printed_runs_to_the_end_and_counts_its_breaches(tmp_path):
    code, out, s = execute(command="run", scenario="paper", duration=5.0, out=tmp_path / "p")
    assert s["finite"] is True and s["steps"] == 5000
    # it completes, and the breached funnels make it degraded, named in the verdict
    assert code == EXIT_CODES["degraded"] and s["status"] == "degraded" and s["verdict"]["funnels"]["pass"] is False
    # unfiltered noise and Table 1's lambda = 2 break the velocity funnel (docs/discretization.md)
    assert s["velocity_breaches"] > 0
    counters = s["distance_breaches"] + s["velocity_breaches"] + s["consensus_breaches"]
    assert counters > 0 and s["worst_velocity_ratio"] >= load_scenario("paper").numerics.funnel_ratio_max


def test_same_seed_same_digest_other_seed_other_digest():
    sc = load_scenario("paper-tuned").replace(**{"run.duration_s": 0.5})
    a = run_inprocess(sc, seed=3)[0].digest
    b = run_inprocess(sc, seed=3)[0].digest
    c = run_inprocess(sc, seed=4)[0].digest
    assert a == b and a != c


def test_a_failing_run_saves_what_it_produced_and_exits_nonzero(tmp_path, monkeypatch):
    real = World.step_plant

    def broken(self, u):
        if self.step == 300:
            raise RuntimeError("plant exploded at step 300")
        return real(self, u)

    monkeypatch.setattr(World, "step_plant", broken)
    code, out, s = execute(command="run", scenario="paper-tuned", duration=2.0, out=tmp_path / "f")
    assert code == EXIT_CODES["failed"]
    data = json.loads((out / "summary.json").read_text())
    assert data["status"] == "failed" and "plant exploded" in data["error"]
    assert data["steps"] == 300
    assert np.load(out / "timeseries.npz")["t"][-1] == pytest.approx(0.3)


def test_cli_refuses_a_bad_scenario_naming_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (load_scenario.__globals__["_SCENARIO_DIR"] / "paper-tuned.toml").read_text()
    text, n = re.subn(r"^detection_radius_m = .*$", "detection_radius_m = 0.3", text, flags=re.M)
    assert n == 1
    bad.write_text(text)
    r = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--scenario", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "sensing.detection_radius_m" in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_cli_run_prints_where_its_outputs_are(tmp_path):
    r = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--duration", "0.2", "--quiet", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == EXIT_CODES["degraded"], r.stderr  # 0.2 s: too short to be contained
    assert f"{tmp_path / 'o'}/summary.json" in r.stdout
    assert "verdict   degraded (exit 4): claims not met: contained, estimate_error" in r.stdout
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["steps"] == 200


SWEEP_SEEDS = list(range(1, 21))
# Measured on paper-tuned (docs/discretization.md, "Seed sweep"): every seed is collision-free and contained.
# Strict xfail for a seed known to fail: if it stops failing, this test fails and the set must shrink.
KNOWN_FAILING: set[int] = set()


@pytest.mark.slow
@pytest.mark.parametrize("seed", SWEEP_SEEDS)
def test_twenty_seeds_without_a_collision(seed, request):
    """Issue 2's guarantees on every seed: no collision, contained within 10 s, the consensus funnel held."""
    if seed in KNOWN_FAILING:
        request.applymarker(pytest.mark.xfail(strict=True, reason="known failing seed, see docs"))
    sc = load_scenario("paper-tuned")
    rec, counters, _, error = run_inprocess(sc, seed=seed)
    s = rec.summary(wall_s=1.0, counters=counters, error=error)
    assert error is None and s["finite"]
    assert s["consensus_breaches"] == 0
    assert s["collisions"] == 0 and s["min_distance_m"] > 2 * sc.team.radius_m, s["min_distance_m"]
    assert s["contained_from_s"] is not None and s["contained_from_s"] <= 10.0, s["contained_from_s"]
    assert s["estimate_error_tail_m"] <= s["theorem1_bound_m"]


_DIGEST_OF = """
import json, sys
from launch.engines.inprocess import run_inprocess
from protocol.scenario import load_scenario
changes = {k: json.loads(v) for k, v in (a.split("=", 1) for a in sys.argv[1:])}
sc = load_scenario("paper-tuned").replace(**changes)
rec, counters, _, error = run_inprocess(sc, seed=2)
assert error is None, error
print(rec.digest, counters["consensus_breaches"] + counters["velocity_breaches"] + counters["contacts"])
"""


@pytest.mark.parametrize("overrides", [
    ["run.duration_s=0.3"],
    ["run.duration_s=0.3", 'sensing.leader_filter.kind="tracking_differentiator"',
     'sensing.leader_velocity="differentiator"'],
])
@pytest.mark.slow
def test_the_compiled_step_kernels_give_the_numbers_of_their_source_run_by_python(overrides):
    # NUMBA_DISABLE_JIT runs agents/' kernels as plain Python: the compiler must not change one bit
    def run(env_extra):
        env = {**os.environ, **env_extra}
        r = subprocess.run([sys.executable, "-c", _DIGEST_OF, *overrides], capture_output=True, text=True, env=env,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout.split()
    compiled = run({})
    interpreted = run({"NUMBA_DISABLE_JIT": "1"})
    assert compiled == interpreted
