"""Byte encodings of every message on the wire, and the world <-> NED frame convention.

The only module that packs or unpacks bytes (MAVLink through pymavlink, the
rest with :mod:`struct`, little-endian). protocol/README.md documents the
layouts; tests/test_protocol.py pins them with known bytes.

Frames. The shared world frame is ENU: x east, y north, z up. MAVLink's
LOCAL_NED is x north, y east, z down, so world -> NED is (x, y, z) -> (y, x, -z)
and the same map takes NED back to world (it is its own inverse). A swap and a
sign change are exact in float32, so a round trip loses only the float32
rounding of the MAVLink field itself.

Every corral message starts with the same 12-byte header
``<2sBBHIH``: magic ``b"CZ"``, schema version, kind, follower (0-based), step, exchange.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pymavlink.dialects.v20 import common as _mav2

from protocol.limits import WireLimits
from protocol.wire_kernels import boot_ms as _time_boot_ms
from protocol.messages import (ConsensusMessage, FollowerObservation, FollowerStatus, LeaderLookahead, TeamObservation,
                               TeamStatus)

__all__ = [
    "WIRE_VERSION", "WireError", "Kind", "Header",
    "world_to_ned", "ned_to_world",
    "MavlinkEndpoint", "ACCEL_ONLY_TYPE_MASK", "MAV_FRAME_LOCAL_NED", "AUTOPILOT_COMPONENT", "ONBOARD_COMPONENT",
    "vehicle_system_id",
    "encode_sensors", "decode_sensors", "encode_estimate", "decode_estimate", "encode_hello", "decode_hello",
    "peek_kind", "WAKE", "format_progress", "parse_progress", "HEARTBEAT",
    "encode_status", "encode_status_values", "decode_status", "decode_status_sample", "COUNTER_FIELDS", "RATIO_FIELDS",
    "read_sensors", "read_estimate", "estimate_message",
    "encode_setpoint", "decode_setpoint", "encode_state", "decode_state", "format_refusals", "parse_refusals",
    "encode_sensors_team", "read_setpoint", "check_status", "decode_team_status", "check_step",
    "check_estimate_values", "answer_spec", "answer_bounds", "sensors_spec", "estimate_spec", "status_spec",
    "FollowerCodec",
]

WIRE_VERSION = 3
_MAGIC = b"CZ"
_HEADER = struct.Struct("<2sBBHIH")
_F64x3 = struct.Struct("<3d")
_ESTIMATE = struct.Struct("<H6d")  # degree, estimate (3), drift (3)
_ESTIMATE_MSG = struct.Struct(_HEADER.format + _ESTIMATE.format[1:])  # the whole message, read in one call
_SENSORS_T = struct.Struct("<dH")  # t, length of the LOCAL_POSITION_NED frame
_SENSORS_HEAD = struct.Struct(_HEADER.format + _SENSORS_T.format[1:])  # header, t, frame length: one call
# row counts: detections, leader positions, leader velocities; look-ahead flag, t_{k+1}, its two counts
_BLOCKS = struct.Struct("<HHHBdHH")
_COUNT = struct.Struct("<H")
_CRC = struct.Struct("<H")

ACCEL_ONLY_TYPE_MASK = 3135  # ignore position, velocity, force, yaw, yaw rate: 0x0C3F
MAV_FRAME_LOCAL_NED = _mav2.MAV_FRAME_LOCAL_NED
AUTOPILOT_COMPONENT = _mav2.MAV_COMP_ID_AUTOPILOT1
ONBOARD_COMPONENT = _mav2.MAV_COMP_ID_ONBOARD_COMPUTER

COUNTER_FIELDS = ("distance_breaches", "velocity_breaches", "consensus_breaches", "contacts",
                  "nonfinite_commands", "rejected_observations")
RATIO_FIELDS = ("worst_consensus_ratio", "worst_distance_ratio", "worst_velocity_ratio")
# estimate 3, leader_average 3, e_d, rho_d, e_v, rho_v, command 3, v_col 3, consensus ratio; counters; ratios
_STATUS_FLOATS = 17
_STATUS = struct.Struct(f"<{_STATUS_FLOATS}d{len(COUNTER_FIELDS)}Q{len(RATIO_FIELDS)}d")
_STATUS_MSG = struct.Struct(_HEADER.format + _STATUS.format[1:])  # header and body in one call


class WireError(ValueError):
    """A message was refused; ``reason`` is the counter it is counted under."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Kind:
    SENSORS = 1
    ESTIMATE = 2
    STATUS = 3
    HELLO = 4
    WAKE = 5


@dataclass(frozen=True, slots=True)
class Header:
    kind: int
    follower: int
    step: int
    exchange: int


def _header(kind: int, follower: int, step: int, exchange: int = 0) -> bytes:
    return _HEADER.pack(_MAGIC, WIRE_VERSION, kind, follower, step, exchange)


def _read_header(buf: bytes, kind: int, what: str) -> Header:
    if len(buf) < _HEADER.size:
        raise WireError("truncated", f"{what}: {len(buf)} bytes, shorter than the {_HEADER.size}-byte header")
    magic, version, k, follower, step, exchange = _HEADER.unpack_from(buf)
    if magic != _MAGIC:
        raise WireError("bad_magic", f"{what}: magic {magic!r}, expected {_MAGIC!r}")
    if version != WIRE_VERSION:
        raise WireError("bad_version", f"{what}: schema version {version}, this build speaks {WIRE_VERSION}")
    if k != kind:
        raise WireError("wrong_kind", f"{what}: kind {k}, expected {kind}")
    return Header(k, follower, step, exchange)


# ---- frames ---------------------------------------------------------------------
def world_to_ned(v) -> tuple[float, float, float]:
    """World (ENU: x east, y north, z up) -> MAVLink LOCAL_NED (x north, y east, z down)."""
    x, y, z = v
    return float(y), float(x), -float(z)


def ned_to_world(v) -> tuple[float, float, float]:
    """LOCAL_NED -> world; the same swap and sign as :func:`world_to_ned` (an involution)."""
    n, e, d = v
    return float(e), float(n), -float(d)


def vehicle_system_id(i: int) -> int:
    """MAVLink system id of follower i's vehicle (0-based i): i + 1, as the paper numbers followers."""
    if not 0 <= i < 255:
        raise ValueError(f"follower {i}: MAVLink system ids are 1..255")
    return i + 1


