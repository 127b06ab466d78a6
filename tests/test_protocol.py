"""The wire contract: key expressions, codecs (round trips and known bytes), frames, rejections."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import zenoh

from protocol import wire
from protocol.keys import RunKeys, follower_name, parse_follower_name
from protocol.messages import ConsensusMessage, FollowerObservation, FollowerStatus, LeaderLookahead
from protocol.scenario import load_scenario
from sim_server.world import World
from tests.mavlink_samples import bad_setpoints


def test_keys_follow_the_paper_ids_and_match_as_intended():
    k = RunKeys("r1")
    assert follower_name(0) == "f1" and parse_follower_name("f5") == 4
    assert k.estimate(2) == "corral/r1/f3/estimate"
    every = zenoh.KeyExpr(k.all_setpoints())
    for i in range(5):
        assert every.includes(zenoh.KeyExpr(k.setpoint(i)))
        assert not every.intersects(zenoh.KeyExpr(k.estimate(i)))
        assert not zenoh.KeyExpr(k.estimate(i)).intersects(zenoh.KeyExpr(k.estimate(i + 1)))
        assert k.follower_of(k.sensors(i)) == i
    assert zenoh.KeyExpr(k.all_alive()).includes(zenoh.KeyExpr(k.alive("f2")))
    # runs never hear each other
    assert not zenoh.KeyExpr(RunKeys("r2").all_setpoints()).intersects(every)
    for bad in ("a/b", "*", "", "x" * 65):
        with pytest.raises(ValueError, match="run id"):
            RunKeys(bad)
    with pytest.raises(ValueError, match="follower name"):
        parse_follower_name("f0")


def test_world_to_ned_is_an_exact_involution():
    rng = np.random.default_rng(0)
    for v in rng.normal(size=(100, 3)) * 10:
        ned = wire.world_to_ned(v)
        assert ned == (v[1], v[0], -v[2])  # east/north swap, up -> down
        assert wire.ned_to_world(ned) == tuple(v)
    # float32 fields: rounding commutes with the swap and sign, so a MAVLink round trip is float32 rounding only
    f32 = np.float32
    v = np.array([0.1, -2.7, 3.3])
    ep = wire.MavlinkEndpoint(system=1, component=wire.ONBOARD_COMPONENT)
    u = wire.decode_setpoint(wire.encode_setpoint(ep, follower=0, t=0.0, accel=v), ep, follower=0)
    assert u.tolist() == [float(f32(x)) for x in v]


def test_setpoint_known_bytes():
    """SET_POSITION_TARGET_LOCAL_NED, MAVLink 2, field by field (payload is sorted by field size)."""
    ep = wire.MavlinkEndpoint(system=3, component=wire.ONBOARD_COMPONENT)
    buf = wire.encode_setpoint(ep, follower=2, t=0.005, accel=[2.5, 1.5, 3.5])  # world: east 2.5, north 1.5, up 3.5
    assert buf[0] == 0xFD  # MAVLink 2 magic
    length, incompat, compat, seq, sysid, compid = buf[1:7]
    msgid = int.from_bytes(buf[7:10], "little")
    assert (incompat, compat, seq, sysid, compid, msgid) == (0, 0, 0, 3, 191, 84)
    payload = buf[10:10 + length]
    payload = payload + bytes(53 - len(payload))  # MAVLink 2 trims trailing zeros
    boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate, type_mask, tsys, tcomp, frame = struct.unpack(
        "<I11fHBBB", payload)
    assert boot_ms == 5
    assert (x, y, z, vx, vy, vz, yaw, yaw_rate) == (0,) * 8
    assert (afx, afy, afz) == (1.5, 2.5, -3.5)  # NED: north, east, down
    assert type_mask == 3135 == 0x0C3F
    assert (tsys, tcomp, frame) == (3, 1, 1)  # follower 3's autopilot, MAV_FRAME_LOCAL_NED
    assert len(buf) == 10 + length + 2


def test_every_setpoint_packs_as_a_freshly_built_pymavlink_message():
    """encode_setpoint frames the message itself: the bytes must be pymavlink's pack of a new message,
    for any endpoint and sequence number, zeros and float32 overflow included; a signing endpoint's
    frames are pymavlink's own (signed, 13 bytes longer)."""
    rng = np.random.default_rng(7)
    specials = [np.zeros(3), np.array([0.0, -0.0, 1e-45]), np.array([3.4e38, -3.4e38, 1e-300])]
    for system, component, seq in ((3, wire.ONBOARD_COMPONENT, 0), (1, 1, 255), (250, 191, 17)):
        ep = wire.MavlinkEndpoint(system=system, component=component)
        ref = wire.MavlinkEndpoint(system=system, component=component)
        ep.mav.seq = ref.mav.seq = seq
        for n in range(200):
            follower, t = int(rng.integers(0, 5)), float(rng.uniform(0.0, 5e6))
            accel = specials[n] if n < len(specials) else rng.normal(size=3) * 10.0 ** rng.integers(-3, 3)
            an, ae, ad = wire.world_to_ned(accel)
            fresh = ref.mav.set_position_target_local_ned_encode(
                int(round(t * 1000.0)) & 0xFFFFFFFF, follower + 1, wire.AUTOPILOT_COMPONENT, wire.MAV_FRAME_LOCAL_NED,
                wire.ACCEL_ONLY_TYPE_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, an, ae, ad, 0.0, 0.0).pack(ref.mav)
            assert wire.encode_setpoint(ep, follower=follower, t=t, accel=accel) == fresh
    for huge in (3.5e38, -1e300):  # beyond float32: refused by both, never sent as inf
        with pytest.raises(OverflowError):
            ref.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 3135, 0, 0, 0, 0, 0, 0, huge, 0, 0, 0, 0).pack(ref.mav)
        with pytest.raises(OverflowError):
            wire.encode_setpoint(ep, follower=0, t=0.0, accel=[0.0, huge, 0.0])
    signed = wire.MavlinkEndpoint(system=2, component=wire.ONBOARD_COMPONENT)
    signed.mav.signing.secret_key = bytes(range(32))
    signed.mav.signing.sign_outgoing = True
    signed.mav.signing.link_id = 1
    signed.mav.signing.timestamp = 1000
    buf = wire.encode_setpoint(signed, follower=1, t=0.25, accel=[1.0, 2.0, 3.0])
    plain = wire.encode_setpoint(wire.MavlinkEndpoint(system=2, component=wire.ONBOARD_COMPONENT),
                                 follower=1, t=0.25, accel=[1.0, 2.0, 3.0])
    assert buf[2] & 0x01 and len(buf) == len(plain) + 13  # MAVLINK_IFLAG_SIGNED, a 13-byte signature
    assert buf[10:-15] == plain[10:-2]  # the same payload
    assert signed.mav.signing.timestamp > 1000  # pymavlink signed it (its timestamp moved on)


