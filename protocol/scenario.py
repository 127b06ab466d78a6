"""Scenario: the one data file that fixes a run (team, graphs, gains, rates, seed).

A scenario is TOML, validated at load by :func:`load_scenario`. Every error names
the offending field (``graphs.follower_neighbors``, ``cyber.k_r`` ...). Indices
in the file are 1-based, as printed in the paper; in memory they are 0-based.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections import deque
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol.vehicles import Fault, Vehicles

__all__ = [
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "parse_scenario",
    "bundled_scenarios",
    "graph_diameter",
    "SCHEMA",
    "CONTROLLER_KINDS",
    "NAME_PATTERN",
]

SCHEMA = "corral.scenario/1"
_SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


CONTROLLER_KINDS = ("proposed", "prescribed_time", "prescribed_time_repulsive")
"""``controller.kind``: the proposed scheme, the baseline [15], the baseline with eq. (8) (Controller below)."""


class ScenarioError(ValueError):
    """A scenario was refused; the message names the field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Team(_Section):
    followers: Annotated[int, Field(ge=1)]
    """N, the number of followers."""
    leaders: Annotated[int, Field(ge=1)]
    """M, the number of leaders."""
    radius_m: PosFloat
    """R, every agent's radius [m]."""


class Graphs(_Section):
    follower_neighbors: list[list[int]]
    """N_i^f for i = 1..N (1-based follower ids); G^f is undirected."""
    observed_leaders: list[list[int]]
    """N_i^l for i = 1..N (1-based leader ids): the leaders follower i observes (G^l)."""


class Leaders(_Section):
    formation: Literal["regular_tetrahedron"]
    edge_m: PosFloat
    """Edge of the rigid formation [m]."""
    waypoints: Annotated[int, Field(ge=3)]
    """Random points the formation centre's periodic cubic spline passes through."""
    waypoint_box_m: PosFloat
    """Waypoints are uniform in [-b, b]^3 [m]."""
    period_s: PosFloat
    """Time for the centre to go once round the closed spline [s]."""


class Followers(_Section):
    start_box_m: PosFloat
    """Followers start uniform in [-b, b]^3 [m]."""
    start_clearance_m: NonNegFloat
    """Minimum gap between two agents' surfaces at t = 0 [m] (centre distance > 2R + gap)."""
    initial_positions_m: list[tuple[Finite, Finite, Finite]] | None = None
    """Explicit p_i^f(0) [m; world], one per follower; random in the start box when absent."""


class Disturbance(_Section):
    amplitude_mps2: tuple[NonNegFloat, NonNegFloat]
    frequency_radps: tuple[PosFloat, PosFloat]
    phase_rad: tuple[Finite, Finite]


class LeaderFilter(_Section):
    kind: Literal["none", "tracking_differentiator", "complementary"]
    """How noisy leader positions y are smoothed before eq. (2) sees them:
    "tracking_differentiator" (Remark 2, [30]): x1' = x2, x2' = -r^2 (x1 - y) - 2 r x2, x2 also
    reconstructs the velocity; "complementary": x1' = v_measured + r (y - x1), no lag when the
    leader velocity is measured; "none": raw samples (the paper)."""
    bandwidth_radps: PosFloat
    """r above [rad/s]."""


class Sensing(_Section):
    detection_radius_m: PosFloat
    """d_r: agents within this centre distance are detected [m] (needs d_r > 2R)."""
    leader_noise_m: NonNegFloat
    """Leader position noise, uniform in [-a, a] per axis [m]."""
    leader_sensor_rate_hz: PosFloat
    """Rate of new leader position samples; held between samples."""
    leader_velocity: Literal["measured", "differentiator"]
    """Where v_j^l in eq. (2) comes from: the sensor, or the tracking differentiator."""
    leader_filter: LeaderFilter


class Cyber(_Section):
    """Eq. (2) and its consensus funnels rho_ij (Table 1)."""

    k: PosFloat
    k_r: PosFloat
    lambda_: PosFloat = Field(alias="lambda")
    rho_inf: PosFloat
    rho0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    """rho_ij^{0,m} = gain * |p_i^{d,m}(0) - p_j^{d,m}(0)| + offset."""
    rho0_offset: PosFloat


