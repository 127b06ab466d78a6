"""MAVLink links on loopback: messages, signing (unsigned, wrong key, replay, forged timestamp), key files,
the vehicle-link table. Every wait is bounded; nothing asserts speed."""

from __future__ import annotations

import os
import select
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mav2

from protocol.mavlink_link import (MavlinkLink, SigningError, guard_signature_check, px4_main_mode, read_key_file,
                                   signing_timestamp_now)
from protocol.scenario import load_scenario
from protocol.vehicles import VehiclesError, load_vehicles, parse_link, parse_vehicles


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _collect(link: MavlinkLink, kinds: set[str], timeout: float = 5.0) -> list:
    """Poll ``link`` until a message of every kind in ``kinds`` arrived (or time runs out)."""
    got, seen = [], set()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not kinds <= seen:
        link.wait(0.05)
        for m in link.poll():
            got.append(m)
            seen.add(m.get_type())
    return got


def _wait_counter(link: MavlinkLink, key: str, at_least: int, timeout: float = 5.0) -> list:
    got = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and link.rejected[key] < at_least:
        link.wait(0.05)
        got += link.poll()
    return got


def _signed_packer(key: bytes, *, system=1, component=191, timestamp=None, link_id=0):
    m = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
    m.signing.secret_key = key
    m.signing.sign_outgoing = True
    m.signing.link_id = link_id
    m.signing.timestamp = signing_timestamp_now() if timestamp is None else timestamp
    return m


def _heartbeat(m) -> bytes:
    return m.heartbeat_encode(mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(m)


@pytest.fixture
def pair():
    """A vehicle-side link (udpin) and a companion-side link (udpout) to it, unsigned."""
    port = _free_udp_port()
    vehicle = MavlinkLink(f"udpin:127.0.0.1:{port}", system=1, component=1)
    companion = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=191)
    yield vehicle, companion, port
    vehicle.close()
    companion.close()


def test_heartbeat_interval_command_and_ack_round_trip(pair):
    vehicle, companion, _ = pair
    companion.send_heartbeat()
    companion.request_message_interval(1, 1, mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
    got = _collect(vehicle, {"HEARTBEAT", "COMMAND_LONG"})
    hb = next(m for m in got if m.get_type() == "HEARTBEAT")
    info = MavlinkLink.heartbeat_of(hb)
    assert (info.system, info.component, info.type) == (1, 191, mav2.MAV_TYPE_ONBOARD_CONTROLLER)
    assert not info.is_vehicle
    cmd = next(m for m in got if m.get_type() == "COMMAND_LONG")
    assert cmd.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert cmd.param1 == mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED and cmd.param2 == 20000  # us
    vehicle.command_ack(cmd.command, mav2.MAV_RESULT_ACCEPTED, 1, 191)
    vehicle.send_heartbeat(type=mav2.MAV_TYPE_QUADROTOR, autopilot=mav2.MAV_AUTOPILOT_PX4,
                           base_mode=mav2.MAV_MODE_FLAG_SAFETY_ARMED, custom_mode=6 << 16)
    back = _collect(companion, {"HEARTBEAT", "COMMAND_ACK"})
    ack = next(m for m in back if m.get_type() == "COMMAND_ACK")
    assert (ack.command, ack.result) == (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAV_RESULT_ACCEPTED)
    vhb = MavlinkLink.heartbeat_of(next(m for m in back if m.get_type() == "HEARTBEAT"))
    assert vhb.is_vehicle and vhb.armed and px4_main_mode(vhb.custom_mode) == 6


def test_setpoint_is_accel_only_local_ned_and_never_nonfinite(pair):
    vehicle, companion, _ = pair
    companion.send_setpoint(target_system=1, t=1.25, accel_world=(1.0, -2.0, 0.5))
    (sp,) = [m for m in _collect(vehicle, {"SET_POSITION_TARGET_LOCAL_NED"}) if m.get_type() != "HEARTBEAT"]
    assert (sp.type_mask, sp.coordinate_frame, sp.target_system, sp.target_component) == (3135, 1, 1, 1)
    assert (sp.afx, sp.afy, sp.afz) == (-2.0, 1.0, -0.5)  # world ENU (x east, y north, z up) -> NED
    with pytest.raises(ValueError):
        companion.send_setpoint(target_system=1, t=1.3, accel_world=(float("nan"), 0.0, 0.0))


def test_key_file_rules(tmp_path):
    key = os.urandom(32)
    hexfile = tmp_path / "k.hex"
    hexfile.write_text(key.hex() + "\n")
    hexfile.chmod(0o600)
    assert read_key_file(hexfile) == key
    raw = tmp_path / "k.bin"
    raw.write_bytes(key)
    raw.chmod(0o600)
    assert read_key_file(raw) == key
    raw.chmod(0o644)
    with pytest.raises(SigningError, match="group or others") as err:
        read_key_file(raw)
    assert key.hex() not in str(err.value)
    short = tmp_path / "short"
    short.write_text("abcd")
    short.chmod(0o600)
    with pytest.raises(SigningError, match="64 hex digits"):
        read_key_file(short)
    with pytest.raises(SigningError, match="No such file"):
        read_key_file(tmp_path / "missing")


def test_signed_link_rejects_unsigned_wrong_key_and_replayed_and_counts_them():
    key = os.urandom(32)
    port = _free_udp_port()
    vehicle = MavlinkLink(f"udpin:127.0.0.1:{port}", system=1, component=1, key=key)
    good = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=191, key=key)
    unsigned = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=191)
    wrong = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=191, key=os.urandom(32))
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good.send_heartbeat()
        assert [m.get_type() for m in _collect(vehicle, {"HEARTBEAT"})] == ["HEARTBEAT"]
        unsigned.send_heartbeat()
        unsigned.send_setpoint(target_system=1, t=0.0, accel_world=(0.0, 0.0, 0.0))
        assert _wait_counter(vehicle, "unsigned", 2) == []
        wrong.send_heartbeat()
        assert _wait_counter(vehicle, "bad_signature", 1) == []
        # replay: a genuine signed frame, sent again byte for byte
        packer = _signed_packer(key, component=190)
        frame = _heartbeat(packer)
        raw.sendto(frame, ("127.0.0.1", port))
        assert [m.get_srcComponent() for m in _collect(vehicle, {"HEARTBEAT"})] == [190]
        raw.sendto(frame, ("127.0.0.1", port))
        assert _wait_counter(vehicle, "replayed", 1) == []
        assert dict(vehicle.rejected) == {"unsigned": 2, "bad_signature": 1, "replayed": 1}
        # the genuine stream goes on
        good.send_heartbeat()
        assert [m.get_type() for m in _collect(vehicle, {"HEARTBEAT"})] == ["HEARTBEAT"]
    finally:
        raw.close()
        for link in (vehicle, good, unsigned, wrong):
            link.close()