class MavlinkEndpoint:
    """One side's pymavlink encoder/decoder (its own sequence numbers), no link attached."""

    def __init__(self, *, system: int, component: int):
        self.mav = _mav2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.parser = _mav2.MAVLink(None)

    def decode(self, buf: bytes, what: str):
        try:
            return self.parser.decode(bytearray(buf))
        except Exception as exc:  # noqa: BLE001 - pymavlink raises MAVError, struct.error, IndexError...
            raise WireError("undecodable", f"{what}: not a MAVLink 2 frame ({exc})") from None


# ---- sim server -> follower ------------------------------------------------------
_F8 = np.dtype("<f8")


def _rows(a) -> np.ndarray:
    """``a`` as (K, 3) little-endian float64, without a copy when it is one already (the world's are)."""
    if type(a) is np.ndarray and a.dtype == _F8 and a.ndim == 2 and a.shape[1] == 3:
        return a
    return np.asarray(a, dtype=np.float64).reshape(-1, 3).astype(_F8, copy=False)


def encode_sensors(obs: FollowerObservation, endpoint: MavlinkEndpoint) -> bytes:
    """What the sim server tells follower obs.follower at step obs.step.

    Layout: header, t (f64), the LOCAL_POSITION_NED frame (u16 length + bytes); the row counts
    of the detections, observed leaders' positions, their velocities (u16 each), the look-ahead
    flag (u8 1, or 0 at the last step), t_{k+1} (f64, 0.0 without look-ahead) and the row counts
    of the next step's leader positions and velocities (u16 each, 0 without); then every row
    (3 f64 each) in that order, in one block.
    """
    n, e, d = world_to_ned(obs.position)
    vn, ve, vd = world_to_ned(obs.velocity)
    boot_ms = _time_boot_ms(obs.t)
    frame = endpoint.mav.local_position_ned_encode(boot_ms, n, e, d, vn, ve, vd).pack(endpoint.mav)
    det, lp, lv = _rows(obs.detections), _rows(obs.leader_positions), _rows(obs.leader_velocities)
    a = obs.ahead
    if a is None:
        counts = _BLOCKS.pack(det.shape[0], lp.shape[0], lv.shape[0], 0, 0.0, 0, 0)
        blocks = (det, lp, lv)
    else:
        lp1, lv1 = _rows(a.leader_positions), _rows(a.leader_velocities)
        counts = _BLOCKS.pack(det.shape[0], lp.shape[0], lv.shape[0], 1, a.t, lp1.shape[0], lv1.shape[0])
        blocks = (det, lp, lv, lp1, lv1)
    return b"".join((_header(Kind.SENSORS, obs.follower, obs.step), _SENSORS_T.pack(obs.t, len(frame)), frame,
                     counts, *[b.tobytes() for b in blocks]))


# The sim server's encoder for the whole team (protocol.wire_team) frames LOCAL_POSITION_NED itself, as
# pymavlink's pack does (MAVLink 2, unsigned: header, the payload without its trailing zero bytes,
# CRC-16/MCRF4XX of all but the magic plus the message's CRC extra): building and packing a pymavlink
# message costs ~3.4 us a follower. The message's id, layout and CRC extra come from pymavlink.
_LPN = _mav2.MAVLink_local_position_ned_message  # payload <Iffffff: time_boot_ms, x, y, z, vx, vy, vz
_SP = _mav2.MAVLink_set_position_target_local_ned_message  # payload <IfffffffffffHBBB (ordered_fieldnames)
_MAV2_HEAD = struct.Struct("<BBBBBBBHB")  # magic 0xFD, payload length, incompat, compat, seq, system, component, id
if _mav2.mcrf4xx is not None:
    _crc16 = _mav2.mcrf4xx
else:  # pymavlink without fastcrc: its pure-Python CRC
    def _crc16(data: bytes, crc: int) -> int:
        acc = _mav2.x25crc()
        acc.crc = crc
        acc.accumulate(bytes(data))
        return acc.crc


@lru_cache(maxsize=256)
def _mav2_head(msg_id: int, length: int, seq: int, system: int, component: int) -> tuple[bytes, int]:
    """An unsigned MAVLink 2 header, and the CRC-16 state after it (the CRC covers all but its magic)."""
    head = _MAV2_HEAD.pack(0xFD, length, 0, 0, seq, system, component, msg_id & 0xFFFF, msg_id >> 16)
    return head, _crc16(head[1:], 0xFFFF)


def encode_sensors_team(team: TeamObservation, endpoint: MavlinkEndpoint) -> list[bytes]:
    """:func:`encode_sensors` of every follower's observation in ``team``, byte for byte, in follower order.

    One compiled pass (protocol.wire_team, imported here: a follower never calls this) writes the N
    messages into one buffer; each is then a slice of it.
    """
    from protocol.wire_team import frame_team

    mav = endpoint.mav
    n = team.position.shape[0]
    if mav.signing.sign_outgoing:  # a signed frame: pymavlink signs it
        return [encode_sensors(team.observation(i), endpoint) for i in range(n)]
    ahead, t1 = (0, 0.0) if team.ahead_t is None else (1, team.ahead_t)
    buf, ends = frame_team(WIRE_VERSION, team.step, team.t, ahead, t1, _time_boot_ms(team.t),
                           mav.seq, mav.srcSystem, mav.srcComponent, _LPN.id, _LPN.crc_extra,
                           _rows(team.position), _rows(team.velocity), _rows(team.detections),
                           np.asarray(team.detection_counts, dtype=np.int64), _rows(team.leader_rows),
                           np.asarray(team.leader_counts, dtype=np.int64).reshape(n, 4))  # no copy: the world's are
    data = buf.tobytes()
    e = ends.tolist()
    return [data[e[i]:e[i + 1]] for i in range(n)]


def decode_sensors(buf: bytes, endpoint: MavlinkEndpoint, *, limits: WireLimits | None = None,
                   follower: int | None = None) -> FollowerObservation:
    f, k, t, pos, vel, det, lp, lv, ahead = read_sensors(buf, endpoint, limits=limits, follower=follower)
    return FollowerObservation(follower=f, step=k, t=t, position=pos, velocity=vel, detections=det,
                               leader_positions=lp, leader_velocities=lv,
                               ahead=None if ahead is None else LeaderLookahead(*ahead))


