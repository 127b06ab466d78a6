"""The sim server's SENSORS of a whole team framed in one compiled pass (protocol.wire.encode_sensors_team).

Only the sim server imports this module (numba, which a follower process never loads: agents/aot.py).
It writes what protocol.wire.encode_sensors packs with struct and pymavlink, byte for byte (tests/
test_protocol.py holds the two equal): the corral header, t, the LOCAL_POSITION_NED frame (MAVLink 2,
unsigned, its payload's trailing zero bytes trimmed down to one, CRC-16/MCRF4XX over all but the magic
plus the message's CRC extra), the row counts, then the rows.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from protocol import wire_kernels

__all__ = ["frame_team", "read_answer"]

wire_kernels.compile_helpers(numba.njit(cache=True, nogil=True))  # the byte helpers, written once there
_put, _crc, _uint = wire_kernels.put_le, wire_kernels.crc_x25, wire_kernels.uint_le
_crc_byte = wire_kernels.crc_x25_byte


@numba.njit(cache=True, nogil=True)
def frame_team(version, step, t, ahead, t1, boot_ms, seq, system, component, msg_id, crc_extra,
               pos32, vel32, det, det_counts, rows, leader_counts):
    """Every follower's SENSORS message, back to back in one byte array, and where each ends (N + 1,).

    ``pos32``, ``vel32`` (N, 3) [world, float32 values], ``det`` (sum of det_counts, 3) and ``rows``
    (sum of leader_counts, 3) [world, f64] as in protocol.messages.TeamObservation; ``leader_counts``
    (N, 4) ints; the MAVLink fields as protocol.wire.encode_sensors_team reads them off the endpoint.
    """
    n = pos32.shape[0]
    total = 0
    for i in range(n):
        total += 22 + 10 + 28 + 2 + 19 + 24 * (det_counts[i] + leader_counts[i, 0] + leader_counts[i, 1]
                                              + leader_counts[i, 2] + leader_counts[i, 3])
    buf = np.empty(total, dtype=np.uint8)
    ends = np.empty(n + 1, dtype=np.int64)
    f64 = np.empty(1, dtype=np.float64)
    f64b = f64.view(np.uint8)
    ned = np.empty(7, dtype=np.float32)  # time_boot_ms's slot, then x, y, z, vx, vy, vz [NED]
    nedb = ned.view(np.uint8)
    detb = det.reshape(-1).view(np.uint8)
    rowsb = rows.reshape(-1).view(np.uint8)
    at = d0 = r0 = 0
    ends[0] = 0
    for i in range(n):
        # the payload <Iffffff: world (x, y, z) -> NED (y, x, -z); trailing zero bytes trimmed, one kept
        ned[1], ned[2], ned[3] = np.float32(pos32[i, 1]), np.float32(pos32[i, 0]), -np.float32(pos32[i, 2])
        ned[4], ned[5], ned[6] = np.float32(vel32[i, 1]), np.float32(vel32[i, 0]), -np.float32(vel32[i, 2])
        for b in range(4):
            nedb[b] = (boot_ms >> (8 * b)) & 0xFF
        length = 28
        while length > 1 and nedb[length - 1] == 0:
            length -= 1
        # corral header <2sBBHIH, then t (f64) and the frame's length (u16)
        buf[at], buf[at + 1], buf[at + 2], buf[at + 3] = 67, 90, version, 1  # b"CZ", version, Kind.SENSORS
        at = _put(buf, at + 4, i, 2)
        at = _put(buf, at, step, 4)
        at = _put(buf, at, 0, 2)
        f64[0] = t
        buf[at:at + 8] = f64b
        at = _put(buf, at + 8, length + 12, 2)
        # MAVLink 2 header <BBBBBBBHB, payload, CRC over all but the magic, then the CRC extra
        frame = at
        buf[at], buf[at + 1], buf[at + 2], buf[at + 3] = 0xFD, length, 0, 0
        buf[at + 4], buf[at + 5], buf[at + 6] = seq, system, component
        at = _put(buf, at + 7, msg_id, 3)
        buf[at:at + length] = nedb[:length]
        at += length
        buf[at] = crc_extra
        at = _put(buf, at, _crc(buf, frame + 1, at + 1, 0xFFFF), 2)
        # the row counts <HHHBdHH, then the rows
        n_lp, n_lv, n_lp1, n_lv1 = leader_counts[i, 0], leader_counts[i, 1], leader_counts[i, 2], leader_counts[i, 3]
        at = _put(buf, at, det_counts[i], 2)
        at = _put(buf, at, n_lp, 2)
        at = _put(buf, at, n_lv, 2)
        buf[at] = ahead
        f64[0] = t1
        buf[at + 1:at + 9] = f64b
        at = _put(buf, at + 9, n_lp1, 2)
        at = _put(buf, at, n_lv1, 2)
        d1 = d0 + 24 * det_counts[i]
        buf[at:at + d1 - d0] = detb[d0:d1]
        at += d1 - d0
        r1 = r0 + 24 * (n_lp + n_lv + n_lp1 + n_lv1)
        buf[at:at + r1 - r0] = rowsb[r0:r1]
        at += r1 - r0
        d0, r0 = d1, r1
        ends[i + 1] = at
    return buf[:at], ends


@numba.njit(cache=True, nogil=True)
def _floats(buf, at, count, width):
    """``count`` little-endian IEEE floats of ``width`` bytes (4 or 8) from ``buf[at:]``, as float64."""
    raw = np.empty(count * width, dtype=np.uint8)
    for b in range(count * width):
        raw[b] = buf[at + b]
    return raw.view(np.float32).astype(np.float64) if width == 4 else raw.view(np.float64).copy()


@numba.njit(cache=True, nogil=True)
def read_answer(setpoint, status, follower, step, spec, bounds, out):
    """Whether one follower's answer (its SET_POSITION_TARGET_LOCAL_NED and STATUS bytes) is accepted; its
    acceleration u [m/s^2; world] goes to ``out`` (3,) (meaningless if not accepted).

    Accepted only if protocol.wire.read_setpoint and check_status (with limits) would accept both; anything
    else is False, and the caller asks them (they name the refusal). ``spec``: the layouts' numbers
    (protocol.wire.answer_spec); ``bounds``: the arena half-width [m], the squared acceleration limit
    [m^2/s^4] and the run's last step.
    """
    u = out
    (size, length, msg_id, crc_extra, off_af, off_mask, off_target, off_frame, status_size, version, kind,
     ned_frame, type_mask, autopilot) = (spec[0], spec[1], spec[2], spec[3], spec[4], spec[5], spec[6], spec[7],
                                         spec[8], spec[9], spec[10], spec[11], spec[12], spec[13])
    if (len(setpoint) != size or setpoint[0] != 0xFD or setpoint[1] != length or setpoint[2] != 0
            or _uint(setpoint, 7, 3) != msg_id):
        return False
    crc = _crc_byte(crc_extra, _crc(setpoint, 1, size - 2, 0xFFFF))
    if (crc != _uint(setpoint, size - 2, 2) or setpoint[off_frame] != ned_frame
            or _uint(setpoint, off_mask, 2) != type_mask or setpoint[off_target] != follower + 1
            or setpoint[off_target + 1] != autopilot):
        return False
    af = _floats(setpoint, off_af, 3, 4)
    u[0], u[1], u[2] = af[1], af[0], -af[2]  # NED -> world
    box, accel2, last = bounds[0], bounds[1], bounds[2]
    if not (math.isfinite(u[0]) and math.isfinite(u[1]) and math.isfinite(u[2])
            and u[0] * u[0] + u[1] * u[1] + u[2] * u[2] <= accel2):
        return False
    if (len(status) != status_size or status[0] != 67 or status[1] != 90 or status[2] != version
            or status[3] != kind or _uint(status, 4, 2) != follower or _uint(status, 6, 4) != step or step > last):
        return False
    f = _floats(status, 12, 17, 8)
    r = _floats(status, status_size - 24, 3, 8)
    for j in range(6):  # estimate, leader average: inside the arena
        if not abs(f[j]) <= box:
            return False
    ok = (f[10] * f[10] + f[11] * f[11] + f[12] * f[12] <= accel2 and math.isfinite(f[13]) and math.isfinite(f[14])
          and math.isfinite(f[15]) and not (math.isinf(f[6]) or math.isinf(f[7]) or math.isinf(f[8])
                                            or math.isinf(f[9]) or math.isinf(f[16]))
          and r[0] >= 0 and r[1] >= 0 and r[2] >= 0)
    return ok