def _forged_then_genuine(mav_receiver, key: bytes) -> list[str]:
    """Feed a receiver a forged frame with a far-future timestamp, then genuine frames of the same stream."""
    now = signing_timestamp_now()
    forger = _signed_packer(os.urandom(32), timestamp=now + 100_000 * 3600 * 24 * 365)  # a year ahead
    genuine = _signed_packer(key, timestamp=now)
    out = []
    for buf in [_heartbeat(forger)] + [_heartbeat(genuine) for _ in range(3)]:
        try:
            msgs = mav_receiver.parse_buffer(buf) or []
            out += [m.get_type() for m in msgs]
        except mav2.MAVError as err:
            out.append(f"rejected: {err}")
    return out


def _receiver(key: bytes):
    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    m.signing.secret_key = key
    m.signing.timestamp = signing_timestamp_now()
    return m


def test_forged_future_timestamp_does_not_block_the_stream():
    key = os.urandom(32)
    counters = __import__("collections").Counter()
    guarded = _receiver(key)
    guard_signature_check(guarded, counters)
    assert _forged_then_genuine(guarded, key) == ["rejected: Invalid signature"] + ["HEARTBEAT"] * 3
    assert dict(counters) == {"bad_signature": 1}


def test_pymavlink_2_4_50_has_the_timestamp_defect_the_guard_fixes():
    """pymavlink 2.4.50's own check stores the forged timestamp first and then refuses the genuine stream.

    If this fails after a pymavlink upgrade, the defect is fixed upstream (the guard stays correct)."""
    import pymavlink

    if getattr(pymavlink, "__version__", None) not in (None, "2.4.50"):
        pytest.skip(f"pymavlink {pymavlink.__version__}: the defect was measured on 2.4.50")
    key = os.urandom(32)
    assert _forged_then_genuine(_receiver(key), key) == ["rejected: Invalid signature"] * 4


