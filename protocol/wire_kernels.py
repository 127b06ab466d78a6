"""A follower's per-step codecs as kernels: protocol.wire's SENSORS and ESTIMATE readers as accepting passes,
and its setpoint writer byte for byte, in the subset of Python that numba compiles.

No numba here: a follower process never loads it (agents/aot.py). These are plain functions, compiled by
whoever runs them: agents/aot.py exports them ahead of time for follower processes, and agents.jit.kernel
JIT-compiles them elsewhere (tests, a machine without a C compiler). protocol.wire stays the owner of the
format: it derives the layout numbers they check against (``sensors_spec``, ``estimate_spec``,
``answer_spec``), and its :class:`protocol.wire.FollowerCodec` hands whatever a reader does not accept to the
Python readers, which accept it or name the refusal (so every refusal keeps its reason and its count). A
reader here accepts only what those readers accept, with the same numbers (tests/test_protocol.py holds them
to it on random and corrupted messages).

The byte-level helpers (:data:`HELPERS`: the little-endian integers, MAVLink's CRC, the corral header) are
written once here and called by every kernel, this module's and protocol.wire_team's: a compiled function can
call only compiled ones, so whoever compiles the kernels compiles the helpers first (:func:`compile_helpers`,
with its own numba decorator; this module never imports numba). Numba checks no index: every read is behind a
length check.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["KERNELS", "HELPERS", "compile_helpers", "uint_le", "put_le", "crc_x25", "crc_x25_byte", "boot_ms",
           "read_sensors",
           "read_estimate", "encode_setpoint", "encode_estimate", "encode_status"]

KERNELS = ("read_sensors", "read_estimate", "encode_setpoint")
"""The kernels a follower process calls from Python (agents/aot.py exports them)."""

HELPERS = ("uint_le", "put_le", "crc_x25_byte", "crc_x25", "put_header", "boot_ms")
"""The helpers the kernels call, compiled by :func:`compile_helpers` before any kernel is."""


def compile_helpers(njit) -> None:
    """Replace each of :data:`HELPERS` by ``njit(helper)`` (numba's decorator, with the caller's options), once:
    the kernels here and in protocol.wire_team call them as compiled functions. A follower process running its
    kernels compiled ahead of time never calls this (the helpers are compiled into them)."""
    g = globals()
    if g.get("_compiled_by") is None:
        for name in HELPERS:
            g[name] = njit(g[name])
        g["_compiled_by"] = njit


def boot_ms(t):
    """MAVLink's time_boot_ms of sample time ``t`` [s]: whole milliseconds (rounded half to even), modulo 2^32."""
    return int(round(t * 1000.0)) & 0xFFFFFFFF


def uint_le(buf, at, width):
    """The unsigned little-endian integer of ``width`` bytes at ``buf[at:]``."""
    value = 0
    for b in range(width):
        value |= np.int64(buf[at + b]) << (8 * b)
    return value


def put_le(buf, at, value, width):
    """``value``'s ``width`` low bytes at ``buf[at:]``, little-endian; returns the next offset."""
    for b in range(width):
        buf[at + b] = (value >> (8 * b)) & 0xFF
    return at + width


