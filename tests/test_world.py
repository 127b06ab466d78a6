"""sim_server.world: leaders, disturbances, exact plant, sensors."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from protocol.scenario import load_scenario
from sim_server.world import (
    Disturbance,
    LeaderTrajectory,
    World,
    hull_centre,
    hull_inradius,
    initial_follower_positions,
    inside_hull,
    pairwise_min_distance,
    tetrahedron_offsets,
)


@pytest.fixture(scope="module")
def sc():
    return load_scenario("paper")


@pytest.fixture()
def world(sc):
    return World(sc)


# ---- leaders ----------------------------------------------------------------
def test_spline_closes(sc):
    lt = LeaderTrajectory(sc, np.random.default_rng(0))
    T = sc.leaders.period_s
    np.testing.assert_allclose(lt.centre(0.0), lt.centre(T), rtol=0, atol=1e-12)
    # One-sided derivatives at the seam: last piece at its end vs first piece at its start.
    for nu in (1, 2):
        left = lt.spline(T, nu, extrapolate=False)
        right = lt.spline(0.0, nu, extrapolate=False)
        np.testing.assert_allclose(left, right, rtol=0, atol=1e-10)
    np.testing.assert_allclose(lt.velocities(T), lt.velocities(0.0), rtol=0, atol=1e-12)
    # Periodic in t, and through the waypoints at equally spaced knots.
    for t in (0.3, 7.9, 33.3):
        np.testing.assert_allclose(lt.positions(t), lt.positions(t + 3 * T), rtol=0, atol=1e-10)
    W = sc.leaders.waypoints
    knots = np.arange(W) * T / W
    np.testing.assert_allclose(lt.spline(knots), lt.waypoints, rtol=0, atol=1e-12)
    b = sc.leaders.waypoint_box_m
    assert lt.waypoints.shape == (W, 3) and np.all(np.abs(lt.waypoints) <= b)


def test_leader_velocity_is_spline_derivative(sc):
    lt = LeaderTrajectory(sc, np.random.default_rng(1))
    h = 1e-5
    for t in (0.0, 1.234, 17.0, 39.99):
        fd = (lt.positions(t + h) - lt.positions(t - h)) / (2 * h)
        np.testing.assert_allclose(lt.velocities(t), fd, rtol=0, atol=1e-7)
        assert lt.velocities(t).shape == (4, 3)


def test_tetrahedron_geometry(sc):
    edge = sc.leaders.edge_m
    off = tetrahedron_offsets(edge)
    assert off.shape == (4, 3)
    for a, b in itertools.combinations(range(4), 2):
        assert abs(np.linalg.norm(off[a] - off[b]) - edge) < 1e-12
    np.testing.assert_allclose(np.linalg.norm(off, axis=1), edge * math.sqrt(6) / 4, rtol=0, atol=1e-12)
    lt = LeaderTrajectory(sc, np.random.default_rng(2))
    for t in (0.0, 5.5, 21.0):
        p = lt.positions(t)
        np.testing.assert_allclose(p.mean(axis=0), lt.centre(t), rtol=0, atol=1e-12)
        for a, b in itertools.combinations(range(4), 2):
            assert abs(np.linalg.norm(p[a] - p[b]) - edge) < 1e-12


# ---- disturbance and plant -------------------------------------------------
def test_disturbance_ranges(sc):
    d = Disturbance(sc, np.random.default_rng(3))
    n = sc.team.followers
    for arr, (lo, hi) in (
        (d.amplitude, (0.1, 0.5)),
        (d.frequency, (0.1, 1.0)),
        (d.phase, (0.0, 2 * math.pi)),
    ):
        assert arr.shape == (n, 3)
        assert np.all(arr >= lo) and np.all(arr <= hi)
    assert tuple(sc.disturbance.amplitude_mps2) == (0.1, 0.5)
    ts = np.linspace(0, 50, 501)
    acc = np.array([d.accel(t) for t in ts])
    assert np.all(np.abs(acc) <= d.amplitude + 1e-15)


def test_disturbance_increments_closed_form(sc):
    d = Disturbance(sc, np.random.default_rng(4))
    a, w, phi = d.amplitude, d.frequency, d.phase
    for t, h in ((0.0, 1e-3), (3.7, 1e-3), (12.0, 0.5)):
        dv, dp = d.increments(t, h)
        # The brief's textbook form (cancels at small w h, hence the loose-ish atol).
        dv_ref = (a / w) * (np.cos(w * t + phi) - np.cos(w * (t + h) + phi))
        dp_ref = (a / w) * h * np.cos(w * t + phi) - (a / w**2) * (np.sin(w * (t + h) + phi) - np.sin(w * t + phi))
        np.testing.assert_allclose(dv, dv_ref, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(dp, dp_ref, rtol=1e-6, atol=1e-15)


def test_disturbance_increments_full_precision(sc):
    # Independent reference: Gauss-Legendre quadrature of d (no cancellation), which
    # the textbook form cannot match at w h ~ 1e-4 (it keeps only ~1e-7 of dp).
    d = Disturbance(sc, np.random.default_rng(6))
    nodes, weights = np.polynomial.legendre.leggauss(24)
    for t, h in ((0.0, 1e-3), (3.7, 1e-3), (19.999, 1e-3), (12.0, 0.7)):
        dv, dp = d.increments(t, h)
        s = 0.5 * h * (nodes + 1.0)
        acc = np.array([d.accel(t + sk) for sk in s])  # (Q, N, 3)
        dv_q = 0.5 * h * np.einsum("q,qij->ij", weights, acc)
        dp_q = 0.5 * h * np.einsum("q,qij->ij", weights * (h - s), acc)
        scale_v, scale_p = d.amplitude * h, d.amplitude * h * h / 2
        assert np.max(np.abs(dv - dv_q) / scale_v) < 1e-12
        assert np.max(np.abs(dp - dp_q) / scale_p) < 1e-12


def _reference(world, u, t0, t1, p0, v0):
    n = world.n

    def rhs(t, y):
        v = y[3 * n :].reshape(n, 3)
        return np.concatenate([v.ravel(), (u + world.disturbance.accel(t)).ravel()])

    sol = solve_ivp(rhs, (t0, t1), np.concatenate([p0.ravel(), v0.ravel()]), method="DOP853", rtol=1e-11, atol=1e-13)
    assert sol.success
    y = sol.y[:, -1]
    return y[: 3 * n].reshape(n, 3), y[3 * n :].reshape(n, 3)


def test_exact_integrator_one_step(world):
    rng = np.random.default_rng(5)
    world.velocities = rng.normal(size=(world.n, 3))
    p0, v0 = world.positions.copy(), world.velocities.copy()
    u = rng.normal(size=(world.n, 3))
    world.step_plant(u)
    p_ref, v_ref = _reference(world, u, 0.0, world.dt, p0, v0)
    np.testing.assert_allclose(world.positions, p_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(world.velocities, v_ref, rtol=0, atol=1e-12)
    assert world.step == 1 and world.t == world.dt


def test_exact_integrator_1000_steps(world):
    u = np.tile([0.3, -0.2, 0.1], (world.n, 1)) * np.arange(1, world.n + 1)[:, None]
    p0, v0 = world.positions.copy(), world.velocities.copy()
    for _ in range(1000):
        world.step_plant(u)
    assert world.step == 1000
    assert world.t == 1000 * world.dt  # t = step * dt, no accumulated drift
    p_ref, v_ref = _reference(world, u, 0.0, world.t, p0, v0)
    np.testing.assert_allclose(world.positions, p_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(world.velocities, v_ref, rtol=0, atol=1e-9)


def test_step_plant_rejects_bad_u(world):
    for bad in (np.nan, np.inf, -np.inf):
        u = np.zeros((world.n, 3))
        u[2, 1] = bad
        with pytest.raises(ValueError, match="non-finite"):
            world.step_plant(u)
    with pytest.raises(ValueError):
        world.step_plant(np.zeros((world.n + 1, 3)))
    assert world.step == 0  # nothing moved
    with pytest.raises(ValueError):
        world.positions[0, 0] = 1.0  # read-only: assign instead


# ---- starts ------------------------------------------------------------------
def test_start_positions_respect_separation(sc):
    for seed in range(5):
        w = World(sc, seed=seed)
        b = sc.followers.start_box_m
        assert np.all(np.abs(w.positions) <= b)
        np.testing.assert_array_equal(w.velocities, 0.0)
        ff, fl = pairwise_min_distance(w.positions, w.leader_positions_true())
        assert ff > 2 * sc.team.radius_m + sc.followers.start_clearance_m
        assert fl > 2 * sc.team.radius_m + sc.followers.start_clearance_m
    sc2 = sc.replace(**{"followers.start_clearance_m": 1.0})
    w = World(sc2)
    ff, fl = pairwise_min_distance(w.positions, w.leader_positions_true())
    assert min(ff, fl) > 2 * sc.team.radius_m + 1.0


@pytest.mark.slow
def test_start_impossible_raises(sc):
    tiny = sc.replace(**{"followers.start_box_m": 0.2})
    with pytest.raises(ValueError, match="followers.start_box_m"):
        initial_follower_positions(tiny, np.random.default_rng(0), np.zeros((0, 3)))


def test_pairwise_min_distance():
    f = np.array([[0.0, 0, 0], [3.0, 0, 0], [0, 4.0, 0]])
    l = np.array([[0.0, 0, 1.5], [10.0, 0, 0]])
    ff, fl = pairwise_min_distance(f, l)
    assert ff == pytest.approx(3.0) and fl == pytest.approx(1.5)
    assert pairwise_min_distance(f[:1], l)[0] == math.inf


# ---- sensors -----------------------------------------------------------------
def test_observation_fields(sc, world):
    world.step_plant(np.ones((world.n, 3)))
    o = world.observe(4)
    assert o.follower == 4 and o.step == 1 and o.t == world.t
    np.testing.assert_array_equal(o.position, world.positions[4].astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(o.velocity, world.velocities[4].astype(np.float32).astype(np.float64))
    assert o.position.dtype == np.float64
    ls = sc.leader_sets[4]
    assert o.leader_positions.shape == (len(ls), 3)
    np.testing.assert_array_equal(o.leader_velocities, world.leader_velocities_true()[ls])
    assert len(world.observe_all()) == world.n
    with pytest.raises(IndexError):
        world.observe(world.n)
    sc_td = sc.replace(**{"sensing.leader_velocity": "differentiator", "sensing.leader_filter.kind": "tracking_differentiator"})
    assert World(sc_td).observe(0).leader_velocities.shape == (0, 3)


def test_noise_bounds_and_held(sc):
    sc100 = sc.replace(**{"sensing.leader_sensor_rate_hz": 100.0})
    w = World(sc100)
    a = sc.sensing.leader_noise_m
    ls = sc.leader_sets[4]
    noises = []
    for _ in range(35):
        o = w.observe(4)
        noises.append(o.leader_positions - w.leader_positions_true()[ls])
        w.step_plant(np.zeros((w.n, 3)))
    noises = np.array(noises)
    assert np.all(np.abs(noises) <= a + 1e-12)
    # 100 Hz sensor, 1 kHz steps: one sample held for 10 steps, then a fresh one.
    for k in range(35):
        np.testing.assert_allclose(noises[k], noises[10 * (k // 10)], rtol=0, atol=1e-12)
    for k in (0, 10, 20):
        assert not np.allclose(noises[k], noises[k + 10])
    # At the paper's 1 kHz rate every step is a new sample, spread over [-a, a].
    w = World(sc)
    samples = []
    for _ in range(400):
        o = w.observe(0)
        samples.append(o.leader_positions - w.leader_positions_true()[sc.leader_sets[0]])
        w.step_plant(np.zeros((w.n, 3)))
    samples = np.array(samples)
    assert np.all(np.abs(samples) <= a + 1e-12)
    assert samples.min() < -0.8 * a and samples.max() > 0.8 * a
    assert len(np.unique(samples[:, 0, 0])) == 400


def test_noise_independent_of_call_order_and_skips(sc):
    w1, w2, w3 = World(sc), World(sc), World(sc)
    u = np.zeros((w1.n, 3))
    for k in range(30):
        a3, a1 = w1.observe(3), w1.observe(1)
        b1, b3 = w2.observe(1), w2.observe(3)
        np.testing.assert_array_equal(a3.leader_positions, b3.leader_positions)
        np.testing.assert_array_equal(a1.leader_positions, b1.leader_positions)
        np.testing.assert_array_equal(a3.detections, b3.detections)
        for w in (w1, w2, w3):
            w.step_plant(u)
    # w3 was never observed until now: same sample as the others at this step.
    np.testing.assert_array_equal(w3.observe(1).leader_positions, w1.observe(1).leader_positions)
    np.testing.assert_array_equal(w3.observe(3).leader_positions, w2.observe(3).leader_positions)


def test_seed_determinism(sc):
    def trace(w):
        out = []
        rng = np.random.default_rng(9)
        for _ in range(20):
            obs = w.observe_all()
            out.append(np.concatenate([o.leader_positions.ravel() for o in obs]))
            w.step_plant(rng.normal(size=(w.n, 3)))
        return np.concatenate(out + [w.positions.ravel(), w.velocities.ravel()])

    a, b = World(sc), World(sc, seed=sc.seed)
    np.testing.assert_array_equal(a.leaders.waypoints, b.leaders.waypoints)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(trace(a), trace(b))
    c = World(sc, seed=sc.seed + 1)
    assert not np.allclose(c.leaders.waypoints, World(sc).leaders.waypoints)
    assert not np.allclose(c.positions, World(sc).positions)
    assert not np.allclose(c.disturbance.amplitude, World(sc).disturbance.amplitude)
    # Consumers are independent: noise level does not move the waypoints or starts.
    d = World(sc.replace(**{"sensing.leader_noise_m": 0.0}))
    np.testing.assert_array_equal(d.leaders.waypoints, World(sc).leaders.waypoints)
    np.testing.assert_array_equal(d.positions, World(sc).positions)
    np.testing.assert_array_equal(d.observe(2).leader_positions, d.leader_positions_true()[sc.leader_sets[2]])


def test_detections_within_radius(sc, world):
    d_r = sc.sensing.detection_radius_m
    lp = world.leader_positions_true()
    # Follower 0 beside leader 2, follower 1 near follower 0 (inside d_r), follower 2 just beyond d_r.
    pos = world.positions.copy()
    pos[0] = lp[2] + [0.6, 0.0, 0.0]
    pos[1] = pos[0] + [0.0, 0.7, 0.0]
    pos[2] = pos[0] + [0.0, 0.0, -(d_r + 0.01)]
    world.positions = pos
    o = world.observe(0)
    np.testing.assert_array_equal(o.detections, np.vstack([pos[1], lp[2]]))  # followers first, then leaders

    def brute(w, i):
        allc = np.vstack([w.positions, w.leader_positions_true()])
        keep = [j for j in range(len(allc)) if j != i and np.linalg.norm(allc[j] - w.positions[i]) <= d_r]
        return allc[keep].reshape(-1, 3)

    for i in range(world.n):
        np.testing.assert_array_equal(world.observe(i).detections, brute(world, i))
    rng = np.random.default_rng(11)
    for _ in range(50):
        world.step_plant(rng.normal(scale=5.0, size=(world.n, 3)))
        for i in range(world.n):
            det = world.observe(i).detections
            assert det.shape[1] == 3
            assert np.all(np.linalg.norm(det - world.positions[i], axis=1) <= d_r)
            np.testing.assert_array_equal(det, brute(world, i))


# ---- hull --------------------------------------------------------------------
def test_inside_hull(sc):
    edge = sc.leaders.edge_m
    c = np.array([1.0, -2.0, 0.5])
    v = c + tetrahedron_offsets(edge)
    np.testing.assert_allclose(hull_centre(v), c, rtol=0, atol=1e-12)
    assert inside_hull(c, v).tolist() == [True]
    pts = np.vstack([c, c + [50.0, 0, 0], c + 0.99 * (v - c), c + 1.01 * (v - c)])
    assert inside_hull(pts, v).tolist() == [True, False, True, True, True, True, False, False, False, False]
    # Inradius: the centre's distance to every face.
    r = hull_inradius(edge)
    assert r == pytest.approx(edge / (2 * math.sqrt(6)), rel=1e-15)
    for face in itertools.combinations(range(4), 3):
        a, b, d = v[list(face)]
        nrm = np.cross(b - a, d - a)
        assert abs(abs(np.dot(c - a, nrm)) / np.linalg.norm(nrm) - r) < 1e-12
    # A ball of radius just under r about the centre is inside; a point just past a face is not.
    rng = np.random.default_rng(12)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert inside_hull(c + 0.999 * r * dirs, v).all()
    opposite = v[0]  # face 1-2-3 is opposite vertex 0
    assert not inside_hull(c + 1.001 * r * (c - opposite) / np.linalg.norm(c - opposite), v)[0]


def test_explicit_initial_positions_are_used_and_checked_against_leaders():
    sc = load_scenario("paper")
    leaders0 = World(sc, 1).leader_positions_true()
    pts = [[4.0, 4.0, 4.0], [-4.0, 4.0, 4.0], [4.0, -4.0, 4.0], [4.0, 4.0, -4.0], [-4.0, -4.0, -4.0]]
    w = World(sc.replace(**{"followers.initial_positions_m": pts}), 1)
    np.testing.assert_array_equal(w.positions, np.array(pts))
    pts[0] = list(leaders0[0] + [0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="followers.initial_positions_m"):
        World(sc.replace(**{"followers.initial_positions_m": pts}), 1)


@pytest.mark.slow
@pytest.mark.parametrize("sensor_rate_hz", [1000.0, 300.0])
def test_the_leaders_sent_ahead_are_the_next_steps_observation_bit_for_bit(sensor_rate_hz):
    """observe_all(ahead=True) at step k carries what observe_all() gives at k + 1 (leaders only),
    across held-noise samples and leader-spline blocks, and looking ahead changes nothing later."""
    base = load_scenario("paper-tuned").replace(**{"sensing.leader_sensor_rate_hz": sensor_rate_hz})
    looking, plain = World(base, 5), World(base, 5)
    rng = np.random.default_rng(0)
    prev = None
    for k in range(1100):  # past the 1024-step leader-spline and noise blocks
        obs = looking.observe_all(ahead=True)
        ref = plain.observe_all()
        for a, b in zip(obs, ref):
            assert a.leader_positions.tobytes() == b.leader_positions.tobytes()
            assert a.position.tobytes() == b.position.tobytes() and b.ahead is None
        if prev is not None:
            for p, b in zip(prev, ref):
                assert p.ahead.t == b.t
                assert p.ahead.leader_positions.tobytes() == b.leader_positions.tobytes(), k
                assert p.ahead.leader_velocities.tobytes() == b.leader_velocities.tobytes(), k
        prev = obs
        u = rng.normal(size=(base.team.followers, 3))
        looking.step_plant(u)
        plain.step_plant(u)


def _gathering_u(world: World) -> np.ndarray:
    """A plain PD pull of every follower to one point near the leaders: they meet, so they detect each other."""
    goal = world.leader_positions_true().mean(axis=0)
    return -4.0 * (world.positions - goal) - 3.0 * world.velocities


class _SensorModel:
    """The sensor model as documented, rebuilt here from the world's ground truth: follower i's noise is
    stream i of SeedSequence(seed).spawn(4)[3].spawn(N), uniform in [-a, a], drawn in blocks of
    NOISE_BLOCK samples and indexed by sample number floor(t f_s); it observes its leaders' true
    positions plus that noise, their velocity when measured, and the centres within d_r but itself."""

    NOISE_BLOCK = 1024

    def __init__(self, sc, seed: int):
        self.sc = sc
        streams = np.random.SeedSequence(seed).spawn(4)[3].spawn(sc.team.followers)
        self.rngs = [np.random.default_rng(s) for s in streams]
        self.blocks: list[list[np.ndarray]] = [[] for _ in streams]

    def noise(self, i: int, s: int) -> np.ndarray:
        blk, row = divmod(s, self.NOISE_BLOCK)
        a = self.sc.sensing.leader_noise_m
        while len(self.blocks[i]) <= blk:
            self.blocks[i].append(self.rngs[i].uniform(-a, a, size=(self.NOISE_BLOCK, len(self.sc.leader_sets[i]), 3)))
        return self.blocks[i][blk][row]

    def leaders(self, world: World, i: int) -> tuple[np.ndarray, np.ndarray]:
        ids = list(self.sc.leader_sets[i])
        s = math.floor(world.t * self.sc.sensing.leader_sensor_rate_hz + 1e-9)
        lp = world.leader_positions_true()[ids] + self.noise(i, s)
        measured = self.sc.sensing.leader_velocity == "measured"
        return lp, (world.leader_velocities_true()[ids] if measured else np.zeros((0, 3)))

    def detections(self, world: World, i: int) -> np.ndarray:
        centres = np.concatenate((world.positions, world.leader_positions_true()))
        d_r = self.sc.sensing.detection_radius_m
        return np.array([c for j, c in enumerate(centres) if j != i and math.dist(world.positions[i], c) <= d_r]
                        ).reshape(-1, 3)


@pytest.mark.slow
@pytest.mark.parametrize("sensor_rate_hz,velocity", [(1000.0, "measured"), (300.0, "differentiator")])
def test_every_observation_is_the_documented_sensor_model_bit_for_bit(sensor_rate_hz, velocity):
    """World.observe_team (the sim server's one pass; observe and observe_all unstack it) against the
    sensor model rebuilt from the ground truth, with and without the look-ahead (which carries the
    next step's leaders), across held-noise samples and the 1024-step noise and spline blocks."""
    over = {"sensing.leader_sensor_rate_hz": sensor_rate_hz, "sensing.leader_velocity": velocity}
    if velocity == "differentiator":
        over["sensing.leader_filter.kind"] = "tracking_differentiator"
    base = load_scenario("paper-tuned").replace(**over)
    world, model = World(base, 6), _SensorModel(base, 6)
    detected = 0
    pending = None  # the look-ahead of the step before: this step's leaders, as observed now
    for k in range(1300):
        ahead = k % 5 != 4
        team = world.observe_team(ahead=ahead)
        obs = world.observe_all(ahead=ahead)
        assert len(obs) == base.team.followers
        for i, got in enumerate(obs):
            lp, lv = model.leaders(world, i)
            assert (got.follower, got.step, got.t) == (i, k, k * base.dt)
            want = {"position": world.positions[i].astype(np.float32).astype(np.float64),
                    "velocity": world.velocities[i].astype(np.float32).astype(np.float64),
                    "detections": model.detections(world, i), "leader_positions": lp, "leader_velocities": lv}
            for f, b in want.items():
                a = getattr(got, f)
                assert a.shape == b.shape and a.tobytes() == b.tobytes(), (k, i, f)
            assert team.observation(i).leader_positions.tobytes() == lp.tobytes()
            if pending is not None:
                t1, lp1, lv1 = pending[i]
                assert t1 == got.t and lp1.tobytes() == lp.tobytes() and lv1.tobytes() == lv.tobytes(), (k, i)
            assert (got.ahead is None) == (not ahead)
        pending = [(o.ahead.t, o.ahead.leader_positions, o.ahead.leader_velocities) for o in obs] if ahead else None
        detected += len(team.detections)
        world.step_plant(_gathering_u(world))
    assert detected > 300  # the detections were exercised, not only empty blocks


def test_step_and_observe_is_step_plant_then_observe_team_bit_for_bit():
    """The sim server's one-pass step (World.step_and_observe) gives step_plant's state and observe_team's
    observation, every array bit for bit, with and without the look-ahead, across the leader and noise blocks;
    a non-finite u is refused alike, naming the follower."""
    sc = load_scenario("paper-tuned", duration_s=2.2)
    a, b = World(sc, 7), World(sc, 7)
    rng = np.random.default_rng(7)
    for k in range(sc.steps):
        u = rng.normal(size=(sc.team.followers, 3))
        ahead = k % 3 != 0 and k + 1 < sc.steps
        a.step_plant(u)
        want = a.observe_team(ahead=ahead)
        got = b.step_and_observe(u, ahead=ahead)
        assert (got.step, got.t, got.ahead_t) == (want.step, want.t, want.ahead_t)
        for name in ("position", "velocity", "detections", "detection_counts", "leader_rows", "leader_counts"):
            x, y = np.asarray(getattr(got, name)), np.asarray(getattr(want, name))
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), (k, name)
        assert a.positions.tobytes() == b.positions.tobytes() and a.velocities.tobytes() == b.velocities.tobytes()
        assert a.leader_positions_true().tobytes() == b.leader_positions_true().tobytes()
    bad = np.zeros((sc.team.followers, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"follower\(s\) \[2\]"):
        b.step_and_observe(bad)