def test_vehicle_table_errors_name_the_field():
    cases = {
        "vehicles.follower[1].url: a mavlink link needs a connection string": {"follower": [{"link": "mavlink"}]},
        "vehicles.follower[2].url: 'udp:x:1' is not": {"follower": [{}, {"link": "mavlink", "url": "udp:x:1"}]},
        "vehicles.accel_limit_mps2: Input should be greater than 0": {"accel_limit_mps2": 0.0},
        "vehicles.follower[1].system_id": {"follower": [{"system_id": 256}]},
        "vehicles.detections": {"detections": "radar"},
        "vehicles.bogus: unknown key": {"bogus": 1},
        "vehicles.follower[1].origin_m[3]": {"follower": [{"origin_m": [0.0, 0.0, "up"]}]},
        "vehicles.follower[1].url: serial device /dev/ttyACM0 needs a baud rate":
            {"follower": [{"link": "mavlink", "url": "/dev/ttyACM0"}]},
    }
    for expected, data in cases.items():
        with pytest.raises(VehiclesError) as err:
            parse_vehicles(data)
        assert expected in str(err.value), (expected, str(err.value))
    ok = parse_vehicles({"follower": [{"link": "mavlink", "url": "/dev/ttyACM0", "baud": 921600}]})
    assert ok.link_of(0).baud == 921600 and ok.system_id(0) == 1
    with pytest.raises(VehiclesError, match="system ids repeat"):
        parse_vehicles({"follower": [{"system_id": 2}, {}]}).check_team(2)
    with pytest.raises(VehiclesError, match="has 1 entries, team.followers is 3"):
        parse_vehicles({"follower": [{}]}).check_team(3)


def test_link_flag_and_the_flight_table():
    assert parse_link("zenoh").link == "zenoh"
    assert parse_link("mavlink:tcp:127.0.0.1:5760").url == "tcp:127.0.0.1:5760"
    assert parse_link("mavlink:/dev/ttyUSB0", baud=57600).baud == 57600
    for bad in ("mavlink", "serial:/dev/ttyUSB0", "mavlink:udpin:127.0.0.1:99999"):
        with pytest.raises(VehiclesError, match="--link"):
            parse_link(bad)
    sc = load_scenario("flight")
    v = load_vehicles(sc)
    assert [v.system_id(i) for i in range(3)] == [1, 2, 3]
    assert v.accel_limit_mps2 == 8.0 and v.link_of(1).origin_m == (10.0, -5.0, 0.0)
    assert sc.run.control_rate_hz == 50.0


