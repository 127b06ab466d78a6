"""Teams and graphs as data: the generators of G^f and G^l, the leader formations and their packing rule,
what the sampled eq. (2) needs from the graph (protocol/graphs.py, protocol/formations.py,
protocol/scenario.py), and a few closed loops on the generated families."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launch.analysis.verdict import apply_verdict
from launch.bench.teams import write_scenario
from launch.engines.inprocess import run_inprocess
from protocol import formations
from protocol.graphs import follower_graph, graph_diameter, leader_graph, max_degree
from protocol.scenario import CONSENSUS_RATIO_TARGET, load_scenario
from sim_server.world import World, inside_hull

ROOT = Path(__file__).resolve().parent.parent
FAMILIES = ROOT / "scenarios" / "families"


def _undirected(rows):
    return all(i in rows[j] for i, row in enumerate(rows) for j in row) and all(i not in row for i, row in enumerate(rows))


# ---- G^f ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [2, 3, 5, 10, 20])
def test_the_regular_families_have_their_degrees_and_diameters(n):
    expect = {"path": (n - 1, 2 if n > 2 else 1), "ring": (n // 2, 2 if n > 2 else 1),
              "star": (min(2, n - 1), n - 1), "complete": (1, n - 1)}
    for kind, (diam, deg) in expect.items():
        g = follower_graph(kind, n)
        assert _undirected(g), kind
        assert graph_diameter(g) == diam and max_degree(g) == deg, kind
    assert sum(map(len, follower_graph("ring", n))) == 2 * (n if n > 2 else 1)
    assert sum(map(len, follower_graph("path", n))) == 2 * (n - 1)


@pytest.mark.slow
@pytest.mark.parametrize("n,degree", [(5, 3), (10, 3), (20, 3), (20, 4), (50, 3), (7, 2), (6, 5), (1000, 3)])
def test_random_connected_is_connected_of_max_degree_and_nearly_regular(n, degree):
    for seed in (1, 2, 3):
        g = follower_graph("random_connected", n, degree=degree, seed=seed)
        assert _undirected(g)
        assert graph_diameter(g) is not None  # connected: Assumption 1
        assert max_degree(g) == min(degree, n - 1)
        short = [i for i, row in enumerate(g) if len(row) < degree]
        assert len(short) <= degree  # the followers left below the degree are pairwise adjacent
        assert all(b in g[a] for a in short for b in short if a != b)
        assert g == follower_graph("random_connected", n, degree=degree, seed=seed)  # a seed fixes the graph
    graphs = {str(follower_graph("random_connected", 20, degree=3, seed=s)) for s in range(5)}
    assert len(graphs) == 5


# ---- G^l ---------------------------------------------------------------------------------------
def test_leader_graphs_give_every_follower_a_leader():
    assert leader_graph("all", 3, 4) == [[0, 1, 2, 3]] * 3
    rr = leader_graph("round_robin", 10, 4, count=2)
    assert rr[0] == [0, 1] and rr[3] == [0, 3] and rr[9] == [1, 2]
    counts = np.bincount([j for row in leader_graph("round_robin", 8, 4, count=1) for j in row], minlength=4)
    assert counts.tolist() == [2, 2, 2, 2]  # as evenly as n allows
    rnd = leader_graph("random", 20, 6, count=3, seed=4)
    assert all(len(set(row)) == 3 and all(0 <= j < 6 for j in row) for row in rnd)
    assert rnd == leader_graph("random", 20, 6, count=3, seed=4) != leader_graph("random", 20, 6, count=3, seed=5)


# ---- scenarios with generators -----------------------------------------------------------------
def test_a_family_scenario_resolves_its_graphs_and_reads_back_equal(tmp_path):
    sc = load_scenario(FAMILIES / "ring-10.toml")
    assert sc.team.followers == 10 and sc.team.leaders == 4 and sc.diameter == 5
    assert sc.graphs.follower_neighbors[0] == [2, 10] and sc.leader_sets[5] == [1]
    assert set(sc.derived) == {"team.leaders", "graphs.follower_neighbors", "graphs.observed_leaders", "cyber.rho_inf",
                               "cyber.k", "cyber.rho0_offset"}
    assert sc.cyber.rho0_offset == pytest.approx(sc.leader_disagreement_m) and sc.cyber.rho0_offset > 1.0
    # the derived floor holds the model's steady-state edge gap at half of it, at Table 1's stiffness k / rho^2
    assert sc.sampled_consensus_ratio == pytest.approx(CONSENSUS_RATIO_TARGET, rel=1e-9)
    assert sc.cyber.k / sc.cyber.rho_inf ** 2 == pytest.approx(4.0 / 0.01 ** 2, rel=1e-12)
    back = load_scenario(write_scenario(sc, tmp_path / "resolved.toml"))
    assert back == sc
    bigger = sc.replace(**{"team.followers": 20})  # the derived fields follow the change
    assert len(bigger.graphs.follower_neighbors) == 20 and bigger.diameter == 10
    assert bigger.cyber.rho_inf != sc.cyber.rho_inf and bigger.hull_inradius_m > sc.hull_inradius_m
    random = sc.replace(**{"graphs.follower_graph.kind": "random_connected"})  # a sweep varies the kind alone
    assert random.graphs.follower_graph.degree is None and max(map(len, random.neighbors)) == 3
    assert random.neighbors == load_scenario(FAMILIES / "random3-20.toml").replace(
        **{"team.followers": 10, "graphs.follower_graph.seed": 0}).neighbors
    fixed = sc.replace(**{"cyber.rho_inf": 0.1})  # a field set by hand is no longer derived
    assert fixed.cyber.rho_inf == 0.1 and "cyber.rho_inf" not in fixed.derived and "cyber.k" in fixed.derived
    assert fixed.cyber.k == pytest.approx(4.0 * (0.1 / 0.01) ** 2)  # Table 1's stiffness at the given floor


def test_the_bundled_scenarios_derive_nothing():
    for name in ("paper", "paper-tuned", "flight"):
        sc = load_scenario(name)
        assert sc.derived == [] and sc.leaders.formation == "regular_tetrahedron", name
        np.testing.assert_array_equal(sc.leader_offsets, formations.tetrahedron_offsets(sc.leaders.edge_m))


def test_the_sampled_steady_state_predicts_the_paper_graphs_worst_edge():
    """docs/discretization.md: paper-tuned's worst |delta_ij|/rho_ij is 0.83 measured; the model says 0.824."""
    sc = load_scenario("paper-tuned")
    assert sc.sampled_consensus_ratio == pytest.approx(0.824, abs=0.005)
    assert sc.sampled_estimate_error_m < sc.theorem1_bound_m
    star = sc.replace(**{"graphs.follower_neighbors": [[2, 3, 4, 5], [1], [1], [1], [1]],
                         "validation.accept": ["sampled_consensus_gap"]})
    # the hub's degree 4 slows every edge to 1/8 of its gap per step: past the funnel
    assert star.sampled_consensus_ratio > 1.0
    rho, k = star.derived_consensus_floor()
    floor = star.replace(**{"cyber.rho_inf": rho, "cyber.k": k, "validation.accept": []})
    assert floor.sampled_consensus_ratio == pytest.approx(CONSENSUS_RATIO_TARGET, rel=1e-9)
    assert floor.sampled_estimate_error_m < floor.theorem1_bound_m