class Physical(_Section):
    """Eqs. (7)-(10): distance funnel (9), velocity funnel, gains (Table 1)."""

    k_d: PosFloat
    eta: PosFloat
    gamma: NonNegFloat
    """0 disables the funnel adaptation of eq. (9) (an ablation)."""
    k_v: PosFloat
    lambda_d: PosFloat
    rho_d_inf: PosFloat
    rho_d0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    rho_d0_offset: PosFloat
    lambda_v: PosFloat
    rho_v_inf: PosFloat
    rho_v0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    rho_v0_offset: PosFloat


class Numerics(_Section):
    funnel_ratio_max: Annotated[float, Field(gt=0.5, lt=1.0, allow_inf_nan=False)]
    """A normalised error e/rho at or past this is a breach: recovered and counted."""
    consensus_recovery: Literal["reinitialise", "widen"]
    """After a breach of rho_ij: "reinitialise" it as Table 1 does at t = 0 (rho = gain |e| + offset),
    or "widen" it just enough that e/rho = recovery_ratio (keeps the barrier's effort high)."""
    distance_recovery: Literal["reinitialise", "widen"]
    """The same for rho_i^d (eq. 9)."""
    velocity_recovery: Literal["reinitialise", "widen"]
    """The same for rho_i^v."""
    recovery_ratio: Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)]
    repulsion_gap_floor_m: PosFloat
    """Smallest surface gap ||p_i - p_j|| - 2R that eq. (8) divides by; closer is a contact, counted."""
    reference_rtol: PosFloat
    reference_atol: PosFloat
    reference_method: Literal["LSODA", "Radau", "BDF", "RK45", "DOP853"]


class Run(_Section):
    duration_s: PosFloat
    control_rate_hz: PosFloat
    """Follower control and communication rate; the plant holds u between samples."""
    record_rate_hz: PosFloat
    """Rate of the stored time series (timeseries.npz); never changes the trajectory."""

    def decimation(self, rate_hz: float | None = None) -> int:
        """Control steps per kept sample at ``rate_hz`` (default: record_rate_hz), at least 1."""
        return max(1, int(round(self.control_rate_hz / (self.record_rate_hz if rate_hz is None else rate_hz))))


class Validation(_Section):
    accept: list[Literal["theorem1_kr_gt_lambda", "control_rate_below_minimum"]] = []
    """Theorem conditions this scenario knowingly violates (e.g. Table 1 has k_r = lambda), or a
    control rate below :attr:`Scenario.min_control_rate_hz` (to study the loop failing)."""


class Controller(_Section):
    """Which law the followers run (agents/controllers.py); the baseline's parameters (docs/comparison.md).

    "proposed": eqs. (2), (7)-(10). "prescribed_time": the comparison baseline of section 4, ref. [15]
    as reconstructed in agents/baselines.py: a prescribed-performance containment law on each follower's
    neighbourhood containment error over G^f and G^l, per-coordinate funnels (Fig. 10), gains scaled by
    [15]'s time scaling mu(t) = (T/(T - t))^h, no collision avoidance. "prescribed_time_repulsive": the
    same plus eq. (8)'s repulsive field (gain physical.eta) on the same fixed funnels (no eq. 9).
    The fields below are read by the baselines only.
    """

    kind: Literal[CONTROLLER_KINDS] = "proposed"
    T_s: PosFloat = 3.0
    """[15]'s prescribed time T [s]: mu = (T/(T - t))^h on [0, T), mu = 1 from T on."""
    h: Annotated[float, Field(gt=2, allow_inf_nan=False)] = 3.0
    """[15]'s exponent h > 2 of mu; phi = mu_dot/mu = h/(T - t)."""
    a: PosFloat = 2.0
    """Constant part of the gain kappa(t) = a + phi(t) [1/s] (the gain that remains from T on)."""
    c1: PosFloat = 0.5
    """Barrier gain [m]: the error-rate reference is -c1 kappa T(e/rho) - lambda (rho - rho_inf) e/rho."""
    c2: PosFloat = 20.0
    """Velocity gain [-]: u = -c2 kappa (v - v_r)."""
    phi_max: Annotated[float, Field(gt=0)] = 8.0
    """Cap on phi [1/s] for the sampled loop (inf: [15] as printed, whose gain has no bound as t -> T)."""
    lambda_: PosFloat = Field(default=2.0, alias="lambda")
    """Decay rate of the per-coordinate funnels [1/s] (Table 1 / Fig. 10: exp(-2t))."""
    rho_inf: PosFloat = 0.01
    rho0_gain: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 1.5
    """rho_i^m(0) = gain * |e_i^m(0)| + offset (Table 1's rule)."""
    rho0_offset: PosFloat = 0.1


NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,39}$")
"""A scenario's name: part of its run's folder name and Zenoh key namespace (protocol.keys.RUN_ID_PATTERN,
64 characters with the time stamp and a random suffix), so no separator, space or leading dot."""


class Scenario(_Section):
    schema_: Literal["corral.scenario/1"] = Field(alias="schema")
    name: str
    """1-40 of A-Z a-z 0-9 _ . -, starting with a letter or digit (NAME_PATTERN)."""
    seed: Annotated[int, Field(ge=0)]
    team: Team
    graphs: Graphs
    leaders: Leaders
    followers: Followers
    disturbance: Disturbance
    sensing: Sensing
    cyber: Cyber
    physical: Physical
    numerics: Numerics
    run: Run
    validation: Validation = Validation()
    controller: Controller = Controller()
    vehicles: Vehicles | None = None
    """Real-time flight's vehicle links and limits (protocol/vehicles.py, docs/flight.md); lockstep runs ignore it."""
    faults: list[Fault] = []
    """Faults the MAVLink vehicle simulator injects (protocol/vehicles.py, docs/flight.md); others ignore them."""

    @model_validator(mode="after")
    def _check(self) -> "Scenario":
        n, m = self.team.followers, self.team.leaders
        if not NAME_PATTERN.match(self.name):
            raise ValueError(f"name: {self.name[:50]!r}{'...' if len(self.name) > 50 else ''} must be 1-40 of "
                             "A-Z a-z 0-9 _ . - starting with a letter or digit (it names the run's folder and keys)")
        nb = self.graphs.follower_neighbors
        if len(nb) != n:
            raise ValueError(f"graphs.follower_neighbors: has {len(nb)} rows, team.followers is {n}")
        for i, row in enumerate(nb, start=1):
            for j in row:
                if not 1 <= j <= n:
                    raise ValueError(f"graphs.follower_neighbors[{i}]: follower {j} is not in 1..{n}")
                if j == i:
                    raise ValueError(f"graphs.follower_neighbors[{i}]: a follower cannot neighbour itself")
                if i not in nb[j - 1]:
                    raise ValueError(
                        f"graphs.follower_neighbors: G^f must be undirected, {j} is a neighbour of {i} but not {i} of {j}"
                    )
            if len(set(row)) != len(row):
                raise ValueError(f"graphs.follower_neighbors[{i}]: repeated neighbour")
        if n > 1 and graph_diameter(self.neighbors) is None:
            raise ValueError("graphs.follower_neighbors: G^f is not connected (Assumption 1)")
        init = self.followers.initial_positions_m
        if init is not None:
            if len(init) != n:
                raise ValueError(f"followers.initial_positions_m: has {len(init)} rows, team.followers is {n}")
            for a in range(n):
                for b in range(a + 1, n):
                    gap = math.dist(init[a], init[b])
                    if gap <= 2 * self.team.radius_m + self.followers.start_clearance_m:
                        raise ValueError(
                            f"followers.initial_positions_m: followers {a + 1} and {b + 1} overlap at t = 0 "
                            f"(centre distance {gap:.3f} m <= 2R + clearance)"
                        )
        ol = self.graphs.observed_leaders
        if len(ol) != n:
            raise ValueError(f"graphs.observed_leaders: has {len(ol)} rows, team.followers is {n}")
        for i, row in enumerate(ol, start=1):
            if not row:
                raise ValueError(f"graphs.observed_leaders[{i}]: follower {i} observes no leader (Assumption 2)")
            for j in row:
                if not 1 <= j <= m:
                    raise ValueError(f"graphs.observed_leaders[{i}]: leader {j} is not in 1..{m}")
            if len(set(row)) != len(row):
                raise ValueError(f"graphs.observed_leaders[{i}]: repeated leader")
        if self.leaders.formation == "regular_tetrahedron" and m != 4:
            raise ValueError(f"team.leaders: a regular_tetrahedron formation has 4 leaders, not {m}")
        two_r = 2 * self.team.radius_m
        inradius = self.leaders.edge_m / (2 * math.sqrt(6))  # of the regular tetrahedron
        if inradius <= two_r:
            raise ValueError(
                f"leaders.edge_m: the hull's inradius {inradius:.3g} m (edge {self.leaders.edge_m:g} m) must exceed "
                f"2R = {two_r:g} m, to hold a follower a body's width inside every face (leaders closer than 2R "
                "would touch)")
        gap = two_r + self.followers.start_clearance_m
        if n > 1 and init is None and gap >= 2 * math.sqrt(3) * self.followers.start_box_m:
            raise ValueError(
                f"followers.start_clearance_m: two followers cannot start {gap:g} m apart in a box of diagonal "
                f"{2 * math.sqrt(3) * self.followers.start_box_m:.3g} m (followers.start_box_m)")
        rate = self.run.control_rate_hz
        if (self.controller.kind == "proposed" and rate <= self.min_control_rate_hz
                and "control_rate_below_minimum" not in self.validation.accept):
            raise ValueError(
                f"run.control_rate_hz: {rate:g} Hz cannot hold the funnels; the sampled loop needs more than "
                f"{self.min_control_rate_hz:.4g} Hz = max(k_d / (2 rho_d_inf), sqrt(3) d_max / rho_v_inf) "
                "(docs/discretization.md, 'The slowest control rate'; list 'control_rate_below_minimum' in "
                "validation.accept to run it anyway)")
        if self.cyber.k_r <= self.cyber.lambda_ and "theorem1_kr_gt_lambda" not in self.validation.accept:
            raise ValueError(
                f"cyber.k_r: Theorem 1 needs k_r > lambda, got k_r = {self.cyber.k_r} <= lambda = {self.cyber.lambda_}"
                " (list 'theorem1_kr_gt_lambda' in validation.accept to run it anyway)"
            )
        if self.sensing.detection_radius_m <= 2 * self.team.radius_m:
            raise ValueError(
                f"sensing.detection_radius_m: d_r must exceed 2R = {2 * self.team.radius_m}, got {self.sensing.detection_radius_m}"
            )
        for name in ("amplitude_mps2", "frequency_radps", "phase_rad"):
            lo, hi = getattr(self.disturbance, name)
            if lo > hi:
                raise ValueError(f"disturbance.{name}: lower bound {lo} exceeds upper bound {hi}")
        if self.numerics.recovery_ratio >= self.numerics.funnel_ratio_max:
            raise ValueError("numerics.recovery_ratio: must be below numerics.funnel_ratio_max")
        steps = self.run.duration_s * self.run.control_rate_hz
        if not math.isfinite(steps):
            raise ValueError(f"run.duration_s: {self.run.duration_s:g} s at {self.run.control_rate_hz:g} Hz "
                             "is more control steps than a float holds")
        if steps < 1.0 - 1e-6:
            raise ValueError(f"run.duration_s: {self.run.duration_s:g} s is shorter than one control period "
                             f"(run.control_rate_hz {self.run.control_rate_hz:g})")
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError("run.duration_s: must be a whole number of control periods")
        if self.run.record_rate_hz > self.run.control_rate_hz:
            raise ValueError("run.record_rate_hz: cannot exceed run.control_rate_hz")
        if self.sensing.leader_velocity == "differentiator" and self.sensing.leader_filter.kind != "tracking_differentiator":
            raise ValueError("sensing.leader_velocity: 'differentiator' needs sensing.leader_filter.kind = 'tracking_differentiator'")
        if self.sensing.leader_filter.kind == "complementary" and self.sensing.leader_velocity != "measured":
            raise ValueError("sensing.leader_filter.kind: 'complementary' needs sensing.leader_velocity = 'measured'")
        return self

    # ---- derived, 0-based -------------------------------------------------
    @property
    def neighbors(self) -> list[list[int]]:
        """N_i^f, 0-based."""
        return [sorted(j - 1 for j in row) for row in self.graphs.follower_neighbors]

    @property
    def leader_sets(self) -> list[list[int]]:
        """N_i^l, 0-based."""
        return [sorted(j - 1 for j in row) for row in self.graphs.observed_leaders]

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Distinct edges (i, j), i < j, 0-based, in a fixed order."""
        return sorted({(min(i, j), max(i, j)) for i, row in enumerate(self.neighbors) for j in row})

    @property
    def dt(self) -> float:
        return 1.0 / self.run.control_rate_hz

    @property
    def steps(self) -> int:
        return int(round(self.run.duration_s * self.run.control_rate_hz))

    @property
    def diameter(self) -> int:
        d = graph_diameter(self.neighbors)
        return 0 if d is None else d

    @property
    def min_control_rate_hz(self) -> float:
        """Below this the sampled eqs. (7)-(10) cannot hold their funnels (docs/discretization.md,
        "The slowest control rate") [Hz]: eq. (7) held over a step maps the distance error near the
        funnel floor as e+ = (1 - h k_d / rho_d_inf) e, convergent only for h k_d / rho_d_inf < 2; and
        the end-of-hold eq. (10) leaves the disturbance unpredicted, up to h sqrt(3) d_max per step,
        which must stay below the velocity funnel's floor rho_v_inf."""
        ph = self.physical
        d_max = math.sqrt(3) * self.disturbance.amplitude_mps2[1]
        return max(ph.k_d / (2 * ph.rho_d_inf), d_max / ph.rho_v_inf)

    @property
    def theorem1_bound_m(self) -> float:
        """sqrt(3)/2 rho_inf Diam(G^f), Theorem 1."""
        return math.sqrt(3) / 2 * self.cyber.rho_inf * self.diameter

    def replace(self, **changes) -> "Scenario":
        """A copy with dotted-path changes, validated again: replace(**{"run.duration_s": 5.0})."""
        data = self.model_dump(by_alias=True)
        for dotted, value in changes.items():
            node = data
            *parents, leaf = dotted.split(".")
            for p in parents:
                if p not in node:
                    raise ScenarioError(f"{dotted}: no such field")
                node = node[p]
            if leaf not in node:
                raise ScenarioError(f"{dotted}: no such field")
            node[leaf] = value
        return parse_scenario(data)


