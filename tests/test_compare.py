"""The comparison study (section 4, Figs. 9-12): baselines, the exponent condition, `corral compare`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from agents.baselines import (BaselineStatus, PrescribedTimeContainment, check_exponent_condition,
                              containment_matrix, exponent_roots, time_scaling_rate)
from agents.controllers import make_controller
from agents.driver import fill_received
from agents.follower import Follower
from launch.analysis.compare import main as compare_main
from launch.analysis.compare import run_variant
from protocol.messages import ConsensusMessage
from protocol.scenario import ScenarioError, load_scenario, parse_scenario
from sim_server.world import World

SEED = 1  # paper-tuned's seed: the proposed scheme is collision-free on it (docs/discretization.md)


@pytest.fixture(scope="module")
def tuned():
    return load_scenario("paper-tuned")


# ---- scenario section and factory ---------------------------------------------------------------
def test_controller_section_is_optional_and_validated(tuned):
    assert tuned.controller.kind == "proposed"  # the bundled TOML files have no [controller]
    assert load_scenario("paper").controller.kind == "proposed"
    data = tuned.model_dump(by_alias=True)
    data["controller"] = {"kind": "prescribed_time", "T_s": 2.0, "lambda": 1.0}
    sc = parse_scenario(data)
    assert (sc.controller.T_s, sc.controller.lambda_) == (2.0, 1.0)
    for bad, field in [({"kind": "pid"}, "controller.kind"), ({"h": 2.0}, "controller.h"),
                       ({"extra": 1}, "controller.extra"), ({"c1": -1.0}, "controller.c1")]:
        data["controller"] = bad
        with pytest.raises(ScenarioError, match=field):
            parse_scenario(data)


def test_factory_dispatches_on_controller_kind(tuned):
    assert type(make_controller(scenario=tuned, follower=0)) is Follower
    for kind, rep in [("prescribed_time", False), ("prescribed_time_repulsive", True)]:
        c = make_controller(scenario=tuned.replace(**{"controller.kind": kind}), follower=2)
        assert isinstance(c, PrescribedTimeContainment) and c.repulsive is rep


# ---- [15]'s time scaling and the exponent condition ----------------------------------------------
def test_time_scaling_rate():
    assert time_scaling_rate(0.0, T=3.0, h=3.0) == pytest.approx(1.0)
    assert time_scaling_rate(2.0, T=3.0, h=3.0) == pytest.approx(3.0)
    assert time_scaling_rate(2.999, T=3.0, h=3.0, phi_max=8.0) == 8.0
    assert time_scaling_rate(3.0, T=3.0, h=3.0) == 0.0  # mu = 1 from T on


def test_containment_matrix_modes(tuned):
    M = containment_matrix(tuned)
    # H = L^f + diag |N^l|: rows of L^f sum to zero, so H's row sums are the leader counts
    H = M * np.array([len(n) + len(l) for n, l in zip(tuned.neighbors, tuned.leader_sets)])[None, :]
    assert H.sum(axis=1) == pytest.approx([len(s) for s in tuned.leader_sets])
    sig = np.linalg.eigvals(M)
    assert np.abs(sig.imag).max() < 1e-12 and 0.0 < sig.real.min() and sig.real.max() < 2.0


def test_exponent_roots_hand_worked():
    # sigma c2 h = 3, sigma c2 c1 h^2 = 2: r^2 - 4 r + 2 = 0 -> 2 -+ sqrt 2
    lo, hi = exponent_roots(1.0, c1_eff=2.0 / 9.0, c2=1.0, h=3.0)
    assert lo.real == pytest.approx(2 - math.sqrt(2)) and hi.real == pytest.approx(2 + math.sqrt(2))


@pytest.mark.parametrize("c1, c2, bounded", [(2 / 3, 2.0, True), (0.3, 0.5, False), (0.25, 2.0, False)])
def test_exponent_condition_decides_whether_u_stays_bounded_as_t_to_T(c1, c2, bounded):
    """One mode of the law as printed, e'' = -sigma c2 (kappa e' + c1 kappa^2 e), kappa = h/(T - t):
    the command c2 kappa (e' + c1 kappa e) stays bounded iff both exponents have Re r >= 2
    (roots 3, 4; then E1 violated: 0.79, 1.71; then E2 violated: 0.72, 6.28)."""
    sigma, h, T = 1.0, 3.0, 1.0
    r = exponent_roots(sigma, c1_eff=c1, c2=c2, h=h)
    assert all(abs(x.imag) < 1e-12 for x in r) and (min(x.real for x in r) > 2.0) is bounded

    def f(t, y):
        k = h / (T - t)
        return [y[1], -sigma * c2 * (k * y[1] + c1 * k * k * y[0])]

    late = np.array([T - 1e-2, T - 1e-3, T - 1e-4])
    sol = solve_ivp(f, (0.0, late[-1]), [1.0, 0.0], method="Radau", rtol=1e-10, atol=1e-30, t_eval=late)
    e, de = sol.y
    k = h / (T - late)
    u = np.abs(c2 * k * (de + c1 * k * e))
    assert bool((np.diff(u) < 0).all()) is bounded and bool((np.diff(u) > 0).all()) is not bounded


def test_exponent_condition_refuses_a_graph_it_cannot_bound(tuned):
    ok = check_exponent_condition(tuned)
    assert ok["min_real_exponent"] > 2.0 and len(ok["sigma"]) == 5
    bad = tuned.replace(**{"controller.kind": "prescribed_time", "controller.c2": 1.0})
    with pytest.raises(ScenarioError, match="controller.c2"):
        make_controller(scenario=bad, follower=0)


# ---- the step interface ----------------------------------------------------------------------------
def _one_step(sc, world, ctrls):
    obs = world.observe_all()
    msgs = []
    for c, o in zip(ctrls, obs):
        c.sense(o.step, o.t, o.position, o.velocity, o.detections)
        msgs.append(c.prepare(o.step, o.t, o.leader_positions, o.leader_velocities))
    for c, nb in zip(ctrls, sc.neighbors):
        fill_received(c.received, [msgs[j] for j in nb])
    assert all(c.exchange() is None for c in ctrls)  # one round
    return obs, msgs, [(c.command().copy(), c.status()) for c in ctrls]


def test_baseline_sends_its_state_in_the_consensus_message(tuned):
    sc = tuned.replace(**{"controller.kind": "prescribed_time_repulsive"})
    world = World(sc, SEED)
    ctrls = [make_controller(scenario=sc, follower=i) for i in range(5)]
    obs, msgs, out = _one_step(sc, world, ctrls)
    for i, (o, m) in enumerate(zip(obs, msgs)):
        assert isinstance(m, ConsensusMessage) and m.follower == i and m.degree == len(sc.neighbors[i])
        assert np.array_equal(m.estimate, o.position) and np.array_equal(m.drift, o.velocity)
    for u, st in out:
        assert isinstance(st, BaselineStatus) and np.isfinite(u).all() and u.shape == (3,)
        assert st.distance_error / st.distance_funnel == pytest.approx(np.abs(st.coordinate_error / st.coordinate_funnel).max())
        # Table 1's rule at t = 0: rho = 1.5 |e| + 0.1, so every coordinate starts inside
        assert np.allclose(st.coordinate_funnel, 1.5 * np.abs(st.coordinate_error) + 0.1)


def test_unsendable_command_is_counted_and_sent_as_zero(tuned):
    sc = tuned.replace(**{"controller.kind": "prescribed_time", "controller.c2": 1e300})
    world = World(sc, SEED)
    ctrls = [make_controller(scenario=sc, follower=i) for i in range(5)]
    _, _, out = _one_step(sc, world, ctrls)
    assert all(np.array_equal(u, np.zeros(3)) for u, _ in out)
    assert sum(c.report()["nonfinite_commands"] for c in ctrls) == 5


# ---- the paper's qualitative findings (Figs. 9-12) on paper-tuned ---------------------------------
@pytest.fixture(scope="module")
def findings(tuned):
    # long enough for each finding on seed 1 (the fixed-funnel failures: 0.6-3.0 s and 5.7 s measured)
    durations = {"prescribed_time": 2.0, "prescribed_time_repulsive": 4.0, "proposed_gamma0": 7.0,
                 "proposed": tuned.run.duration_s}
    return {name: run_variant(tuned.replace(**{"run.duration_s": d}), name, seed=SEED)[0]
            for name, d in durations.items()}


def test_baseline_without_repulsion_reaches_the_hull_and_collides(findings, tuned):
    m = findings["prescribed_time"]
    assert m["contained_from_s"] is not None  # Fig. 9
    assert m["min_distance_m"] <= 2 * tuned.team.radius_m and m["collisions"] > 0  # Fig. 11
    assert not m["failed"] and m["distance_breaches"] == 0  # Fig. 10: inside its funnels


def test_repulsion_on_the_fixed_funnel_of_the_baseline_fails_at_a_close_approach(findings, tuned):
    m = findings["prescribed_time_repulsive"]
    f = m["failure"]
    assert m["failed"] and f["cause"].startswith("funnel breach") and 0.0 < f["t_s"] < m["duration_s"]  # Fig. 12
    # at a close approach: inside the detection radius, where eq. (8) pushes against the funnel
    assert f["gap_m"] < tuned.sensing.detection_radius_m - 2 * tuned.team.radius_m
    assert m["collisions"] == 0 and m["nonfinite_commands"] == 0


def test_proposed_without_adaptation_breaches_at_a_close_approach(findings, tuned):
    m = findings["proposed_gamma0"]
    assert m["distance_breaches"] + m["velocity_breaches"] > 0
    b = m["first_breach"]
    assert b is not None and b["gap_m"] < tuned.sensing.detection_radius_m - 2 * tuned.team.radius_m


def test_proposed_scheme_neither_collides_nor_fails(findings, tuned):
    m = findings["proposed"]
    assert not m["failed"] and m["collisions"] == 0 and m["min_distance_m"] > 2 * tuned.team.radius_m
    assert m["contained_from_s"] is not None and m["nonfinite_commands"] == 0
    assert m["duration_s"] == pytest.approx(tuned.run.duration_s)


def test_unbounded_time_scaling_is_a_recorded_result_not_a_crash(tuned):
    sc = tuned.replace(**{"run.duration_s": 3.2, "controller.phi_max": math.inf})
    m, _ = run_variant(sc, "prescribed_time", seed=SEED)
    f = m["failure"]
    assert m["failed"] and f["cause"].startswith("singular command") and 2.5 < f["t_s"] < sc.controller.T_s
    assert m["error"] is None and m["duration_s"] == pytest.approx(3.2)


# ---- the command ------------------------------------------------------------------------------------
def test_corral_compare_writes_table_json_and_figures(tmp_path, capsys):
    out = tmp_path / "cmp"
    code = compare_main(["paper-tuned", "--out", str(out), "--seeds", "2", "--duration", "0.7"])
    assert code == 0
    data = json.loads((out / "compare.json").read_text())
    assert data["meta"]["seeds"] == [1, 2] and len(data["runs"]) == 8
    agg = data["aggregate"]["prescribed_time_repulsive"]
    assert agg["runs"] == 2 and set(agg["peak_accel_mps2"]) == {"n", "of", "median", "min", "max"}
    md = (out / "compare.md").read_text()
    assert "corral compare paper-tuned --out" in md and "| min distance [m]" in md and " [" in md
    figs = set(data["figures"])
    for number in ("fig05", "fig06", "fig07", "fig09", "fig10", "fig11", "fig12"):
        assert any(f.startswith(number) for f in figs), number
    assert all((out / "figures" / f).stat().st_size > 0 for f in figs)
    assert (out / "runs" / "proposed" / "summary.json").exists()


def test_corral_compare_refuses_a_bad_scenario(tmp_path, capsys):
    assert compare_main(["no-such-scenario", "--out", str(tmp_path)]) == 2
    assert compare_main(["paper-tuned", "--out", str(tmp_path), "--set", "controller.c2=1.0"]) == 2
    assert "controller.c2" in capsys.readouterr().err