def read_sensors(buf: bytes, endpoint: MavlinkEndpoint, *, limits: WireLimits | None = None,
                 follower: int | None = None) -> tuple:
    """:func:`decode_sensors`'s fields, checked the same way, without building objects:
    (follower, step, t, position, velocity, detections, leader positions, leader velocities, ahead),
    ahead = (t_{k+1}, leader positions, leader velocities) or None. The arrays are owned and writable.

    With ``limits`` every number is checked too (:func:`_check_sensors`); ``follower`` is the
    addressee the key names (``wrong_follower`` for another).
    """
    if len(buf) < _SENSORS_HEAD.size:
        _read_header(buf, Kind.SENSORS, "sensors")  # raises, naming what is wrong
        raise WireError("truncated", "sensors: time and frame length missing")
    follower_expected = follower
    magic, version, kind, follower, step, _, t, flen = _SENSORS_HEAD.unpack_from(buf)
    if magic != _MAGIC or version != WIRE_VERSION or kind != Kind.SENSORS:
        _read_header(buf, Kind.SENSORS, "sensors")
    off = _SENSORS_HEAD.size
    frame = buf[off:off + flen]
    ned = _read_local_position(frame)
    if ned is None:  # anything but a whole unsigned frame: pymavlink decides, and names the refusal
        msg = endpoint.decode(frame, "sensors.LOCAL_POSITION_NED")
        if msg.get_type() != "LOCAL_POSITION_NED":
            raise WireError("wrong_message", f"sensors: carries {msg.get_type()}, expected LOCAL_POSITION_NED")
        ned = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    off += flen
    if off + _BLOCKS.size > len(buf):
        raise WireError("truncated", "sensors: row counts missing")
    n_det, n_lp, n_lv, has_ahead, t1, n_lp1, n_lv1 = _BLOCKS.unpack_from(buf, off)
    off += _BLOCKS.size
    if has_ahead not in (0, 1) or (has_ahead == 0 and (n_lp1 or n_lv1)):
        raise WireError("malformed", f"sensors: next-step flag {has_ahead} with {n_lp1} + {n_lv1} rows")
    total = n_det + n_lp + n_lv + n_lp1 + n_lv1
    if len(buf) - off != 24 * total:
        raise WireError("truncated" if len(buf) - off < 24 * total else "malformed",
                        f"sensors: {total} rows announced, {len(buf) - off} bytes of rows")
    if follower_expected is not None and follower != follower_expected:
        raise WireError("wrong_follower", f"sensors for follower {follower}, expected {follower_expected}")
    if limits is not None:  # the rows' numbers as Python floats: a few builtins compare them, not numpy
        _check_sensors(limits, step, t, ned, _f64s(3 * total).unpack_from(buf, off), (n_det, n_lp, n_lv, n_lp1, n_lv1),
                       t1, has_ahead)
    # owned, writable arrays: the own state (LOCAL_NED -> world, as ned_to_world), and one copy of every row,
    # whose blocks are views of it
    x, y, z, vx, vy, vz = ned
    state = np.array((y, x, -z, vy, vx, -vz), dtype=np.float64)
    rows = np.frombuffer(buf, dtype="<f8", count=3 * total, offset=off).reshape(total, 3).copy()
    b1 = n_det + n_lp
    b2 = b1 + n_lv
    ahead = None
    if has_ahead:
        b3 = b2 + n_lp1
        ahead = (t1, rows[b2:b3], rows[b3:])
    return follower, step, t, state[0:3], state[3:6], rows[:n_det], rows[n_det:b1], rows[b1:b2], ahead


@lru_cache(maxsize=64)
def _f64s(n: int) -> struct.Struct:
    """``n`` little-endian float64s."""
    return struct.Struct(f"<{n}d")


def _within(vals: tuple, bound: float) -> bool:
    """Every one of ``vals`` (finite) in [-bound, bound]; True for none."""
    return not vals or (max(vals) <= bound and min(vals) >= -bound)


def _check_sensors(lim: WireLimits, step, t, ned, vals, counts, t1, has_ahead) -> None:
    """SENSORS' numbers against the scenario's bounds; WireError naming the first that is not possible.

    ``vals``: the rows' numbers, flat (detections, leader positions, velocities, then the next step's two)."""
    n_det, n_lp, n_lv, n_lp1, n_lv1 = counts
    if step > lim.steps:
        raise WireError("past_end", f"sensors: step {step} after the run's last step {lim.steps}")
    if t != lim.time_of(step) or (has_ahead and (step >= lim.steps or t1 != lim.time_of(step + 1))):
        raise WireError("wrong_time", f"sensors: t = {t!r} (next {t1!r}) at step {step}")
    if n_det > lim.followers + lim.leaders - 1 or max(n_lp, n_lv, n_lp1, n_lv1) > lim.leaders:
        raise WireError("malformed", f"sensors: row counts {counts} for {lim.followers} followers, "
                                     f"{lim.leaders} leaders")
    box, speed = lim.position_m, lim.speed_mps
    x, y, z, vx, vy, vz = ned
    if not (abs(x) <= box and abs(y) <= box and abs(z) <= box):
        raise _beyond(ned[:3], f"sensors: position ({x}, {y}, {z}) outside the +-{box:g} m arena")
    if not (abs(vx) <= speed and abs(vy) <= speed and abs(vz) <= speed):
        raise _beyond(ned[3:], f"sensors: velocity ({vx}, {vy}, {vz}) above {speed:g} m/s")
    if vals:
        # a sum is finite only if every term is (a NaN or an infinity anywhere makes it NaN or infinite;
        # finite terms that overflow it are refused too, rightly: they are far out of bounds)
        total = sum(vals)
        b1 = 3 * (n_det + n_lp)  # positions: detections and leader positions, then the next step's
        b3 = b1 + 3 * (n_lv + n_lp1)
        if not (total - total == 0.0 and _within(vals, speed) and _within(vals[:b1], box)
                and _within(vals[b3 - 3 * n_lp1:b3], box)):
            raise _beyond(vals, "sensors: a detection or leader row outside the arena or too fast")


def _beyond(values, detail: str) -> WireError:
    """The refusal of numbers past a bound: ``nonfinite`` if any is NaN or infinite, else ``out_of_bounds``."""
    return WireError("out_of_bounds" if all(map(math.isfinite, values)) else "nonfinite", detail)