# ---- formations --------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,m,inradius_per_edge", [("regular_tetrahedron", 4, 1 / (2 * math.sqrt(6))),
                                                      ("cube", 8, 0.5), ("octahedron", 6, 1 / math.sqrt(6))])
def test_regular_formations_have_their_inradius(kind, m, inradius_per_edge):
    base = load_scenario("paper-tuned")
    sc = base.replace(**{"leaders.formation": kind, "leaders.edge_m": 3.0, "team.leaders": m,
                         "graphs.observed_leaders": [list(range(1, m + 1))] * 5})
    assert sc.leader_offsets.shape == (m, 3)
    np.testing.assert_allclose(sc.leader_offsets.mean(axis=0), 0.0, atol=1e-12)
    assert sc.hull_inradius_m == pytest.approx(3.0 * inradius_per_edge, rel=1e-12)
    edges = np.linalg.norm(sc.leader_offsets[:, None] - sc.leader_offsets[None], axis=2)
    assert edges[edges > 1e-9].min() == pytest.approx(3.0, rel=1e-12)  # the shortest edge is the edge
    by_inradius = sc.replace(**{"leaders.edge_m": None, "leaders.inradius_m": 1.25})
    assert by_inradius.hull_inradius_m == pytest.approx(1.25, rel=1e-12)