def crc_x25_byte(byte, crc):
    """CRC-16/MCRF4XX (MAVLink's X.25) state ``crc`` after one more ``byte``."""
    tmp = (byte ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


def crc_x25(buf, start, stop, crc):
    """CRC-16/MCRF4XX of ``buf[start:stop]`` from state ``crc``."""
    for r in range(start, stop):
        crc = crc_x25_byte(np.int64(buf[r]), crc)
    return crc


def put_header(out, at, version, kind, follower, step, exchange):
    """protocol.wire's 12-byte header (magic, version, kind, follower, step, exchange) at ``out[at:]``."""
    out[at], out[at + 1], out[at + 2], out[at + 3] = 67, 90, version, kind
    put_le(out, at + 4, follower, 2)
    put_le(out, at + 6, step, 4)
    put_le(out, at + 10, exchange, 2)


def read_sensors(buf, due, spec, bounds, out):
    """The SENSORS ``buf`` if protocol.wire.read_sensors (with the limits and the addressee) and then
    check_step(step, ``due``) accept it: its numbers go to ``out`` ((rows, 3) float64, C order) [world]: row 0
    the position, row 1 the velocity, then the detections, the leaders' positions and velocities and the next
    step's two blocks, in that order.

    Returns (look-ahead flag, detections, leader positions, leader velocities, next positions, next
    velocities, t, t_{k+1}): the flag and the blocks' row counts, the two times as read. A flag of -1: not
    accepted here, protocol.wire.read_sensors decides (and names the refusal). ``spec``, ``bounds``:
    protocol.wire.sensors_spec.
    """
    (follower, version, kind, frame_size, payload, msg_id, crc_extra, max_det, max_leaders, steps, head,
     blocks) = (spec[0], spec[1], spec[2], spec[3], spec[4], spec[5], spec[6], spec[7], spec[8], spec[9],
                spec[10], spec[11])
    box, speed, dt = bounds[0], bounds[1], bounds[2]

    no = (-1, 0, 0, 0, 0, 0, 0.0, 0.0)
    n = len(buf)
    rows_at = head + frame_size + blocks
    if n < rows_at or buf[0] != 67 or buf[1] != 90 or buf[2] != version or buf[3] != kind:
        return no
    step = uint_le(buf, 6, 4)
    if uint_le(buf, 4, 2) != follower or step != due or step > steps or uint_le(buf, head - 2, 2) != frame_size:
        return no
    # LOCAL_POSITION_NED, a whole unsigned MAVLink 2 frame whose CRC checks (protocol.wire._whole_frame)
    fr = head
    if (buf[fr] != 0xFD or buf[fr + 1] != payload or buf[fr + 2] != 0 or uint_le(buf, fr + 7, 3) != msg_id):
        return no
    crc = crc_x25_byte(np.int64(crc_extra), crc_x25(buf, fr + 1, fr + frame_size - 2, 0xFFFF))  # not the magic
    if crc != uint_le(buf, fr + frame_size - 2, 2):
        return no
    bl = head + frame_size
    n_det, n_lp, n_lv = uint_le(buf, bl, 2), uint_le(buf, bl + 2, 2), uint_le(buf, bl + 4, 2)
    ahead, n_lp1, n_lv1 = np.int64(buf[bl + 6]), uint_le(buf, bl + 15, 2), uint_le(buf, bl + 17, 2)
    total = n_det + n_lp + n_lv + n_lp1 + n_lv1
    if (ahead > 1 or (ahead == 0 and (n_lp1 != 0 or n_lv1 != 0)) or n - rows_at != 24 * total
            or n_det > max_det or n_lp > max_leaders or n_lv > max_leaders or n_lp1 > max_leaders
            or n_lv1 > max_leaders or out.shape[0] < 2 + total):
        return no
    # the floats: t, t_{k+1}, the frame's six (float32, from its payload's 5th byte) and the rows
    scratch = np.empty(4, dtype=np.float64)
    sb = scratch.view(np.uint8)
    for b in range(8):
        sb[b] = buf[12 + b]
        sb[8 + b] = buf[bl + 7 + b]
    t, t1 = scratch[0], scratch[1]
    if not (t == step * dt and (ahead == 0 or (step < steps and t1 == (step + 1) * dt))):
        return no
    for b in range(24):
        sb[b] = buf[fr + 14 + b]
    ned = scratch.view(np.float32)
    x, y, z = np.float64(ned[0]), np.float64(ned[1]), np.float64(ned[2])
    vx, vy, vz = np.float64(ned[3]), np.float64(ned[4]), np.float64(ned[5])
    if not (abs(x) <= box and abs(y) <= box and abs(z) <= box and abs(vx) <= speed and abs(vy) <= speed
            and abs(vz) <= speed):
        return no
    flat = out.reshape(out.size)
    ob = flat.view(np.uint8)
    for b in range(24 * total):
        ob[48 + b] = buf[rows_at + b]
    # every row within the speed bound; the positions (detections, leaders', the next step's) in the arena too
    b1 = n_det + n_lp
    b2 = b1 + n_lv
    b3 = b2 + n_lp1
    for r in range(total):
        bound = box if r < b1 or (b2 <= r < b3) else speed
        for m in range(3):
            v = out[2 + r, m]
            if not (abs(v) <= speed and abs(v) <= bound):
                return no
    out[0, 0], out[0, 1], out[0, 2] = y, x, -z  # LOCAL_NED -> world (protocol.wire.ned_to_world)
    out[1, 0], out[1, 1], out[1, 2] = vy, vx, -vz
    return ahead, n_det, n_lp, n_lv, n_lp1, n_lv1, t, t1


def read_estimate(buf, due, spec, box, estimate, drift, degree, r):
    """Whether the ESTIMATE ``buf`` on neighbour j's key passes protocol.wire.read_estimate(sender=j),
    check_step(step * exchanges + exchange, ``due``, last) and check_estimate_values; if so its degree,
    estimate and drift go to row ``r`` of ``degree`` (d,), ``estimate`` and ``drift`` (d, 3) (a controller's
    ``received``), and nothing is written otherwise. ``spec``: protocol.wire.estimate_spec; ``box``: the
    arena's half-width [m].
    """
    size, version, kind, sender, degree_due, per, last, followers, substeps, steps = (
        spec[0], spec[1], spec[2], spec[3], spec[4], spec[5], spec[6], spec[7], spec[8], spec[9])

    if len(buf) != size or buf[0] != 67 or buf[1] != 90 or buf[2] != version or buf[3] != kind:
        return False
    step, exchange, deg = uint_le(buf, 6, 4), uint_le(buf, 10, 2), uint_le(buf, 12, 2)
    k = step * per + exchange
    if (uint_le(buf, 4, 2) != sender or k > last or k != due or sender >= followers or deg != degree_due
            or exchange >= substeps or step > steps):
        return False
    f = np.empty(6, dtype=np.float64)
    fb = f.view(np.uint8)
    for b in range(48):
        fb[b] = buf[14 + b]
    for m in range(6):
        if not abs(f[m]) <= box:
            return False
    degree[r] = deg
    estimate[r, 0], estimate[r, 1], estimate[r, 2] = f[0], f[1], f[2]
    drift[r, 0], drift[r, 1], drift[r, 2] = f[3], f[4], f[5]
    return True


def encode_setpoint(u, boot_ms, seq, system, component, target, spec, out):
    """protocol.wire.encode_setpoint's frame of acceleration ``u`` (3,) [m/s^2; world] for an unsigned endpoint
    (``seq``, ``system``, ``component``: its pymavlink state) to vehicle ``target``'s autopilot, byte for byte,
    into ``out`` (uint8, at least the frame's size); returns the frame's length, or 0 where
    protocol.wire.encode_setpoint must decide (a number not finite or beyond float32, a field beyond its
    byte: it raises). ``spec``: protocol.wire.answer_spec (the frame's layout)."""
    size, length, msg_id, crc_extra, off_af, off_mask, off_target, off_frame = (
        spec[0], spec[1], spec[2], spec[3], spec[4], spec[5], spec[6], spec[7])
    ned_frame, type_mask, autopilot = spec[11], spec[12], spec[13]
    if out.shape[0] < size or not (0 <= seq < 256 and 0 <= system < 256 and 0 <= component < 256
                                   and 0 <= target < 256 and 0 <= boot_ms < 2 ** 32):
        return 0
    a = np.empty(3, dtype=np.float32)
    an, ae, ad = u[1], u[0], -u[2]  # world -> LOCAL_NED (protocol.wire.world_to_ned)
    for m, v in enumerate((an, ae, ad)):
        if not math.isfinite(v):
            return 0
        a[m] = np.float32(v)
        if math.isinf(a[m]):  # beyond float32: struct refuses it (OverflowError)
            return 0
    head = 10
    for b in range(size):
        out[b] = 0
    put_le(out, head, boot_ms, 4)
    ab = a.view(np.uint8)
    for b in range(12):
        out[off_af + b] = ab[b]
    out[off_mask], out[off_mask + 1] = type_mask & 0xFF, (type_mask >> 8) & 0xFF
    out[off_target], out[off_target + 1], out[off_frame] = target, autopilot, ned_frame
    n = length
    while n > 1 and out[head + n - 1] == 0:  # MAVLink 2 trims the payload's trailing zero bytes, one kept
        n -= 1
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = 0xFD, n, 0, 0, seq, system, component
    out[7], out[8], out[9] = msg_id & 0xFF, (msg_id >> 8) & 0xFF, (msg_id >> 16) & 0xFF
    crc = crc_x25_byte(np.int64(crc_extra), crc_x25(out, 1, head + n, 0xFFFF))  # all but the magic
    out[head + n], out[head + n + 1] = crc & 0xFF, crc >> 8
    return head + n + 2


def encode_estimate(follower, step, degree, estimate, drift, spec, out, at):
    """protocol.wire.encode_estimate's message (exchange 0) of p_i^d ``estimate`` and D_i ``drift`` (3,) at
    ``out[at:]`` (uint8), byte for byte; returns where it ends, or -1 where it does not fit or a field is beyond
    its bytes (protocol.wire decides). ``spec``: protocol.wire.estimate_spec (its size, version, kind)."""
    size, version, kind = spec[0], spec[1], spec[2]
    if at < 0 or out.shape[0] < at + size or not (0 <= follower < 2 ** 16 and 0 <= step < 2 ** 32
                                                    and 0 <= degree < 2 ** 16):
        return -1
    put_header(out, at, version, kind, follower, step, 0)
    put_le(out, at + 12, degree, 2)
    f = np.empty(6, dtype=np.float64)
    for m in range(3):
        f[m] = estimate[m]
        f[3 + m] = drift[m]
    fb = f.view(np.uint8)
    for b in range(48):
        out[at + 14 + b] = fb[b]
    return at + size


def encode_status(follower, step, floats, counters, ratios, spec, out, at):
    """protocol.wire.encode_status_values's STATUS of ``floats`` (its 17 numbers in the wire's order),
    ``counters`` (int64, protocol.wire.COUNTER_FIELDS' order) and ``ratios`` (RATIO_FIELDS') at ``out[at:]``,
    byte for byte; returns where it ends, or -1 where it does not fit or a field is beyond its bytes (a
    negative counter: protocol.wire decides). ``spec``: protocol.wire.status_spec (size, version, kind)."""
    size, version, kind = spec[0], spec[1], spec[2]
    nf, nc, nr = floats.shape[0], counters.shape[0], ratios.shape[0]
    if at < 0 or out.shape[0] < at + size or 12 + 8 * (nf + nc + nr) != size or not (
            0 <= follower < 2 ** 16 and 0 <= step < 2 ** 32):
        return -1
    for c in range(nc):
        if counters[c] < 0:
            return -1
    put_header(out, at, version, kind, follower, step, 0)
    f = np.empty(nf + nr, dtype=np.float64)
    for m in range(nf):
        f[m] = floats[m]
    for m in range(nr):
        f[nf + m] = ratios[m]
    fb = f.view(np.uint8)
    for b in range(8 * nf):
        out[at + 12 + b] = fb[b]
    c0 = at + 12 + 8 * nf
    for c in range(nc):
        put_le(out, c0 + 8 * c, counters[c], 8)
    r0 = c0 + 8 * nc
    for b in range(8 * nr):
        out[r0 + b] = fb[8 * nf + b]
    return at + size