# ---- follower -> G^f neighbours ----------------------------------------------------
def encode_estimate(msg: ConsensusMessage, exchange: int = 0) -> bytes:
    """Follower msg.follower's consensus message for exchange ``exchange`` of step msg.step (f64: no rounding)."""
    e0, e1, e2 = msg.estimate  # (3,) each: struct takes numpy's float64 as the float it is
    d0, d1, d2 = msg.drift
    return _ESTIMATE_MSG.pack(_MAGIC, WIRE_VERSION, Kind.ESTIMATE, msg.follower, msg.step, exchange, msg.degree,
                              e0, e1, e2, d0, d1, d2)


def decode_estimate(buf: bytes, *, limits: WireLimits | None = None,
                    sender: int | None = None) -> tuple[ConsensusMessage, int]:
    """(message, exchange index)."""
    follower, step, exchange, deg, f = read_estimate(buf, limits=limits, sender=sender)
    return estimate_message(follower, step, deg, f), exchange


def estimate_message(follower: int, step: int, degree: int, numbers) -> ConsensusMessage:
    """The ConsensusMessage of :func:`read_estimate`'s fields (numbers: estimate then drift, six floats)."""
    both = np.array(numbers, dtype=np.float64)  # estimate and drift: views of one array
    return ConsensusMessage(follower=follower, step=step, estimate=both[:3], drift=both[3:], degree=degree)


def read_estimate(buf: bytes, *, limits: WireLimits | None = None,
                  sender: int | None = None) -> tuple[int, int, int, int, tuple]:
    """:func:`decode_estimate`'s fields, checked the same way: (follower, step, exchange, degree,
    (estimate x, y, z, drift x, y, z)).

    ``sender``: the follower whose key it came on (``wrong_follower`` for another). With ``limits``:
    the sender's G^f degree, an exchange of the step, a step of the run, and every number finite and
    inside the arena (an estimate is a point of the leaders' hull; a drift, a move of it within one step).
    """
    if len(buf) != _ESTIMATE_MSG.size:  # the header's own checks first, for the reason they give
        _read_header(buf, Kind.ESTIMATE, "estimate")
        raise WireError("truncated", f"estimate: {len(buf)} bytes, expected {_ESTIMATE_MSG.size}")
    magic, version, kind, follower, step, exchange, deg, *f = _ESTIMATE_MSG.unpack(buf)
    if magic != _MAGIC or version != WIRE_VERSION or kind != Kind.ESTIMATE:
        _read_header(buf, Kind.ESTIMATE, "estimate")  # raises, naming what is wrong
    if sender is not None and follower != sender:
        raise WireError("wrong_follower", f"estimate of follower {follower} on follower {sender}'s key")
    if limits is not None:
        check_estimate_values(limits, follower, step, exchange, deg, f)
    return follower, step, exchange, deg, f


def check_estimate_values(lim: WireLimits, follower: int, step: int, exchange: int, degree: int, f) -> None:
    """An ESTIMATE's fields against the scenario: the sender's G^f degree, an exchange and step of the
    run, and six finite numbers inside the arena (an estimate is a point of the leaders' hull; a drift,
    a move of it within one step); WireError otherwise."""
    if follower >= lim.followers or degree != lim.degrees[follower]:
        raise WireError("wrong_degree", f"estimate: follower {follower} with degree {degree}")
    if exchange >= lim.substeps or step > lim.steps:
        raise WireError("past_end", f"estimate: step {step} exchange {exchange} is not one of the run's")
    box = lim.position_m
    e0, e1, e2, d0, d1, d2 = f
    if not (abs(e0) <= box and abs(e1) <= box and abs(e2) <= box and abs(d0) <= box and abs(d1) <= box
            and abs(d2) <= box):
        raise _beyond(f, f"estimate: {f} (arena +-{box:g} m)")


def encode_hello(follower: int, heard: list[int]) -> bytes:
    """Before step 0, on the estimate key: "I am up, and I hear these followers" (the join handshake)."""
    return _header(Kind.HELLO, follower, 0) + _COUNT.pack(len(heard)) + struct.pack(f"<{len(heard)}H", *heard)


def decode_hello(buf: bytes, *, limits: WireLimits | None = None,
                 sender: int | None = None) -> tuple[int, list[int]]:
    """(follower, the followers it hears); ``sender`` and ``limits`` as for :func:`read_estimate`
    (a HELLO is of step 0 and names followers of the team, each once)."""
    buf = bytes(buf)
    h = _read_header(buf, Kind.HELLO, "hello")
    if len(buf) < _HEADER.size + 2:
        raise WireError("truncated", "hello: count missing")
    (k,) = _COUNT.unpack_from(buf, _HEADER.size)
    if len(buf) != _HEADER.size + 2 + 2 * k:
        raise WireError("truncated", f"hello: {k} ids announced in {len(buf)} bytes")
    heard = list(struct.unpack_from(f"<{k}H", buf, _HEADER.size + 2))
    if sender is not None and h.follower != sender:
        raise WireError("wrong_follower", f"hello of follower {h.follower} on follower {sender}'s key")
    if limits is not None and (h.step or h.exchange or h.follower >= limits.followers
                               or len(set(heard)) != k or any(j >= limits.followers for j in heard)):
        raise WireError("malformed", f"hello: follower {h.follower}, step {h.step}, heard {heard[:8]}")
    return h.follower, heard


WAKE = _header(Kind.WAKE, 0, 0)
"""What a process's own watchdog puts, session-local, into a channel its main thread is blocked on."""


def peek_kind(buf: bytes) -> int:
    """The kind byte of a corral message (0 when too short to have one)."""
    return buf[3] if len(buf) >= _HEADER.size else 0


# ---- follower -> sim server ----------------------------------------------------------
def encode_setpoint(endpoint: MavlinkEndpoint, *, follower: int, t: float, accel) -> bytes:
    """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, accel only (type_mask 3135), to follower's vehicle.

    ``accel`` is u [m/s^2; world]; it must be finite (the caller guarantees it: nothing
    non-finite is ever sent to a vehicle).
    """
    an, ae, ad = world_to_ned(accel)
    if not (math.isfinite(an) and math.isfinite(ae) and math.isfinite(ad)):
        raise ValueError(f"follower {follower}: refusing to send a non-finite setpoint {accel!r}")
    boot_ms = _time_boot_ms(t)
    mav = endpoint.mav
    if mav.signing.sign_outgoing:  # a signed frame: pymavlink signs it
        return mav.set_position_target_local_ned_encode(
            boot_ms, vehicle_system_id(follower), AUTOPILOT_COMPONENT, MAV_FRAME_LOCAL_NED, ACCEL_ONLY_TYPE_MASK,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, an, ae, ad, 0.0, 0.0).pack(mav)
    # framed as encode_sensors_team frames LOCAL_POSITION_NED (pymavlink's pack: ~8 us, this ~2)
    p = _SP.unpacker.pack(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, an, ae, ad, 0.0, 0.0, ACCEL_ONLY_TYPE_MASK,
                          vehicle_system_id(follower), AUTOPILOT_COMPONENT, MAV_FRAME_LOCAL_NED)
    p = p.rstrip(b"\0") or b"\0"  # never trimmed in fact: the payload ends in coordinate_frame = 1
    head, crc = _mav2_head(_SP.id, len(p), mav.seq, mav.srcSystem, mav.srcComponent)
    return head + p + _CRC.pack(_crc16(p + _SP_CRC_EXTRA, crc))