def test_a_random_formation_is_convex_round_and_sized():
    sc = load_scenario(FAMILIES / "random3-20.toml").replace(
        **{"leaders.formation": "random", "leaders.count": 9, "leaders.seed": 3, "leaders.roundness": 0.35})
    assert sc.team.leaders == 9 and sc.leader_offsets.shape == (9, 3)
    assert len(np.unique(sc.hull_faces[:, :3].round(9), axis=0)) >= 9 - 2  # every point a vertex: 2M - 4 faces
    assert sc.hull_inradius_m >= 0.35 * sc.hull_circumradius_m - 1e-12
    # the packing rule: every estimate (the consensus point give or take the sampled spread) lies
    # cluster_radius + R inside every face
    need = formations.cluster_radius(20, sc.sensing.detection_radius_m) + sc.team.radius_m
    assert sc.sampled_estimate_error_m > 0.01
    assert sc.consensus_depth_m - sc.sampled_estimate_error_m == pytest.approx(need, rel=1e-9)
    again = sc.replace(**{"run.duration_s": 1.0})
    np.testing.assert_array_equal(again.leader_offsets, sc.leader_offsets)  # seeded
    assert not np.array_equal(sc.replace(**{"leaders.seed": 4}).leader_offsets, sc.leader_offsets)


def test_inside_hull_of_a_cube_and_the_world_moves_it_rigidly():
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) + 5.0
    pts = np.array([[5, 5, 5], [5.99, 4.01, 5.5], [6.01, 5, 5], [5, 5, 3.9], [6, 5, 5]], dtype=float)
    assert inside_hull(pts, v).tolist() == [True, True, False, False, False]  # on a face is outside
    with pytest.raises(np.linalg.LinAlgError):
        inside_hull(pts, v * np.array([1.0, 1.0, 0.0]))  # flat: no interior
    sc = load_scenario("paper-tuned").replace(**{"leaders.formation": "cube", "leaders.edge_m": 3.0,
                                                 "team.leaders": 8, "graphs.observed_leaders": [list(range(1, 9))] * 5})
    w = World(sc, 1)
    for _ in range(50):
        w.step_plant(np.zeros((5, 3)))
    np.testing.assert_allclose(w.leader_positions_true() - w.leaders.centre(w.t), sc.leader_offsets, atol=1e-12)


# ---- refusals: exit 2, one line naming the field ------------------------------------------------
def _family(tmp_path: Path, base: str = "ring-10", **replace) -> str:
    text = (FAMILIES / f"{base}.toml").read_text()
    for old, new in replace.items():
        old = old.replace("__", " ")
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return str(path)