@pytest.mark.parametrize("reason", sorted(set(bad_setpoints()) - {"valid"}))
def test_bad_setpoints_are_refused_by_reason(reason):
    ep = wire.MavlinkEndpoint(system=250, component=1)
    with pytest.raises(wire.WireError) as err:
        wire.decode_setpoint(bad_setpoints()[reason], ep, follower=0)
    assert err.value.reason == reason


@pytest.mark.parametrize("ahead", [False, True])
def test_sensors_round_trip_exactly(ahead):
    sc = load_scenario("paper-tuned")
    w = World(sc, 2)
    w.step_plant(np.ones((5, 3)))
    ep = wire.MavlinkEndpoint(system=250, component=1)
    for obs in w.observe_all(ahead=ahead):
        back = wire.decode_sensors(wire.encode_sensors(obs, ep), ep)
        assert (back.follower, back.step, back.t) == (obs.follower, obs.step, obs.t)
        for f in ("position", "velocity", "detections", "leader_positions", "leader_velocities"):
            a, b = getattr(obs, f), getattr(back, f)
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), f
        assert (back.ahead is None) == (not ahead)
        if ahead:
            assert back.ahead.t == obs.ahead.t == 2 * sc.dt
            for f in ("leader_positions", "leader_velocities"):
                a, b = getattr(obs.ahead, f), getattr(back.ahead, f)
                assert a.shape == b.shape and a.tobytes() == b.tobytes(), f


def test_sensors_with_a_bad_lookahead_flag_or_trailing_bytes_are_refused():
    sc = load_scenario("paper-tuned")
    ep = wire.MavlinkEndpoint(system=250, component=1)
    obs = World(sc, 2).observe_all()[0]
    buf = wire.encode_sensors(obs, ep)
    flen = struct.unpack_from("<H", buf, 12 + 8)[0]  # header, t, then the MAVLink frame's length
    counts = 12 + 10 + flen  # <HHHBdHH: three row counts, the look-ahead flag, t_{k+1}, two more counts
    n_det, n_lp, n_lv, flag, t1, n_lp1, n_lv1 = struct.unpack_from("<HHHBdHH", buf, counts)
    assert (n_det, n_lp, n_lv) == (len(obs.detections), len(obs.leader_positions), len(obs.leader_velocities))
    assert (flag, t1, n_lp1, n_lv1) == (0, 0.0, 0, 0)
    assert len(buf) == counts + 19 + 24 * (n_det + n_lp + n_lv)
    at = counts + 6
    for bad in (buf[:at] + bytes([2]) + buf[at + 1:], buf + b"\0", buf[:-1],
                buf[:counts + 15] + struct.pack("<H", 1) + buf[counts + 17:]):  # look-ahead rows without the flag
        with pytest.raises(wire.WireError) as err:
            wire.decode_sensors(bad, ep)
        assert err.value.reason in ("malformed", "truncated")


def test_the_sensors_rows_are_refused_exactly_when_a_number_is_past_its_bound():
    """read_sensors checks the rows on Python floats (sum, max, min over slices): it must refuse exactly the
    sensors whose rows an element-wise reading refuses (a position row outside the arena, any row above the
    speed limit, any NaN or infinity), for the same reason, on random rows placed at and around the bounds."""
    from protocol.limits import WireLimits

    sc = load_scenario("paper-tuned")
    lim = WireLimits.from_scenario(sc)
    ep = wire.MavlinkEndpoint(system=1, component=wire.ONBOARD_COMPONENT)
    box, speed = lim.position_m, lim.speed_mps
    rng = np.random.default_rng(18)
    odd = [box, -box, np.nextafter(box, np.inf), speed, -np.nextafter(speed, np.inf), 1e308, np.nan, np.inf, -np.inf]
    seen = set()
    for n in range(400):
        counts = [int(rng.integers(0, 4)) for _ in range(5)]  # detections, leader p, v, next p, next v
        blocks = [rng.uniform(-1.0, 1.0, size=(c, 3)) * (box if b in (0, 1, 3) else speed)
                  for b, c in enumerate(counts)]
        for _ in range(int(rng.integers(0, 3))):  # a few numbers at, just past or far past a bound, or not finite
            b = int(rng.integers(0, 5))
            if counts[b]:
                blocks[b][rng.integers(0, counts[b]), rng.integers(0, 3)] = odd[rng.integers(0, len(odd))]
        det, lp, lv, lp1, lv1 = blocks
        k = 3
        obs = FollowerObservation(follower=0, step=k, t=lim.time_of(k), position=np.zeros(3), velocity=np.zeros(3),
                                  detections=det, leader_positions=lp, leader_velocities=lv,
                                  ahead=LeaderLookahead(lim.time_of(k + 1), lp1, lv1))
        rows = np.concatenate(blocks)
        with np.errstate(invalid="ignore"):
            finite = bool(np.isfinite(rows).all())
            ok = finite and all((np.abs(blk) <= bound).all() for blk, bound in
                                zip(blocks, (box, box, speed, box, speed)))
        buf = wire.encode_sensors(obs, ep)
        if ok:
            got = wire.read_sensors(buf, ep, limits=lim, follower=0)
            assert np.concatenate([got[5], got[6], got[7], *got[8][1:]]).tobytes() == rows.tobytes()
        else:
            with pytest.raises(wire.WireError) as err:
                wire.read_sensors(buf, ep, limits=lim, follower=0)
            assert err.value.reason == ("out_of_bounds" if finite else "nonfinite")
        seen.add((ok, finite))
    assert seen == {(True, True), (False, True), (False, False)}  # each case came up