def decode_setpoint(buf: bytes, endpoint: MavlinkEndpoint, *, follower: int) -> np.ndarray:
    """The acceleration [m/s^2; world] of a valid setpoint for ``follower``'s vehicle; WireError otherwise.

    Checked: a MAVLink 2 frame, of SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED,
    type_mask 3135, addressed to this vehicle's autopilot, with finite accelerations.
    """
    msg = endpoint.decode(bytes(buf), "setpoint")
    kind = msg.get_type()
    if kind != "SET_POSITION_TARGET_LOCAL_NED":
        raise WireError("wrong_message", f"setpoint: {kind}, expected SET_POSITION_TARGET_LOCAL_NED")
    if msg.coordinate_frame != MAV_FRAME_LOCAL_NED:
        raise WireError("wrong_frame", f"setpoint: coordinate_frame {msg.coordinate_frame}, expected {MAV_FRAME_LOCAL_NED}")
    if msg.type_mask != ACCEL_ONLY_TYPE_MASK:
        raise WireError("wrong_type_mask", f"setpoint: type_mask {msg.type_mask}, expected {ACCEL_ONLY_TYPE_MASK}")
    sysid = vehicle_system_id(follower)
    if msg.target_system != sysid or msg.target_component != AUTOPILOT_COMPONENT:
        raise WireError("wrong_target", f"setpoint: target {msg.target_system}/{msg.target_component}, "
                                        f"expected {sysid}/{AUTOPILOT_COMPONENT}")
    if not (math.isfinite(msg.afx) and math.isfinite(msg.afy) and math.isfinite(msg.afz)):
        raise WireError("nonfinite", f"setpoint: acceleration ({msg.afx}, {msg.afy}, {msg.afz})")
    return np.array(ned_to_world((msg.afx, msg.afy, msg.afz)), dtype=np.float64)


# The one-call MAVLink readers of the two per-step messages: a whole (untrimmed), unsigned MAVLink 2
# frame of the expected message whose CRC checks is read with one struct call over pymavlink's own
# layout and CRC extra; pymavlink's decode (~5 us, a message object each) is left for every other
# frame, so each refusal still comes from it, with its reason.
def _frame_reader(msg) -> tuple[struct.Struct, bytes]:
    """The struct of a whole frame of pymavlink message class ``msg`` (header, payload, CRC) and its CRC extra."""
    return struct.Struct(_MAV2_HEAD.format + msg.unpacker.format[1:] + "H"), bytes((msg.crc_extra,))


def _whole_frame(buf: bytes, msg, frame: struct.Struct, crc_extra: bytes) -> tuple | None:
    """The payload fields of ``buf`` if it is a whole, unsigned, CRC-valid frame of ``msg``; None otherwise."""
    if len(buf) != frame.size:
        return None
    magic, length, incompat, _compat, _seq, _system, _component, id_lo, id_hi, *fields, crc = frame.unpack(buf)
    if (magic == 0xFD and length == msg.unpacker.size and incompat == 0 and (id_hi << 16 | id_lo) == msg.id
            and crc == _crc16(crc_extra, _crc16(buf[1:-2], 0xFFFF))):
        return fields
    return None


_SP_FRAME, _SP_CRC_EXTRA = _frame_reader(_SP)
_LPN_FRAME, _LPN_CRC_EXTRA = _frame_reader(_LPN)


def read_setpoint(buf: bytes, endpoint: MavlinkEndpoint, *, follower: int,
                  limits: WireLimits | None = None) -> tuple[float, float, float]:
    """:func:`decode_setpoint`'s acceleration [m/s^2; world] as a tuple; WireError for the same refusals,
    and with ``limits`` ``out_of_bounds`` for an acceleration above the scenario's limit."""
    u = _read_setpoint(buf, endpoint, follower)
    if limits is not None and not (u[0] * u[0] + u[1] * u[1] + u[2] * u[2] <= limits.accel_mps2 ** 2):
        raise WireError("out_of_bounds" if all(map(math.isfinite, u)) else "nonfinite", f"setpoint: acceleration {u} above {limits.accel_mps2:g} m/s^2")
    return u


def _read_setpoint(buf: bytes, endpoint: MavlinkEndpoint, follower: int) -> tuple[float, float, float]:
    f = _whole_frame(buf, _SP, _SP_FRAME, _SP_CRC_EXTRA)
    if f is not None:
        _boot_ms, _x, _y, _z, _vx, _vy, _vz, afx, afy, afz, _yaw, _yaw_rate, type_mask, target_system, \
            target_component, frame = f
        if (frame == MAV_FRAME_LOCAL_NED and type_mask == ACCEL_ONLY_TYPE_MASK
                and target_system == vehicle_system_id(follower) and target_component == AUTOPILOT_COMPONENT
                and math.isfinite(afx) and math.isfinite(afy) and math.isfinite(afz)):
            return afy, afx, -afz  # ned_to_world
    return tuple(decode_setpoint(buf, endpoint, follower=follower).tolist())


def answer_spec() -> np.ndarray:
    """What protocol.wire_team.read_answer (the sim server's compiled reader of a follower's answer) checks
    against, from pymavlink's layout of SET_POSITION_TARGET_LOCAL_NED and this module's STATUS: the frame's
    size, payload length, message id and CRC extra; the offsets of afx, type_mask, target_system and
    coordinate_frame in the frame; the STATUS's size, version and kind; the frame, mask and component due."""
    fmt, names = _SP.unpacker.format[1:], list(_SP.ordered_fieldnames)

    def at(name: str) -> int:
        return _MAV2_HEAD.size + struct.calcsize("<" + fmt[:names.index(name)])

    return np.array([_SP_FRAME.size, _SP.unpacker.size, _SP.id, _SP.crc_extra, at("afx"), at("type_mask"),
                     at("target_system"), at("coordinate_frame"), _STATUS_SIZE, WIRE_VERSION, Kind.STATUS,
                     MAV_FRAME_LOCAL_NED, ACCEL_ONLY_TYPE_MASK, AUTOPILOT_COMPONENT], dtype=np.int64)