REFUSED = {
    "a degree on a ring": (dict(**{'kind = "ring"': 'kind = "ring"\ndegree = 3'}),
                           "graphs.follower_graph.degree: only random_connected takes one"),
    "a degree of 1": (dict(**{'kind = "ring"': 'kind = "random_connected"\ndegree = 1'}),
                      "graphs.follower_graph.degree: Input should be greater than or equal to 2"),
    "an unknown family": (dict(**{'kind = "ring"': 'kind = "torus"'}), "graphs.follower_graph.kind: Input should be"),
    "more leaders per follower than leaders": (dict(**{"count = 1": "count = 5"}),
                                               "graphs.leader_graph.count: 5 exceeds the formation's 4 leaders"),
    "a generator and lists": (dict(**{"[graphs.follower_graph]": "[graphs]\nobserved_leaders = [[1]]\n[graphs.follower_graph]"}),
                              "graphs.observed_leaders: give either graphs.leader_graph or the explicit lists"),
    "a cube of 4 leaders": (dict(**{'formation = "regular_tetrahedron"': 'formation = "cube"',
                                    "followers = 10": "followers = 10\nleaders = 4"}),
                            "team.leaders: a cube formation has 8 leaders, not 4"),
    "an edge on a random set": (dict(**{'formation = "regular_tetrahedron"':
                                        'formation = "random"\ncount = 6\nedge_m = 3.0'}),
                                "leaders.edge_m: a random formation does not take it"),
    "coplanar leaders": (dict(**{'formation = "regular_tetrahedron"':
                                 'formation = "explicit"\ncoordinates_m = [[0, 0, 0], [3, 0, 0], [0, 3, 0], [3, 3, 0]]'}),
                         "leaders.coordinates_m: the leaders are coplanar"),
    "a team too large for its hull": (dict(**{"followers = 10": "followers = 300",
                                              'formation = "regular_tetrahedron"':
                                              'formation = "regular_tetrahedron"\nedge_m = 2.0'}),
                                      "team.followers: 300 bodies of radius R = 0.2 m cannot have their centres inside "
                                      "this hull (circumradius 1.22 m): at most 267 fit"),
    "a star the sampled consensus cannot hold": (
        dict(**{'kind = "ring"': 'kind = "star"', "rho0_gain = 1.5": "rho0_gain = 1.5\nrho_inf = 0.01\nk = 4.0"}),
        "cyber.rho_inf: on this G^f the sampled eq. (2) holds an edge at 12.1 rho_inf in steady state"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(REFUSED))
def test_a_bad_team_is_refused_in_one_line_with_exit_2(tmp_path, case):
    edits, first = REFUSED[case]
    r = subprocess.run([sys.executable, "-m", "launch.cli", "run", "--scenario", _family(tmp_path, **edits),
                        "--engine", "inprocess", "--quiet", "--duration", "0.1", "--out", str(tmp_path / "out")],
                       cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("corral: refused: " + first), lines[0]
    assert not (tmp_path / "out").exists()


# ---- closed loops: what the derivation promises, and what the refusal prevents --------------------
def _run(sc, seed: int = 1) -> dict:
    rec, counters, wall, err = run_inprocess(sc, seed=seed)
    assert err is None, err
    return apply_verdict(rec.summary(wall_s=wall, counters=counters, status="ok"), sc)


@pytest.mark.slow
def test_a_ring_of_ten_with_derived_gains_meets_the_claims():
    """Point 2's claims on ring-10 (derived rho_inf, k and hull size), 8 s: the tail is t >= 4 s."""
    sc = load_scenario(FAMILIES / "ring-10.toml", duration_s=8.0)
    s = _run(sc)
    v = s["verdict"]
    for claim in ("collision_free", "contained", "estimate_error"):
        assert v[claim]["pass"] is True, (claim, v[claim]["why"])
    assert s["consensus_breaches"] == 0 and s["distance_breaches"] == 0
    assert s["contained_from_s"] < 4.0
    # the steady-state model: the measured tail error is of the size it predicts, inside the bound
    assert s["estimate_error_tail_m"] < sc.theorem1_bound_m
    assert s["worst_consensus_ratio"] < sc.numerics.funnel_ratio_max


@pytest.mark.slow
def test_the_refused_star_does_breach_and_its_derived_floor_does_not():
    """The refusal's reason is real: star-5 at Table 1's rho_inf and k breaches the consensus funnel
    (the model says 3.5 rho_inf); with the derived floor it does not (5 s)."""
    star = load_scenario(FAMILIES / "ring-10.toml", duration_s=5.0).replace(
        **{"team.followers": 5, "graphs.follower_graph": {"kind": "star"}})
    held = star.replace(**{"cyber.rho_inf": 0.01, "cyber.k": 4.0, "cyber.rho0_offset": 0.1,
                           "validation.accept": ["sampled_consensus_gap"]})
    assert held.sampled_consensus_ratio > 3.0
    assert _run(held)["consensus_breaches"] > 0
    s = _run(star)
    assert s["consensus_breaches"] == 0 and s["verdict"]["collision_free"]["pass"] is True


def test_the_containment_metric_on_more_than_four_leaders_agrees_with_inside_hull():
    from launch.analysis.metrics import inside_translated_hull

    rng = np.random.default_rng(3)
    sc = load_scenario(FAMILIES / "path-5.toml").replace(**{"leaders.formation": "octahedron"})
    centres = rng.uniform(-3, 3, size=(64, 1, 3))
    L = centres + sc.leader_offsets[None]
    P = centres + rng.uniform(-1.2, 1.2, size=(64, 5, 3)) * sc.hull_circumradius_m
    inside, same = inside_translated_hull(P, L)
    assert same.all()
    expect = np.array([inside_hull(P[b], L[b]) for b in range(64)])
    np.testing.assert_array_equal(inside, expect)
    assert 0.1 < inside.mean() < 0.9  # both kinds of sample are in the test


@pytest.mark.parametrize("formation", [{"leaders.formation": "cube"},
                                       {"leaders.formation": "random", "leaders.count": 7, "leaders.seed": 2}])
@pytest.mark.slow
def test_a_team_is_contained_by_a_cube_and_a_random_formation(formation):
    sc = load_scenario(FAMILIES / "path-5.toml", duration_s=5.0).replace(**formation)
    s = _run(sc)
    for claim in ("collision_free", "contained", "estimate_error"):
        assert s["verdict"][claim]["pass"] is True, (claim, s["verdict"][claim]["why"])
    assert s["consensus_breaches"] == 0 and s["hull_inradius_m"] == pytest.approx(sc.hull_inradius_m)


def test_corral_run_writes_the_resolved_scenario(tmp_path):
    import tomllib

    from launch.run import execute

    code, out, s = execute(command="run", scenario=str(FAMILIES / "random3-20.toml"), engine="inprocess",
                           duration=0.2, out=tmp_path / "o")
    assert s["steps"] == 200
    text = (out / "scenario.toml").read_text()
    data = tomllib.loads(text)
    sc = load_scenario(FAMILIES / "random3-20.toml", duration_s=0.2)
    assert data["graphs"]["follower_neighbors"] == sc.graphs.follower_neighbors  # the generated lists, visible
    assert data["cyber"]["rho_inf"] == sc.cyber.rho_inf
    assert load_scenario(out / "scenario.toml") == sc


def _max_speeds(sc, seconds: float) -> np.ndarray:
    """Each follower's largest speed over one control period in the first ``seconds`` [m/s]."""
    sc = sc.replace(**{"run.duration_s": seconds, "run.record_rate_hz": sc.run.control_rate_hz})
    rec, _, _, err = run_inprocess(sc, seed=5)
    assert err is None, err
    p = rec.timeseries()["positions"]
    return (np.linalg.norm(np.diff(p, axis=0), axis=2) / sc.dt).max(axis=0)


def test_a_star_whose_consensus_transient_outruns_eq_8_is_refused_and_the_overrun_is_real():
    """docs/discretization.md: on star-20 the leaves that observe the hub's leader start with a still
    estimate, which the hub then drags at ~80 m/s; their velocity funnels breach and they chase it, faster
    than eq. (8) stops at 1 kHz (sqrt(2 eta R / h) = 20 m/s). The refusal names the field; the model's
    follower does run past the capture speed, and star-5 (not refused) does not."""
    base = load_scenario(FAMILIES / "ring-10.toml")
    star = {"graphs.follower_graph": {"kind": "star"}}
    with pytest.raises(ValueError, match=r"graphs\.follower_graph: .* up to \d+(\.\d+)? m/s past its velocity funnel"):
        base.replace(**star, **{"team.followers": 20})
    over = base.replace(**star, **{"team.followers": 20, "validation.accept": ["estimate_overrun"]})
    follower, speed = over.estimate_overrun
    assert over.repulsion_capture_speed_mps == pytest.approx(math.sqrt(2 * 1.0 * 0.2 / 1e-3))
    assert speed > 2 * over.repulsion_capture_speed_mps
    measured = _max_speeds(over, 0.06)
    assert measured[follower] > over.repulsion_capture_speed_mps
    small = base.replace(**star, **{"team.followers": 5})
    assert small.estimate_overrun[1] < small.repulsion_capture_speed_mps
    assert _max_speeds(small, 0.06).max() < small.repulsion_capture_speed_mps