def test_tcp_and_serial_links():
    """tcpin/tcp and a serial device (a pseudo-terminal here) with a baud rate carry the same messages."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = MavlinkLink(f"tcpin:127.0.0.1:{port}", system=1, component=1)
    client = MavlinkLink(f"tcp:127.0.0.1:{port}", system=1, component=191)
    try:
        deadline = time.monotonic() + 10
        got = []
        while time.monotonic() < deadline and not got:
            client.send_heartbeat()
            server.wait(0.1)
            got = [m for m in server.poll() if m.get_type() == "HEARTBEAT"]
        assert got and got[0].get_srcComponent() == 191
    finally:
        client.close()
        server.close()
    master, slave = os.openpty()
    link = MavlinkLink(os.ttyname(slave), system=1, component=191, baud=57600)
    try:
        os.write(master, _heartbeat(mav2.MAVLink(None, srcSystem=1, srcComponent=1)))
        got = [m for m in _collect(link, {"HEARTBEAT"}) if m.get_type() == "HEARTBEAT"]
        assert got and got[0].get_srcComponent() == 1
        link.send_heartbeat()
        deadline = time.monotonic() + 5
        data = b""
        while time.monotonic() < deadline and len(data) < 12:
            r, _, _ = select.select([master], [], [], 0.1)
            if r:
                data += os.read(master, 280)
        assert data[:1] == b"\xfd"  # MAVLink 2 on the wire
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def _unknown_id_frame(system=1, component=1, msg_id=0xABCDE) -> bytes:
    """A MAVLink 2 frame, unsigned, of a message id no dialect defines (pymavlink returns those before any
    signature check)."""
    payload = b"\x01\x02\x03"
    head = bytes([0xFD, len(payload), 0, 0, 7, system, component]) + msg_id.to_bytes(3, "little")
    return head + payload + b"\x00\x00"


def test_signed_link_drops_unsigned_unknown_ids_and_every_link_drops_unknown_ids():
    key = os.urandom(32)
    port = _free_udp_port()
    vehicle = MavlinkLink(f"udpin:127.0.0.1:{port}", system=1, component=1, key=key)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(3):
            raw.sendto(_unknown_id_frame(), ("127.0.0.1", port))
        raw.sendto(_heartbeat(_signed_packer(key)), ("127.0.0.1", port))
        got = _collect(vehicle, {"HEARTBEAT"})
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and vehicle.rejected["unknown_id"] == 3
    finally:
        raw.close()
        vehicle.close()


@pytest.mark.slow
def test_udpin_locks_to_the_first_sender_of_the_vehicles_heartbeat_and_ignores_the_rest():
    """A follower on udpin: nothing is sent before the vehicle is heard; then only the vehicle's address
    gets our frames, and a stranger's datagrams (1000 one-byte ones included) are dropped and counted."""
    port = _free_udp_port()
    follower = MavlinkLink(f"udpin:127.0.0.1:{port}", system=1, component=191, lock_to=(1, 1))
    vehicle = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=1)
    stranger = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=1)
    camera = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=100)
    try:
        follower.send_heartbeat()  # nobody to send to yet
        camera.send_heartbeat(type=mav2.MAV_TYPE_CAMERA, autopilot=mav2.MAV_AUTOPILOT_INVALID)  # not the vehicle's
        stranger.send_local_position(0.0, (0, 0, 0), (0, 0, 0))
        assert _wait_counter(follower, "before_lock", 2) == [] and follower.peer is None
        vehicle.send_heartbeat(type=mav2.MAV_TYPE_QUADROTOR, autopilot=mav2.MAV_AUTOPILOT_PX4)
        got = _collect(follower, {"HEARTBEAT"})
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        assert follower.peer == ("127.0.0.1", vehicle.conn.port.getsockname()[1])
        for _ in range(1000):
            stranger.write(b"x")
        stranger.send_heartbeat(type=mav2.MAV_TYPE_QUADROTOR, autopilot=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert _wait_counter(follower, "other_peer", 1001) == []
        follower.send_setpoint(target_system=1, t=0.0, accel_world=(0.0, 0.0, 0.0))
        assert [m.get_type() for m in _collect(vehicle, {"SET_POSITION_TARGET_LOCAL_NED"})] == [
            "SET_POSITION_TARGET_LOCAL_NED"]
        stranger.wait(0.3)
        assert stranger.poll() == []  # the stranger never became a recipient
    finally:
        for link in (follower, vehicle, stranger, camera):
            link.close()


def test_udpout_takes_datagrams_only_from_its_destination():
    port = _free_udp_port()
    vehicle = MavlinkLink(f"udpin:127.0.0.1:{port}", system=1, component=1, lock_to=(1, 191))
    follower = MavlinkLink(f"udpout:127.0.0.1:{port}", system=1, component=191)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        follower.send_heartbeat()
        assert [m.get_type() for m in _collect(vehicle, {"HEARTBEAT"})] == ["HEARTBEAT"]
        m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        raw.sendto(m.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_GENERIC, 0, 0, 0).pack(m),
                   follower.conn.port.getsockname())
        assert _wait_counter(follower, "other_peer", 1) == []
        vehicle.send_heartbeat(type=mav2.MAV_TYPE_QUADROTOR, autopilot=mav2.MAV_AUTOPILOT_PX4)
        got = _collect(follower, {"HEARTBEAT"})
        assert [MavlinkLink.heartbeat_of(x).autopilot for x in got] == [mav2.MAV_AUTOPILOT_PX4]
    finally:
        raw.close()
        follower.close()
        vehicle.close()


def test_a_udp_link_stamps_each_message_with_its_kernel_arrival_time():
    """A datagram read 0.3 s after it arrived carries its arrival time, not the read's: the vehicle
    simulator's setpoint rate is the stream's, not its own loop's stalls."""
    port = _free_udp_port()
    rx = MavlinkLink(f"udpin:127.0.0.1:{port}", system=1, component=1)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            sent = time.monotonic()
            tx.sendto(_heartbeat(mav2.MAVLink(None, srcSystem=2, srcComponent=191)), ("127.0.0.1", port))
            after = time.monotonic()
            time.sleep(0.3)
            read_at = time.monotonic()
            msgs = _collect(rx, {"HEARTBEAT"})
        assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
        arrived = msgs[0].arrived_monotonic
        # stamped inside sendto on loopback; the two clocks are mapped to within a few ms
        assert sent - 0.01 <= arrived <= after + 0.01 and arrived < read_at - 0.2, (sent, arrived, read_at)
    finally:
        rx.close()