def answer_bounds(limits: WireLimits) -> np.ndarray:
    """read_answer's bounds: the arena half-width [m], the squared acceleration limit, the run's last step."""
    return np.array([limits.position_m, limits.accel_mps2 ** 2, limits.steps], dtype=np.float64)


def sensors_spec(limits: WireLimits, follower: int) -> tuple[np.ndarray, np.ndarray, int] | None:
    """What protocol.wire_kernels.read_sensors checks follower ``follower``'s SENSORS against, from this module's
    layout and pymavlink's LOCAL_POSITION_NED: (its spec, its bounds, the rows of its ``out``); None where it
    cannot stand for :func:`read_sensors`: bounds so wide that rows within them could sum past the largest
    float, which :func:`_check_sensors` refuses and the kernel does not look for."""
    lim = limits
    max_det, max_leaders = lim.followers + lim.leaders - 1, lim.leaders
    rows = max(max_det, 0) + 4 * max_leaders
    if not 3 * rows * max(lim.position_m, lim.speed_mps) < 1e300:
        return None
    spec = np.array([follower, WIRE_VERSION, Kind.SENSORS, _LPN_FRAME.size, _LPN.unpacker.size, _LPN.id,
                     _LPN.crc_extra, max_det, max_leaders, lim.steps, _SENSORS_HEAD.size, _BLOCKS.size],
                    dtype=np.int64)
    return spec, np.array([lim.position_m, lim.speed_mps, lim.dt_s], dtype=np.float64), 2 + rows


def status_spec() -> np.ndarray:
    """What protocol.wire_kernels.encode_status frames against: the STATUS's size, version and kind."""
    return np.array([_STATUS_SIZE, WIRE_VERSION, Kind.STATUS], dtype=np.int64)


def estimate_spec(limits: WireLimits, sender: int) -> np.ndarray:
    """What protocol.wire_kernels.read_estimate checks an ESTIMATE on follower ``sender``'s key against: its
    size, version and kind, the sender and its G^f degree, the exchanges per step, the last exchange of the
    run, the team's size, the exchanges and the last step (check_step and check_estimate_values)."""
    lim = limits
    per = lim.substeps
    degree = lim.degrees[sender] if 0 <= sender < lim.followers else -1
    return np.array([_ESTIMATE_MSG.size, WIRE_VERSION, Kind.ESTIMATE, sender, degree, per, lim.steps * per + per - 1,
                     lim.followers, lim.substeps, lim.steps], dtype=np.int64)


class FollowerCodec:
    """Follower ``follower``'s per-step codecs: its SENSORS and its G^f neighbours' ESTIMATEs read, and its
    setpoint framed, by the kernels of protocol.wire_kernels (``kernels``: their names -> the caller's compiled
    functions: agents.jit compiles them, ahead of time in a follower process). What a reader does not accept
    goes to this module's Python readers, which accept it or name the refusal; a setpoint the kernel does not
    frame (a signing endpoint, a number it refuses) is :func:`encode_setpoint`'s."""

    def __init__(self, kernels: dict, *, limits: WireLimits, follower: int, endpoint: MavlinkEndpoint):
        self.limits, self.follower, self.endpoint = limits, follower, endpoint
        self._read_sensors_k = kernels["read_sensors"]
        self._read_estimate_k = kernels["read_estimate"]
        self._encode_setpoint_k = kernels["encode_setpoint"]
        self._sensors = sensors_spec(limits, follower)
        self._box = float(limits.position_m)
        self._estimates: dict[int, np.ndarray] = {}
        self._target = vehicle_system_id(follower)
        self._answer = answer_spec()
        self._frame = np.zeros(int(self._answer[0]) + 16, dtype=np.uint8)
        # a JIT-compiled kernel compiles at its first call: here, at start-up, not in step 0 (they refuse b"")
        if self._sensors is not None:
            self._read_sensors_k(b"", 0, self._sensors[0], self._sensors[1], np.zeros((self._sensors[2], 3)))
        z = np.zeros((1, 3))
        self._read_estimate_k(b"", 0, estimate_spec(limits, 0), self._box, z, z, np.zeros(1), 0)
        self._encode_setpoint_k(np.zeros(3), 0, 0, 0, 0, 0, self._answer, np.zeros(0, dtype=np.uint8))

    def read_sensors(self, buf: bytes, due: int) -> tuple:
        """:func:`read_sensors` of ``buf`` with the limits and this follower as the addressee, then
        :func:`check_step` (``due``: the step the lockstep is at): the same fields, or the same WireError."""
        s = self._sensors
        if s is not None:
            out = np.empty((s[2], 3))
            ahead, n_det, n_lp, n_lv, n_lp1, n_lv1, t, t1 = self._read_sensors_k(buf, due, s[0], s[1], out)
            if ahead >= 0:
                b1 = 2 + n_det
                b2 = b1 + n_lp
                b3 = b2 + n_lv
                b4 = b3 + n_lp1
                nxt = (t1, out[b3:b4], out[b4:b4 + n_lv1]) if ahead else None
                return self.follower, due, t, out[0], out[1], out[2:b1], out[b1:b2], out[b2:b3], nxt
        fields = read_sensors(buf, self.endpoint, limits=self.limits, follower=self.follower)
        check_step(fields[1], due, "sensors")
        return fields

    def accept_estimate(self, buf: bytes, sender: int, due: int, received: tuple, r: int) -> bool:
        """Whether the compiled reader accepts ``buf`` on ``sender``'s key as :func:`read_estimate`,
        check_step(step * exchanges + exchange, ``due``, the run's last) and :func:`check_estimate_values` would;
        if so its degree, estimate and drift are in row ``r`` of ``received`` (a controller's (estimates,
        drifts, degrees)). False: nothing was written, and those decide (a HELLO is one such)."""
        spec = self._estimates.get(sender)
        if spec is None:
            spec = self._estimates[sender] = estimate_spec(self.limits, sender)
        estimate, drift, degree = received
        return self._read_estimate_k(buf, due, spec, self._box, estimate, drift, degree, r)

    def encode_setpoint(self, t: float, u: np.ndarray) -> bytes:
        """:func:`encode_setpoint` of acceleration ``u`` (3,) [m/s^2; world] at t, byte for byte."""
        mav = self.endpoint.mav
        if not mav.signing.sign_outgoing:
            frame = self._frame
            n = self._encode_setpoint_k(u, _time_boot_ms(t), mav.seq, mav.srcSystem,
                                        mav.srcComponent, self._target, self._answer, frame)
            if n:
                return frame[:n].tobytes()
        return encode_setpoint(self.endpoint, follower=self.follower, t=t, accel=u.tolist())


