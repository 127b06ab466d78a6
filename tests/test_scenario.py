"""Scenario validation: every refusal names its field."""

from __future__ import annotations

import math

import pytest

from protocol.scenario import ScenarioError, load_scenario, parse_scenario


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


def _refused(sc, changes: dict, field: str, words: str = "") -> str:
    with pytest.raises(ScenarioError) as err:
        sc.replace(**changes)
    msg = str(err.value)
    assert field in msg, msg
    assert words in msg, msg
    return msg


def test_bundled_scenarios_load_with_the_papers_numbers(paper):
    assert paper.team.followers == 5 and paper.team.leaders == 4 and paper.team.radius_m == 0.2
    assert paper.neighbors == [[1, 2, 4], [0, 4], [0, 3], [2, 4], [0, 1, 3]]
    assert paper.leader_sets == [[0], [0, 2], [1], [3], [1, 2, 3]]
    c, p = paper.cyber, paper.physical
    assert (c.k, c.k_r, c.lambda_, c.rho_inf, c.rho0_gain, c.rho0_offset) == (4, 2, 2, 0.01, 1.5, 0.1)
    assert (p.k_d, p.eta, p.gamma, p.k_v, p.rho_d_inf, p.rho_v_inf) == (4, 1, 2, 4, 0.01, 0.1)
    assert paper.diameter == 2
    assert paper.theorem1_bound_m == pytest.approx(math.sqrt(3) / 2 * 0.01 * 2)
    tuned = load_scenario("paper-tuned")
    assert tuned.cyber.k_r > tuned.cyber.lambda_, "paper-tuned must satisfy Theorem 1 without an exemption"
    assert tuned.validation.accept == []


def test_disconnected_follower_graph_is_refused(paper):
    _refused(paper, {"graphs.follower_neighbors": [[2], [1], [4], [3, 5], [4]]}, "graphs.follower_neighbors", "Assumption 1")


def test_directed_follower_graph_is_refused(paper):
    _refused(paper, {"graphs.follower_neighbors": [[2, 3, 5], [1, 5], [1, 4], [3, 5], [1, 2]]}, "graphs.follower_neighbors", "undirected")


def test_follower_without_leader_is_refused(paper):
    _refused(paper, {"graphs.observed_leaders": [[1], [1, 3], [], [4], [2, 3, 4]]}, "graphs.observed_leaders[3]", "Assumption 2")


def test_unknown_leader_is_refused(paper):
    _refused(paper, {"graphs.observed_leaders": [[1], [1, 3], [7], [4], [2, 3, 4]]}, "graphs.observed_leaders[3]")


def test_theorem1_gain_condition(paper):
    tuned = load_scenario("paper-tuned")
    _refused(tuned, {"cyber.k_r": tuned.cyber.lambda_}, "cyber.k_r", "Theorem 1")
    _refused(tuned, {"cyber.k_r": 0.5 * tuned.cyber.lambda_}, "cyber.k_r", "Theorem 1")
    # the paper's Table 1 sits on the boundary (k_r = lambda): accepted only because the file says so
    assert paper.cyber.k_r == paper.cyber.lambda_
    _refused(paper, {"validation.accept": []}, "cyber.k_r")


def test_detection_radius_must_exceed_two_radii(paper):
    _refused(paper, {"sensing.detection_radius_m": 0.4}, "sensing.detection_radius_m", "2R")
    _refused(paper, {"sensing.detection_radius_m": 0.3}, "sensing.detection_radius_m")


def test_overlapping_start_is_refused(paper):
    pts = [[0.0, 0.0, 0.0], [0.39, 0.0, 0.0], [2.0, 2.0, 2.0], [3.0, -3.0, 3.0], [-3.0, -3.0, -3.0]]
    _refused(paper, {"followers.initial_positions_m": pts}, "followers.initial_positions_m", "overlap")
    pts[1] = [0.41, 0.0, 0.0]
    assert paper.replace(**{"followers.initial_positions_m": pts}).followers.initial_positions_m[1] == (0.41, 0.0, 0.0)


def test_unknown_keys_are_refused(paper):
    data = paper.model_dump(by_alias=True)
    data["physical"]["k_p"] = 1.0
    with pytest.raises(ScenarioError, match=r"physical\.k_p: unknown key"):
        parse_scenario(data)
    data = paper.model_dump(by_alias=True)
    data["colour"] = "red"
    with pytest.raises(ScenarioError, match=r"colour: unknown key"):
        parse_scenario(data)


def test_wrong_types_and_ranges_are_refused(paper):
    _refused(paper, {"team.radius_m": "0.2"}, "team.radius_m")
    _refused(paper, {"team.followers": 5.0}, "team.followers")
    _refused(paper, {"cyber.k": -4.0}, "cyber.k", "greater than 0")
    _refused(paper, {"cyber.rho_inf": float("nan")}, "cyber.rho_inf")
    _refused(paper, {"physical.gamma": -1.0}, "physical.gamma")
    _refused(paper, {"numerics.funnel_ratio_max": 1.0}, "numerics.funnel_ratio_max")
    _refused(paper, {"disturbance.amplitude_mps2": (0.5, 0.1)}, "disturbance.amplitude_mps2", "exceeds")
    _refused(paper, {"run.duration_s": 1.0005}, "run.duration_s", "whole number")
    _refused(paper, {"sensing.leader_velocity": "guessed"}, "sensing.leader_velocity")


def test_missing_section_and_bad_file(tmp_path, paper):
    data = paper.model_dump(by_alias=True)
    del data["cyber"]
    with pytest.raises(ScenarioError, match="cyber"):
        parse_scenario(data)
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="neither a file nor a bundled scenario"):
        load_scenario("no-such-scenario")


def test_a_removed_setting_is_refused_naming_it(paper):
    """numerics.consensus_substeps left the schema (one consensus exchange per control step): a scenario that still
    sets it is refused with one line that names it and says what to do instead."""
    data = paper.model_dump(by_alias=True)
    data["numerics"]["consensus_substeps"] = 4
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert str(err.value) == ("numerics.consensus_substeps: no longer a setting: one consensus exchange per control "
                              "step (raise run.control_rate_hz for more)")
