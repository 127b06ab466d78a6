"""The sim server's SENSORS of a whole team framed in one compiled pass (protocol.wire.encode_sensors_team).

Only the sim server imports this module (numba, which a follower process never loads: agents/aot.py).
It writes what protocol.wire.encode_sensors packs with struct and pymavlink, byte for byte (tests/
test_protocol.py holds the two equal): the corral header, t, the LOCAL_POSITION_NED frame (MAVLink 2,
unsigned, its payload's trailing zero bytes trimmed down to one, CRC-16/MCRF4XX over all but the magic
plus the message's CRC extra), the row counts, then the rows.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["frame_team"]


@numba.njit(cache=True, nogil=True)
def _put(buf, at, value, width):
    """``value``'s ``width`` low bytes at ``buf[at:]``, little-endian; returns the next offset."""
    for b in range(width):
        buf[at + b] = (value >> (8 * b)) & 0xFF
    return at + width


@numba.njit(cache=True, nogil=True)
def _crc(buf, start, stop, crc):
    """CRC-16/MCRF4XX (MAVLink's X.25) of ``buf[start:stop]`` from state ``crc``."""
    for r in range(start, stop):
        tmp = (buf[r] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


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