def test_estimate_status_hello_round_trip_and_refusals():
    msg = ConsensusMessage(follower=3, step=77, estimate=np.array([1 / 3, -2.0, 1e-300]),
                           drift=np.array([np.pi, 0.0, -0.0]), degree=4)
    back, ex = wire.decode_estimate(wire.encode_estimate(msg, 2))
    assert ex == 2 and back.follower == 3 and back.step == 77 and back.degree == 4
    assert back.estimate.tobytes() == msg.estimate.tobytes() and back.drift.tobytes() == msg.drift.tobytes()
    st = FollowerStatus(estimate=np.array([1.0, 2, 3]), leader_average=np.array([4.0, 5, 6]), distance_error=0.1,
                        distance_funnel=0.2, velocity_error=0.3, velocity_funnel=0.4, command=np.array([7.0, 8, 9]),
                        repulsive_velocity=np.array([0.5, 0.6, 0.7]), consensus_ratio=0.8)
    counters = {"distance_breaches": 3, "consensus_breaches": 1, "worst_distance_ratio": 0.97}
    h, st2, c2 = wire.decode_status(wire.encode_status(follower=1, step=9, status=st, counters=counters))
    assert (h.follower, h.step) == (1, 9) and st2.distance_funnel == 0.2 and st2.command.tolist() == [7, 8, 9]
    assert c2["distance_breaches"] == 3 and c2["velocity_breaches"] == 0 and c2["worst_distance_ratio"] == 0.97
    assert wire.decode_hello(wire.encode_hello(4, [0, 2])) == (4, [0, 2])
    est = wire.encode_estimate(msg)
    with pytest.raises(wire.WireError, match="wrong_kind"):
        wire.decode_hello(est)
    with pytest.raises(wire.WireError, match="bad_version"):
        wire.decode_estimate(est[:2] + bytes([99]) + est[3:])
    with pytest.raises(wire.WireError, match="truncated"):
        wire.decode_estimate(est[:-1])
    with pytest.raises(wire.WireError, match="bad_magic"):
        wire.decode_estimate(b"XX" + est[2:])
    assert wire.parse_progress(wire.format_progress(1.5, 0.9, 0.5, 0.25)) == (1.5, 0.9, 0.5, 0.25)
    assert wire.parse_progress("hello") is None


@pytest.mark.slow
def test_pre_assigned_endpoints_are_distinct_and_outside_the_ephemeral_range():
    """A launcher draws one endpoint per follower before any of them binds: no two may be the same port.

    1000 independent uniform draws from the ~27,000 ports would repeat one with probability 1 - 1e-8.
    """
    from protocol.plumbing.ports import ephemeral_range
    from protocol.plumbing.ports import free_loopback_endpoint

    lo, hi = ephemeral_range()
    ports = [int(free_loopback_endpoint().rsplit(":", 1)[1]) for _ in range(1000)]
    assert len(set(ports)) == len(ports)
    assert not any(lo <= p <= hi for p in ports)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-tuned", "paper"])
def test_the_team_sensors_are_encode_sensors_byte_for_byte(scenario):
    """The sim server's path (World.observe_team + wire.encode_sensors_team, which frames LOCAL_POSITION_NED
    itself) sends exactly the bytes of encode_sensors(observe_all()) with pymavlink: over a closed loop
    whose followers meet (detections), past the 1024-step noise block, with other sequence numbers and
    with payloads whose trailing zero bytes MAVLink 2 trims (down to the one byte it always keeps)."""
    sc = load_scenario(scenario)
    team_world, plain = World(sc, 7), World(sc, 7)
    fast = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
    ref = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
    lengths = set()
    for k in range(1100):
        if k == 0:  # velocities (0, 0, -0.0): +0.0 in NED, trimmed; follower 5 also at (0, 0, -0.0): all zero at t = 0
            still = np.array([0.0, 0.0, -0.0])
            for w in (team_world, plain):
                pos = w.positions.copy()
                pos[4] = still
                w.positions = pos
                w.velocities = np.tile(still, (5, 1))
        if k in (3, 700):
            fast.mav.seq = ref.mav.seq = 41 * k % 256
        ahead = k % 9 != 8
        got = wire.encode_sensors_team(team_world.observe_team(ahead=ahead), fast)
        assert got == [wire.encode_sensors(o, ref) for o in plain.observe_all(ahead=ahead)], k
        lengths |= {b[20] for b in got}  # the LOCAL_POSITION_NED frame length: 12 + payload bytes
        u = -4.0 * (plain.positions - plain.leader_positions_true().mean(axis=0)) - 3.0 * plain.velocities
        team_world.step_plant(u)
        plain.step_plant(u)
    assert {12 + 1, 12 + 16, 12 + 28} <= lengths