def _read_local_position(frame: bytes) -> tuple | None:
    """(x, y, z, vx, vy, vz) [NED] of a whole, unsigned, CRC-valid LOCAL_POSITION_NED frame; None otherwise
    (the follower's own state: a trimmed payload, a signed frame or another message go to pymavlink)."""
    f = _whole_frame(frame, _LPN, _LPN_FRAME, _LPN_CRC_EXTRA)
    return None if f is None else f[1:]


_STATUS_SIZE = _HEADER.size + _STATUS.size
_STATUS_PREFIX = _MAGIC + bytes((WIRE_VERSION, Kind.STATUS))
_STATUS_ROW = np.dtype([("header", "V12"), ("floats", "<f8", (_STATUS_FLOATS,)),
                        ("counters", "<u8", (len(COUNTER_FIELDS),)), ("ratios", "<f8", (len(RATIO_FIELDS),))])
assert _STATUS_ROW.itemsize == _STATUS_SIZE


def check_status(buf: bytes, *, follower: int, step: int, limits: WireLimits | None = None) -> bytes:
    """``buf`` when it is a well-formed STATUS of ``follower`` for ``step``; WireError otherwise.

    The reasons are decode_status's (truncated, bad_magic, bad_version, wrong_kind), then
    wrong_follower and the step's (:func:`check_step`). With ``limits``, its numbers too
    (:func:`_check_status_values`). Decode the accepted ones of a step with :func:`decode_team_status`.
    """
    if len(buf) != _STATUS_SIZE or buf[:4] != _STATUS_PREFIX:
        decode_status(buf)  # it raises, naming what is wrong (length, magic, version or kind)
    f = _STATUS_MSG.unpack(buf)
    if f[3] != follower:
        raise WireError("wrong_follower", f"status of follower {f[3]}, expected {follower}")
    if f[4] != step or (limits is not None and step > limits.steps):
        check_step(f[4], step, "status", None if limits is None else limits.steps)
    if limits is not None and not _status_values_ok(limits, f):
        _check_status_values(limits, f[6:])  # raises, naming the first number that is not possible
    return buf


# the whole STATUS message in one call: header (magic, version, kind, follower, step, exchange), then _STATUS
_STATUS_MSG = struct.Struct(_HEADER.format + _STATUS.format[1:])
_isfinite, _isinf = math.isfinite, math.isinf


def _status_values_ok(lim: WireLimits, f: tuple) -> bool:
    """Whether :func:`_check_status_values` accepts the numbers of :data:`_STATUS_MSG`'s fields ``f``: the same
    tests written out (the sim server reads N of these a step); False also for any doubt (it then decides)."""
    box = lim.position_m
    _m, _v, _k, _f, _s, _x, e0, e1, e2, a0, a1, a2, ed, rd, ev, rv, u0, u1, u2, w0, w1, w2, cr = f[:23]
    return (-box <= e0 <= box and -box <= e1 <= box and -box <= e2 <= box and -box <= a0 <= box
            and -box <= a1 <= box and -box <= a2 <= box and u0 * u0 + u1 * u1 + u2 * u2 <= lim.accel_mps2 ** 2
            and _isfinite(w0) and _isfinite(w1) and _isfinite(w2) and not (
                _isinf(ed) or _isinf(rd) or _isinf(ev) or _isinf(rv) or _isinf(cr))
            and f[-3] >= 0 and f[-2] >= 0 and f[-1] >= 0)


def check_step(step: int, expected: int, what: str, last: int | None = None) -> None:
    """A message of lockstep step ``step`` where ``expected`` is due: ``stale_step`` for an older one (a
    replay, a duplicate), ``past_end`` for one after the run's ``last`` step, ``future_step`` for any
    other later one; WireError in each case."""
    if last is not None and step > last:
        raise WireError("past_end", f"{what} of step {step}, after the run's last step {last}")
    if step != expected:
        raise WireError("stale_step" if step < expected else "future_step",
                        f"{what} of step {step} while step {expected} is due")


# the STATUS floats a controller may leave NaN where they mean nothing to it (a baseline has no
# velocity funnel, no consensus ratio): e_d, rho_d, e_v, rho_v and the consensus ratio
_STATUS_MAY_BE_NAN = (6, 7, 8, 9, 16)


def _check_status_values(lim: WireLimits, f: tuple) -> None:
    """A STATUS's numbers: estimate and leader average in the arena, the command below the acceleration
    limit, v_col finite, the scalars finite or NaN (not applicable), the worst ratios >= 0."""
    box = lim.position_m
    if not all(abs(x) <= box for x in f[0:6]):
        raise _beyond(f[0:6], f"status: estimate {f[0:3]} or leader average {f[3:6]} outside the arena")
    if not (f[10] * f[10] + f[11] * f[11] + f[12] * f[12] <= lim.accel_mps2 ** 2 and all(map(math.isfinite, f[13:16]))):
        raise _beyond(f[10:16], f"status: command {f[10:13]} or v_col {f[13:16]} not possible")
    if any(math.isinf(f[i]) for i in _STATUS_MAY_BE_NAN) or not all(r >= 0 for r in f[-len(RATIO_FIELDS):]):
        raise WireError("nonfinite", "status: an infinite error, funnel or ratio")


def decode_team_status(bufs: list[bytes]) -> TeamStatus:
    """Follower i's STATUS as row i of the columns, for N messages checked by :func:`check_status`.

    One numpy view of the N messages joined: the same float64 numbers as decode_status's.
    """
    f = np.frombuffer(b"".join(bufs), dtype=_STATUS_ROW)["floats"]
    return TeamStatus(
        estimate=f[:, 0:3], leader_average=f[:, 3:6], distance_error=f[:, 6], distance_funnel=f[:, 7],
        velocity_error=f[:, 8], velocity_funnel=f[:, 9], command=f[:, 10:13], repulsive_velocity=f[:, 13:16],
        consensus_ratio=f[:, 16])