def graph_diameter(neighbors: list[list[int]]) -> int | None:
    """Longest shortest path (in edges) of an undirected graph; None if disconnected."""
    n = len(neighbors)
    best = 0
    for s in range(n):
        dist = [-1] * n
        dist[s] = 0
        q = deque([s])
        while q:
            a = q.popleft()
            for b in neighbors[a]:
                if dist[b] < 0:
                    dist[b] = dist[a] + 1
                    q.append(b)
        if min(dist) < 0:
            return None
        best = max(best, max(dist))
    return best


_REMOVED = {"numerics.consensus_substeps": "no longer a setting: one consensus exchange per control step "
                                            "(raise run.control_rate_hz for more)"}


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"] if x != "__root__")
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = _REMOVED.get(loc, "unknown key")
        lines.append(f"{loc}: {msg}" if loc and not msg.startswith(loc) else msg)
    return "; ".join(lines)


def parse_scenario(data: dict) -> Scenario:
    """Validate a scenario given as plain data (as read from TOML)."""
    if not isinstance(data, dict):
        raise ScenarioError("scenario: expected a table")
    data = dict(data)
    # TOML has arrays only; strict mode wants tuples for the [lo, hi] ranges.
    dist = data.get("disturbance")
    if isinstance(dist, dict):
        data["disturbance"] = {k: tuple(v) if isinstance(v, list) else v for k, v in dist.items()}
    fol = data.get("followers")
    if isinstance(fol, dict) and isinstance(fol.get("initial_positions_m"), list):
        fol = dict(fol)
        fol["initial_positions_m"] = [tuple(r) if isinstance(r, list) else r for r in fol["initial_positions_m"]]
        data["followers"] = fol
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_format(err)) from None


def bundled_scenarios() -> dict[str, Path]:
    return {p.stem: p for p in sorted(_SCENARIO_DIR.glob("*.toml"))}


def load_scenario(path_or_name: str | Path, *, duration_s: float | None = None) -> Scenario:
    """Load a scenario from a TOML path, or by bundled name (``paper``, ``paper-tuned``).

    ``duration_s`` (the command lines' ``--duration``) overrides ``run.duration_s``, validated again.
    """
    p = Path(path_or_name)
    if not p.exists():
        bundled = bundled_scenarios()
        if str(path_or_name) in bundled:
            p = bundled[str(path_or_name)]
        else:
            raise ScenarioError(
                f"scenario: {path_or_name!r} is neither a file nor a bundled scenario ({', '.join(bundled)})"
            )
    if p.is_dir():
        raise ScenarioError(f"scenario {p}: is a folder, not a TOML file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ScenarioError(f"scenario {p}: not UTF-8 text (a binary file?): byte {err.start}") from None
    except OSError as err:
        raise ScenarioError(f"scenario {p}: cannot read it: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"scenario {p}: not valid TOML: {err}") from None
    sc = parse_scenario(data)
    return sc if duration_s is None else sc.replace(**{"run.duration_s": duration_s})