def test_the_servers_setpoint_and_status_readers_agree_with_the_decoders_and_refuse_alike():
    ep = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
    fep = wire.MavlinkEndpoint(system=3, component=wire.ONBOARD_COMPONENT)
    for accel in ([0.1, -2.7, 3.3], [0.0, -0.0, 1e-30], [2.5e3, 1.5, -3.5]):
        buf = wire.encode_setpoint(fep, follower=2, t=1.234, accel=accel)
        assert wire.read_setpoint(buf, ep, follower=2) == tuple(wire.decode_setpoint(buf, ep, follower=2).tolist())
    samples = bad_setpoints(system=3)
    assert wire.read_setpoint(samples.pop("valid"), ep, follower=2) == tuple(
        np.float32(x) for x in (0.2, 0.1, -0.3))  # world (east, north, up) from NED (0.1, 0.2, 0.3)
    good = wire.encode_setpoint(fep, follower=2, t=0.0, accel=[1.0, 2.0, 3.0])
    samples["undecodable"] = good[:-1] + bytes([good[-1] ^ 1])  # full length, bad CRC
    samples["wrong_target"] = good  # addressed to follower 2's vehicle, read as follower 1's
    for reason, buf in samples.items():
        with pytest.raises(wire.WireError) as err:
            wire.read_setpoint(buf, ep, follower=2 if reason != "wrong_target" else 1)
        assert err.value.reason == reason

    st = FollowerStatus(estimate=np.array([1 / 3, 2, 3]), leader_average=np.array([4.0, 5, 6]), distance_error=0.1,
                        distance_funnel=0.2, velocity_error=0.3, velocity_funnel=0.4, command=np.array([7.0, 8, 9]),
                        repulsive_velocity=np.array([0.5, 0.6, 0.7]), consensus_ratio=0.8)
    bufs = [wire.encode_status(follower=i, step=9, status=st, counters={"contacts": i}) for i in range(3)]
    team = wire.decode_team_status([wire.check_status(b, follower=i, step=9) for i, b in enumerate(bufs)])
    assert len(team) == 3
    for i, b in enumerate(bufs):
        one = wire.decode_status(b)[1]
        for f in FollowerStatus.__slots__:
            assert np.asarray(getattr(team.status(i), f)).tobytes() == np.asarray(getattr(one, f)).tobytes(), f
    est = wire.encode_estimate(ConsensusMessage(follower=0, step=9, estimate=np.zeros(3), drift=np.zeros(3), degree=1))
    for reason, buf, follower, step in [
            ("truncated", bufs[0][:-1], 0, 9), ("truncated", b"", 0, 9), ("bad_magic", b"XX" + bufs[0][2:], 0, 9),
            ("bad_version", bufs[0][:2] + bytes([9]) + bufs[0][3:], 0, 9), ("wrong_kind", est, 0, 9),
            ("wrong_follower", bufs[1], 0, 9), ("stale_step", bufs[0], 0, 10), ("future_step", bufs[0], 0, 8)]:
        with pytest.raises(wire.WireError) as err:
            wire.check_status(buf, follower=follower, step=step)
        assert err.value.reason == reason


def _flip_a_bit(rng, frame: bytes) -> bytes:
    b = bytearray(frame)
    b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)