def encode_status(*, follower: int, step: int, status: FollowerStatus, counters: dict) -> bytes:
    """Follower internals and running counters, carried as the setpoint's Zenoh attachment (f64, exact)."""
    return encode_status_values(follower=follower, step=step, values=status.values(), counters=counters)


def encode_status_values(*, follower: int, step: int, values: list, counters: dict) -> bytes:
    """:func:`encode_status` from the status's 17 numbers in the wire's order (estimate, leader
    average, e_d, rho_d, e_v, rho_v, command, v_col, consensus ratio)."""
    get = counters.get
    return _STATUS_MSG.pack(_MAGIC, WIRE_VERSION, Kind.STATUS, follower, step, 0, *values,
                            *[int(get(k, 0)) for k in COUNTER_FIELDS], *[float(get(k, 0.0)) for k in RATIO_FIELDS])


def decode_status(buf: bytes) -> tuple[Header, FollowerStatus, dict]:
    buf = bytes(buf)
    h = _read_header(buf, Kind.STATUS, "status")
    if len(buf) != _HEADER.size + _STATUS.size:
        raise WireError("truncated", f"status: {len(buf)} bytes, expected {_HEADER.size + _STATUS.size}")
    f = _STATUS.unpack_from(buf, _HEADER.size)
    status = FollowerStatus.from_values(f)
    nc = len(COUNTER_FIELDS)
    counters = dict(zip(COUNTER_FIELDS, f[_STATUS_FLOATS:_STATUS_FLOATS + nc]))
    counters.update(zip(RATIO_FIELDS, f[_STATUS_FLOATS + nc:]))
    return h, status, counters


def decode_status_sample(buf: bytes, *, follower: int) -> tuple[int, FollowerStatus]:
    """A flight follower's decimated STATUS (keys.status_key): (its step, its status).

    WireError for decode_status's reasons, then ``wrong_follower`` (not the key's follower) and
    ``not_finite`` (a NaN or inf field, or a funnel that is not positive)."""
    h, status, _ = decode_status(buf)
    if h.follower != follower:
        raise WireError("wrong_follower", f"status of f{h.follower + 1} on f{follower + 1}'s key")
    values = np.concatenate([status.estimate, status.command, status.repulsive_velocity,
                             [status.distance_error, status.distance_funnel, status.velocity_error,
                              status.velocity_funnel, status.consensus_ratio]])
    if not np.isfinite(values).all() or status.distance_funnel <= 0.0 or status.velocity_funnel <= 0.0:
        raise WireError("not_finite", f"status of f{follower + 1}: a field is not finite or a funnel not positive")
    return h.step, status


# ---- sim server -> launcher (its stdout) -----------------------------------------------
_PROGRESS = "@progress"
HEARTBEAT = "@alive"
"""The sim server's heartbeat line, every watchdog period: its launcher's sign that it is not stopped or hung."""


def format_progress(t: float, rtf: float, worst_d: float, worst_v: float) -> str:
    """The sim server's progress line for the launcher's terminal bar."""
    return f"{_PROGRESS} {t:.6f} {rtf:.6f} {worst_d:.6g} {worst_v:.6g}"


def parse_progress(line: str) -> tuple[float, float, float, float] | None:
    """(t, rtf, worst_d, worst_v) from a progress line; None for any other line."""
    if not line.startswith(_PROGRESS + " "):
        return None
    try:
        t, rtf, wd, wv = (float(x) for x in line.split()[1:5])
    except ValueError:
        return None
    return t, rtf, wd, wv


_REFUSED = "@refused"


def format_refusals(refused: dict) -> str:
    """A process's refused messages for the launcher, ``{(sender, kind, reason): count}`` -> one line
    ``@refused {"<sender>": {"<kind>": {"<reason>": count}}}`` (JSON)."""
    import json

    nested: dict = {}
    for (sender, kind, reason), n in sorted(refused.items()):
        nested.setdefault(sender, {}).setdefault(kind, {})[reason] = int(n)
    return f"{_REFUSED} {json.dumps(nested, sort_keys=True)}"


def parse_refusals(line: str) -> dict | None:
    """The nested counts of a :func:`format_refusals` line; None for any other line or a malformed one
    (only well-formed counts: string keys, non-negative integers)."""
    import json

    if not line.startswith(_REFUSED + " "):
        return None
    try:
        nested = json.loads(line[len(_REFUSED) + 1:])
        ok = isinstance(nested, dict) and all(
            isinstance(kinds, dict) and all(isinstance(reasons, dict) and all(
                isinstance(r, str) and type(n) is int and n >= 0 for r, n in reasons.items())
                for reasons in kinds.values()) for kinds in nested.values())
    except ValueError:
        return None
    return nested if ok else None


# ---- real-time flight: an agent's own reported state (protocol/keys.py: vehicle_state_key) ----------
Kind.STATE = 6
_STATE = struct.Struct("<Bd6d")  # is-leader flag, t [s, the sender's clock], position (3), velocity (3)


def encode_state(*, agent: int, leader: bool, step: int, t: float, position, velocity) -> bytes:
    """Follower (or leader) ``agent``'s position and velocity [m, m/s; world, f64] at its time t."""
    p = [float(x) for x in position]
    v = [float(x) for x in velocity]
    if not all(math.isfinite(x) for x in p + v + [float(t)]):
        raise ValueError(f"agent {agent}: refusing to publish a non-finite state")
    return _header(Kind.STATE, agent, step) + _STATE.pack(1 if leader else 0, float(t), *p, *v)


def decode_state(buf: bytes) -> tuple[bool, int, int, float, np.ndarray, np.ndarray]:
    """(is leader, agent, step, t, position (3,), velocity (3,)); WireError if malformed or non-finite."""
    buf = bytes(buf)
    h = _read_header(buf, Kind.STATE, "state")
    if len(buf) != _HEADER.size + _STATE.size:
        raise WireError("truncated", f"state: {len(buf)} bytes, expected {_HEADER.size + _STATE.size}")
    flag, t, *f = _STATE.unpack_from(buf, _HEADER.size)
    if not all(math.isfinite(x) for x in f + [t]):
        raise WireError("nonfinite", "state: non-finite position, velocity or time")
    return bool(flag), h.follower, h.step, t, np.array(f[:3]), np.array(f[3:])