def test_the_one_call_mavlink_readers_agree_with_pymavlink_on_good_trimmed_and_corrupted_frames():
    """wire.read_setpoint (server) and the LOCAL_POSITION_NED reader of wire.read_sensors (follower) take
    whole unsigned frames in one struct call: each frame they accept, pymavlink accepts with the same
    numbers, and each one they do not goes to pymavlink (so refusals keep its verdict)."""
    rng = np.random.default_rng(11)
    server = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
    vehicle = wire.MavlinkEndpoint(system=3, component=wire.ONBOARD_COMPONENT)
    parser = wire.MavlinkEndpoint(system=9, component=1)
    fast = {"setpoint": 0, "lpn": 0}
    for i in range(1500):
        accel = rng.normal(size=3) * 10.0
        if i % 9 == 0:
            accel[:] = 0.0
        sp = wire.encode_setpoint(vehicle, follower=2, t=float(rng.uniform(0, 50)), accel=accel)
        v = rng.normal(size=6).astype(np.float32).astype(np.float64)
        if i % 7 == 0:
            v[3:] = 0.0  # trailing zeros: a trimmed payload, which only pymavlink reads
        lpn = server.mav.local_position_ned_encode(int(rng.integers(0, 2**32)), *v).pack(server.mav)
        if i % 3 == 0:
            sp, lpn = _flip_a_bit(rng, sp), _flip_a_bit(rng, lpn)
        try:
            want = tuple(wire.decode_setpoint(sp, server, follower=2).tolist())
        except wire.WireError as err:
            want = err.reason
        try:
            got = wire.read_setpoint(sp, server, follower=2)
        except wire.WireError as err:
            got = err.reason
        assert got == want
        ned = wire._read_local_position(lpn)
        if ned is not None:
            msg = parser.decode(lpn, "lpn")
            assert msg.get_type() == "LOCAL_POSITION_NED"
            assert tuple(ned) == (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            fast["lpn"] += 1
        fast["setpoint"] += isinstance(want, tuple)
    assert fast["lpn"] > 500 and fast["setpoint"] > 500  # the fast paths were exercised, not only the fallbacks


def test_the_lockstep_scheduling_helpers_apply_in_a_child_and_a_refusal_is_not_fatal(monkeypatch):
    import os
    import subprocess
    import sys

    from protocol.plumbing import scheduling as transport

    code = ("import os; from protocol.plumbing.scheduling import batch_scheduling, pin_to_one_cpu, normal_scheduling; "
            "b = batch_scheduling(); cpu = pin_to_one_cpu(3); p = os.sched_getscheduler(0); normal_scheduling(); "
            "print(b, cpu, p == os.SCHED_BATCH, os.sched_getscheduler(0) == os.SCHED_OTHER, sorted(os.sched_getaffinity(0)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    cpus = sorted(os.sched_getaffinity(0))
    assert out.stdout.strip().split(None, 4) == ["True", str(cpus[3 % len(cpus)]), "True", "True",
                                         str([cpus[3 % len(cpus)]])]

    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")  # what a sandbox's syscall filter answers

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    assert transport.batch_scheduling() is False and transport.pin_to_one_cpu(0) == -1
    transport.normal_scheduling()  # nothing to undo, and no error
    assert transport.schedule_follower("pinned", 2) == ["SCHED_BATCH", "CPU affinity"]
    assert transport.schedule_follower("batch", 2) == ["SCHED_BATCH"]
    assert transport.schedule_follower("normal", 2) == []  # asks for nothing, so nothing is refused
    refused = transport.schedule_server_threads("pinned")
    assert refused == ["SCHED_BATCH"]
    transport.restore_serving_thread("pinned", refused)  # nothing was changed, so nothing to set back


def test_a_child_reports_its_own_peak_rss_not_its_parents():
    # getrusage's ru_maxrss would carry this process's 400 MiB over to the child it forks
    import subprocess
    import sys

    ballast = bytearray(400 * 1024 * 1024)  # zero-filled, so every page is resident
    code = "from protocol.plumbing.resources import peak_rss_mib; import resource; " \
           "print(peak_rss_mib(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    own, inherited = (float(x) for x in out.stdout.split())
    assert len(ballast) and own < 200.0 < 400.0 <= inherited


def test_the_servers_compiled_answer_reader_accepts_exactly_what_the_python_readers_accept():
    """protocol.wire_team.read_answer (the sim server's pass over one follower's setpoint and STATUS) against
    wire.read_setpoint + wire.check_status with the scenario's limits, on valid answers, every malformed
    setpoint of tests/mavlink_samples, single-byte corruptions and random numbers (NaN, inf, out of bounds):
    it never accepts what they refuse, accepts what they accept (so the fast path is the one taken), and
    reads the same acceleration, bit for bit."""
    from protocol.limits import WireLimits
    from protocol.wire_team import read_answer

    sc = load_scenario("paper-tuned")
    lim = WireLimits.from_scenario(sc)
    spec, bounds = wire.answer_spec(), wire.answer_bounds(lim)
    server = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
    rng = np.random.default_rng(18)
    special = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e300, lim.position_m, lim.accel_mps2 / 2, lim.accel_mps2 * 2]

    def number(scale: float) -> float:
        return float(rng.choice(special)) if spice and rng.random() < 0.1 else float(rng.normal() * scale)

    answers = []
    for trial in range(1500):
        spice = rng.random() < 0.4  # some numbers of this answer special
        i = int(rng.integers(3))
        ep = wire.MavlinkEndpoint(system=i + 1, component=wire.ONBOARD_COMPONENT)
        ep.mav.seq = int(rng.integers(256))
        accel = [x if abs(x) < 1e30 or not np.isfinite(x) else 1e30 for x in (number(lim.accel_mps2 / 3) for _ in range(3))]
        n, e, d = wire.world_to_ned(accel)
        sp = ep.mav.set_position_target_local_ned_encode(
            int(rng.integers(2 ** 32)), i + 1, wire.AUTOPILOT_COMPONENT, wire.MAV_FRAME_LOCAL_NED,
            wire.ACCEL_ONLY_TYPE_MASK, 0, 0, 0, 0, 0, 0, n, e, d, 0, 0).pack(ep.mav)
        values = [number(lim.position_m / 4) for _ in range(6)] + [number(1.0) for _ in range(11)]
        counters = {"worst_distance_ratio": number(1.0)}
        step = int(rng.integers(lim.steps + 2))
        st = wire.encode_status_values(follower=int(rng.choice([i, i, i, i + 1])), step=step, values=values,
                                       counters=counters)
        if trial % 3 == 1:  # one byte of either message corrupted
            which = rng.integers(2)
            buf = bytearray(sp if which == 0 else st)
            buf[int(rng.integers(len(buf)))] ^= 1 << int(rng.integers(8))
            sp, st = (bytes(buf), st) if which == 0 else (sp, bytes(buf))
        answers.append((sp, st, i, step if trial % 5 else step + 1))
    answers += [(sp, answers[0][1], 0, answers[0][3]) for sp in bad_setpoints().values()]
    answers.append((answers[0][0][:-1], answers[0][1], 0, answers[0][3]))  # truncated
    accepted = 0
    for sp, st, i, step in answers:
        out = np.full(3, np.nan)
        fast = read_answer(sp, st, i, step, spec, bounds, out)
        try:
            u = wire.read_setpoint(sp, server, follower=i, limits=lim)
            wire.check_status(st, follower=i, step=step, limits=lim)
            slow = True
        except wire.WireError:
            slow = False
        assert fast == slow, (sp, st, i, step)
        if fast:
            accepted += 1
            assert np.array(u).tobytes() == out.tobytes()
    assert 200 < accepted < len(answers) - 200  # both outcomes well represented


def _follower_kernels(compiled: bool) -> dict:
    """protocol.wire_kernels as a follower runs them (compiled by agents.jit), or as the plain functions they are."""
    from agents.jit import kernel
    from protocol import wire_kernels

    fns = {name: getattr(wire_kernels, name) for name in wire_kernels.KERNELS}
    return {name: kernel(fn) for name, fn in fns.items()} if compiled else fns


def _verdict(call) -> tuple:
    """("ok", what ``call`` returns), or (the refusal's reason, None)."""
    try:
        return "ok", call()
    except wire.WireError as err:
        return err.reason, None


def _same_sensors(a: tuple, b: tuple) -> bool:
    """Two read_sensors results equal bit for bit (the times' signs included, every array's shape and bytes)."""
    def arrays_equal(x, y):
        return x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()

    if a[:2] != b[:2] or struct.pack("<d", a[2]) != struct.pack("<d", b[2]):
        return False
    if not all(arrays_equal(x, y) for x, y in zip(a[3:8], b[3:8])):
        return False
    if a[8] is None or b[8] is None:
        return a[8] is None and b[8] is None
    return struct.pack("<d", a[8][0]) == struct.pack("<d", b[8][0]) and all(
        arrays_equal(x, y) for x, y in zip(a[8][1:], b[8][1:]))


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_the_followers_compiled_sensors_reader_accepts_exactly_what_the_python_reader_accepts(compiled):
    """protocol.wire_kernels.read_sensors (a follower's reader of its SENSORS, in wire.FollowerCodec) against
    wire.read_sensors with the limits and the addressee, then check_step, on the server's own frames (trimmed
    payloads included) with numbers at, just past and far past their bounds, NaN, infinities, other steps,
    times, addressees and row counts, and single-bit corruptions: it never accepts what they refuse, takes
    every whole frame they accept, and gives the same numbers bit for bit; through the codec (the kernel, then
    the Python readers) every message gets their verdict, each refusal its reason."""
    import dataclasses

    from protocol.limits import WireLimits

    sc = load_scenario("paper-tuned")
    lim = WireLimits.from_scenario(sc)
    server = wire.MavlinkEndpoint(system=1, component=wire.AUTOPILOT_COMPONENT)
    reader = wire.MavlinkEndpoint(system=1, component=wire.ONBOARD_COMPONENT)
    kernels = _follower_kernels(compiled)
    codecs = [wire.FollowerCodec(kernels, limits=lim, follower=i, endpoint=reader) for i in range(5)]
    box, speed = lim.position_m, lim.speed_mps
    odd = [box, -box, float(np.nextafter(box, np.inf)), speed, -float(np.nextafter(speed, np.inf)), 1e30, 1e308,
           np.nan, np.inf, -np.inf, 0.0, -0.0]
    world = World(sc, 3)
    rng = np.random.default_rng(18)
    cases = []
    for k in range(120):
        ahead = k % 7 != 6
        cases += [(b, i, k) for i, b in enumerate(wire.encode_sensors_team(world.observe_team(ahead=ahead), server))]
        for obs in world.observe_all(ahead=ahead):
            for _ in range(3):
                o, due = obs, k
                pick = rng.integers(9)
                if pick == 0:  # the own state: one number odd (float32 on the wire: no 1e308)
                    which = "position" if rng.random() < 0.5 else "velocity"
                    v = getattr(o, which).copy()
                    v[rng.integers(3)] = odd[rng.integers(len(odd))] if rng.random() < 0.8 else 0.0
                    o = dataclasses.replace(o, **{which: np.where(np.abs(v) > 1e38, 1e38, v)})
                elif pick == 1:  # a row odd
                    blocks = ["detections", "leader_positions", "leader_velocities"]
                    which = blocks[rng.integers(3)]
                    rows = getattr(o, which).copy()
                    if len(rows):
                        rows[rng.integers(len(rows)), rng.integers(3)] = odd[rng.integers(len(odd))]
                        o = dataclasses.replace(o, **{which: rows})
                elif pick == 2 and o.ahead is not None:  # a look-ahead row odd, or its time
                    lp = o.ahead.leader_positions.copy()
                    lp[rng.integers(len(lp)), rng.integers(3)] = odd[rng.integers(len(odd))]
                    t1 = o.ahead.t if rng.random() < 0.7 else float(np.nextafter(o.ahead.t, 1.0))
                    o = dataclasses.replace(o, ahead=LeaderLookahead(t1, lp, o.ahead.leader_velocities))
                elif pick == 3:  # another step, due or not; the last one, or past it
                    step = int(rng.choice([k + 1, lim.steps, lim.steps + 1, 2 ** 32 - 1]))
                    o = dataclasses.replace(o, step=step, t=lim.time_of(step))
                    due = step if rng.random() < 0.6 else k
                elif pick == 4:  # the wrong time, or -0.0 for 0.0
                    o = dataclasses.replace(o, t=-0.0 if o.t == 0.0 else float(np.nextafter(o.t, 0.0)))
                elif pick == 5:  # too many rows
                    o = dataclasses.replace(o, detections=np.zeros((lim.followers + lim.leaders, 3)))
                elif pick == 6:
                    due = k + int(rng.choice([-1, 1]))
                buf = wire.encode_sensors(o, server)
                if rng.random() < 0.3:  # one bit flipped, anywhere
                    b = bytearray(buf)
                    b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
                    buf = bytes(b)
                elif rng.random() < 0.05:
                    buf = buf[:int(rng.integers(len(buf)))] if rng.random() < 0.5 else buf + b"\0" * 24
                cases.append((buf, o.follower if rng.random() < 0.95 else (o.follower + 1) % 5, due))
        u = -4.0 * (world.positions - world.leader_positions_true().mean(axis=0)) - 3.0 * world.velocities
        world.step_plant(u)
    fast_taken = whole = 0
    reasons = set()
    for buf, i, due in cases:
        def python():
            fields = wire.read_sensors(buf, reader, limits=lim, follower=i)
            wire.check_step(fields[1], due, "sensors")
            return fields

        slow, fields = _verdict(python)
        spec, bounds, rows = wire.sensors_spec(lim, i)
        out = np.full((rows, 3), np.nan)
        fast = kernels["read_sensors"](buf, due, spec, bounds, out)[0] >= 0
        via, got = _verdict(lambda: codecs[i].read_sensors(buf, due))
        assert via == slow, (buf, i, due)
        if fast:
            assert slow == "ok", (buf, i, due)
            fast_taken += 1
        if slow == "ok":
            assert _same_sensors(got, fields), (buf, i, due)
            if buf[20] == 40:  # a whole (untrimmed) LOCAL_POSITION_NED frame: the kernel's to take
                whole += 1
                assert fast, (buf, i, due)
        reasons.add(slow)
    assert fast_taken == whole > 500 and len(cases) - fast_taken > 500  # both outcomes well represented
    assert {"ok", "out_of_bounds", "nonfinite", "wrong_time", "past_end", "stale_step", "future_step",
            "wrong_follower", "malformed", "truncated", "undecodable"} <= reasons


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_the_followers_compiled_estimate_reader_accepts_exactly_what_the_python_readers_accept(compiled):
    """protocol.wire_kernels.read_estimate (a follower's reader of a G^f neighbour's ESTIMATE, in
    wire.FollowerCodec) against wire.read_estimate with the key's sender, check_step of the exchange due
    and check_estimate_values, on estimates of other senders, steps, exchanges, degrees, numbers at and past
    the arena's bound, NaN and infinities, HELLOs, truncations and single-bit corruptions: it accepts exactly
    what they accept, writes the same numbers into the row it is given, and nothing where it refuses."""
    from protocol.limits import WireLimits

    sc = load_scenario("paper-tuned")
    lim = WireLimits.from_scenario(sc)
    box = lim.position_m
    codec = wire.FollowerCodec(_follower_kernels(compiled), limits=lim, follower=0,
                               endpoint=wire.MavlinkEndpoint(system=1, component=wire.ONBOARD_COMPONENT))
    rng = np.random.default_rng(19)
    odd = [box, -box, float(np.nextafter(box, np.inf)), -1e308, np.nan, np.inf, -np.inf, -0.0]
    per, last = lim.substeps, lim.steps * lim.substeps + lim.substeps - 1
    accepted = 0
    reasons = set()
    for n in range(3000):
        j = int(rng.integers(5))
        step = int(rng.choice([rng.integers(lim.steps), lim.steps, lim.steps + 1, 2 ** 32 - 1]))
        due = step * per if rng.random() < 0.7 else int(rng.integers(last + 2))
        f = rng.uniform(-1.0, 1.0, size=6) * box
        if rng.random() < 0.3:
            f[rng.integers(6)] = odd[rng.integers(len(odd))]
        sender = j if rng.random() < 0.9 else (j + 1) % 5
        degree = lim.degrees[sender] if rng.random() < 0.9 else lim.degrees[sender] + 1
        msg = ConsensusMessage(follower=sender, step=step, estimate=f[:3], drift=f[3:], degree=degree)
        buf = wire.encode_estimate(msg, 0 if rng.random() < 0.9 else 1)
        if rng.random() < 0.2:
            b = bytearray(buf)
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
            buf = bytes(b)
        elif rng.random() < 0.05:
            buf = wire.encode_hello(j, [0, 1]) if rng.random() < 0.5 else buf[:int(rng.integers(len(buf)))]

        def python():
            _, k, ex, deg, numbers = wire.read_estimate(buf, sender=j)
            wire.check_step(k * per + ex, due, "estimate", last)
            wire.check_estimate_values(lim, j, k, ex, deg, numbers)
            return deg, numbers

        slow, fields = _verdict(python)
        received = (np.full((2, 3), 7.0), np.full((2, 3), 7.0), np.full(2, 7.0))
        r = int(rng.integers(2))
        fast = codec.accept_estimate(buf, j, due, received, r)
        assert fast == (slow == "ok"), (buf, j, due)
        want = [np.full((2, 3), 7.0), np.full((2, 3), 7.0), np.full(2, 7.0)]
        if fast:
            accepted += 1
            deg, numbers = fields
            want[0][r], want[1][r], want[2][r] = numbers[:3], numbers[3:], deg
        assert all(a.tobytes() == b.tobytes() for a, b in zip(received, want)), (buf, j, due)
        reasons.add(slow)
    assert 500 < accepted < 2500
    assert {"ok", "out_of_bounds", "nonfinite", "wrong_degree", "past_end", "stale_step", "future_step",
            "wrong_follower", "wrong_kind", "truncated", "bad_magic", "bad_version"} <= reasons


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_the_followers_compiled_setpoint_is_encode_setpoint_byte_for_byte(compiled):
    """protocol.wire_kernels.encode_setpoint (in wire.FollowerCodec) writes wire.encode_setpoint's bytes (which
    test_every_setpoint_packs_as_a_freshly_built_pymavlink_message holds to pymavlink) for any endpoint,
    sequence number, time and acceleration, zeros, float32's edges and subnormals included; what encode_setpoint
    refuses (not finite, beyond float32) it refuses alike; a signing endpoint's frames are pymavlink's."""
    from protocol.limits import WireLimits

    lim = WireLimits.from_scenario(load_scenario("paper-tuned"))
    kernels = _follower_kernels(compiled)
    rng = np.random.default_rng(20)
    f32max = float(np.finfo(np.float32).max)
    specials = [np.zeros(3), np.array([0.0, -0.0, 1e-45]), np.array([3.4e38, -3.4e38, 1e-300]),
                np.array([f32max, -f32max, 5e-324]), np.array([3.4028235677973362e38, 1.0, -1.0])]
    refused = [np.array([np.nan, 0.0, 0.0]), np.array([0.0, np.inf, 0.0]), np.array([0.0, 0.0, 3.5e38]),
               np.array([-1e300, 0.0, 0.0]), np.array([3.4028235677973366e38, 0.0, 0.0])]
    for system, component, seq in ((3, wire.ONBOARD_COMPONENT, 0), (1, 1, 255), (250, 191, 17), (255, 0, 128)):
        ep = wire.MavlinkEndpoint(system=system, component=component)
        ep.mav.seq = seq
        for i in range(5):
            codec = wire.FollowerCodec(kernels, limits=lim, follower=i, endpoint=ep)
            for n in range(60):
                t = float(rng.choice([0.0, rng.uniform(0.0, 5e6), 4294967.2955, 0.0005, 0.0015]))
                u = specials[n] if n < len(specials) else rng.normal(size=3) * 10.0 ** rng.integers(-3, 4)
                assert codec.encode_setpoint(t, u) == wire.encode_setpoint(ep, follower=i, t=t, accel=u.tolist())
            for u in refused:
                with pytest.raises((ValueError, OverflowError)) as err, np.errstate(over="ignore"):
                    codec.encode_setpoint(1.0, u)  # (the plain function's float32 cast warns of the overflow)
                with pytest.raises(type(err.value)):
                    wire.encode_setpoint(ep, follower=i, t=1.0, accel=u.tolist())
    signed = wire.MavlinkEndpoint(system=2, component=wire.ONBOARD_COMPONENT)
    signed.mav.signing.secret_key = bytes(range(32))
    signed.mav.signing.sign_outgoing = True
    signed.mav.signing.link_id = 1
    signed.mav.signing.timestamp = 1000
    buf = wire.FollowerCodec(kernels, limits=lim, follower=1, endpoint=signed).encode_setpoint(0.25, np.ones(3))
    assert buf[2] & 0x01 and signed.mav.signing.timestamp > 1000  # pymavlink signed it


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_the_followers_compiled_estimate_and_status_are_the_wires_byte_for_byte(compiled):
    """protocol.wire_kernels.encode_estimate and encode_status (agents.lockstep's writers) write
    wire.encode_estimate's and wire.encode_status_values' bytes for any numbers (NaN, infinities, signed zeros,
    subnormals) and counters up to 2^63 - 1, at any offset; what does not fit, or a negative counter, they leave
    to the wire (-1) and write nothing past the buffer."""
    from agents.jit import kernel
    from protocol import wire_kernels
    from protocol.limits import WireLimits
    from protocol.messages import ConsensusMessage

    est_k, status_k = ((kernel(wire_kernels.encode_estimate), kernel(wire_kernels.encode_status)) if compiled
                       else (wire_kernels.encode_estimate, wire_kernels.encode_status))
    lim = WireLimits.from_scenario(load_scenario("paper-tuned"))
    rng = np.random.default_rng(21)
    specials = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 5e-324, -1e308, 1.0])
    out = np.zeros(600, dtype=np.uint8)
    for n in range(300):
        f, step, deg = int(rng.integers(0, 2 ** 16)), int(rng.integers(0, 2 ** 32)), int(rng.integers(0, 2 ** 16))
        numbers = rng.normal(size=26) * 10.0 ** rng.integers(-300, 300, size=26)
        numbers[rng.integers(0, 26, size=3)] = rng.choice(specials, size=3)
        counters = rng.integers(0, 2 ** 63 - 1, size=6, dtype=np.int64, endpoint=True)
        at = int(rng.integers(0, 300))
        e = est_k(f, step, deg, numbers[0:3], numbers[3:6], wire.estimate_spec(lim, 0), out, at)
        msg = ConsensusMessage(follower=f, step=step, estimate=numbers[0:3], drift=numbers[3:6], degree=deg)
        assert out[at:e].tobytes() == wire.encode_estimate(msg, 0)
        e = status_k(f, step, numbers[6:23], counters, numbers[23:26], wire.status_spec(), out, at)
        want = wire.encode_status_values(follower=f, step=step, values=numbers[6:23].tolist(),
                                         counters={**dict(zip(wire.COUNTER_FIELDS, counters.tolist())),
                                                   **dict(zip(wire.RATIO_FIELDS, numbers[23:26].tolist()))})
        assert out[at:e].tobytes() == want
    small = np.zeros(100, dtype=np.uint8)
    z3, ok = np.zeros(3), np.zeros(6, dtype=np.int64)
    assert status_k(0, 0, np.zeros(17), ok, z3, wire.status_spec(), small, 0) == -1  # 220 bytes do not fit
    assert est_k(0, 0, 1, z3, z3, wire.estimate_spec(lim, 0), small, 50) == -1
    assert status_k(0, 0, np.zeros(17), np.array([0, 0, -1, 0, 0, 0]), z3, wire.status_spec(), out, 0) == -1
    assert est_k(0, 2 ** 32, 1, z3, z3, wire.estimate_spec(lim, 0), out, 0) == -1  # the step beyond its 4 bytes
