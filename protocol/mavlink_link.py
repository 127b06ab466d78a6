"""MAVLink links to vehicles: pymavlink mavutil connections, the few messages a follower needs, signing.

One :class:`MavlinkLink` is one connection (``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device with a baud rate), MAVLink 2, common
dialect. It sends HEARTBEAT, COMMAND_LONG (MAV_CMD_SET_MESSAGE_INTERVAL, arming, modes, take-off),
COMMAND_ACK and LOCAL_POSITION_NED through pymavlink's own encoders, and the acceleration setpoint
packed by :func:`protocol.wire.encode_setpoint` (the one place that builds it) with this link's
sequence numbers and signature. Receiving never blocks: :meth:`MavlinkLink.poll` drains what has
arrived, drops what failed to parse or to authenticate, and counts it by reason.

Who may talk on a UDP link. ``udpout`` takes datagrams only from the address it sends to; ``udpin``
with ``lock_to=(system, component)`` answers nobody and drops everything but that sender's HEARTBEAT
until one arrives (authenticated, on a signed link), then locks to the address it came from: other
senders are dropped (``other_peer``) and never become recipients. (pymavlink's own ``udpin`` sends
to every address it ever heard from.) Unknown message ids are dropped (``unknown_id``); on a signed
link so is every frame without a verified signature, unknown ids included (pymavlink returns those
before it checks any signature).

Signing (MAVLink 2, optional per link): the 32-byte key comes from a file (:func:`read_key_file`),
never from the command line, and is never logged. With a key, every incoming message must carry a
valid signature with a timestamp newer than the last one of its stream (link id, system,
component); unsigned, wrongly signed and replayed messages are rejected and counted
(``unsigned``, ``bad_signature``, ``replayed``, ``stale_stream``).

pymavlink 2.4.50's ``MAVLink.check_signature`` stores a stream's timestamp *before* it verifies the
signature, so one forged packet with a far-future timestamp makes every later genuine packet of
that stream look replayed. :func:`guard_signature_check` replaces the check on a link's parser
with one that verifies first and only then stores the timestamp (as the C library does).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import hmac
import os
import select
import socket
import stat
import struct
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before mavutil picks its dialect: MAVLink 2 (signing needs it)

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav2  # noqa: E402

from protocol import wire  # noqa: E402

__all__ = [
    "MavlinkLink", "Heartbeat", "wait_any", "read_key_file", "guard_signature_check", "SigningError",
    "signing_timestamp_now", "px4_main_mode", "MAV_RESULT", "ARMED_FLAG",
]

mavutil.set_dialect("common")

ARMED_FLAG = mav2.MAV_MODE_FLAG_SAFETY_ARMED
MAV_RESULT = {v.name.removeprefix("MAV_RESULT_"): k for k, v in mav2.enums["MAV_RESULT"].items()
              if v.name != "MAV_RESULT_ENUM_END"}

_EPOCH_2015 = 1420070400
_SIGN_TS = struct.Struct("<IH")  # the 48-bit timestamp as pymavlink packs it


def px4_main_mode(custom_mode: int) -> int:
    """PX4's main mode from HEARTBEAT.custom_mode: (custom_mode >> 16) & 0xFF."""
    return (int(custom_mode) >> 16) & 0xFF


def signing_timestamp_now() -> int:
    """MAVLink 2 signing timestamp now: 10 us units since 2015-01-01 00:00 UTC."""
    return int((max(time.time(), _EPOCH_2015) - _EPOCH_2015) * 100_000)


class SigningError(ValueError):
    """A signing key file was refused (the message names the file, never its contents)."""


def read_key_file(path: str | os.PathLike) -> bytes:
    """The 32-byte signing key in ``path``: 64 hex digits (whitespace ignored) or 32 raw bytes.

    Refused: a missing file, any other content, and a file that group or others may read
    (chmod 600 it), like ssh does with private keys.
    """
    p = Path(path)
    try:
        st = p.stat()
        raw = p.read_bytes()
    except OSError as err:
        raise SigningError(f"signing key file {p}: {err.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningError(f"signing key file {p}: readable by group or others (mode {stat.S_IMODE(st.st_mode):o}); "
                           "chmod 600 it")
    text = raw.strip()
    if len(text) == 64:
        with contextlib.suppress(UnicodeDecodeError, ValueError):
            return bytes.fromhex(text.decode("ascii"))
    if len(raw) == 32:
        return raw
    raise SigningError(f"signing key file {p}: expected 64 hex digits or 32 raw bytes ({len(raw)} bytes found)")


def guard_signature_check(mav, counters: Counter) -> None:
    """Replace ``mav.check_signature`` (a pymavlink MAVLink object with a key set) by a checked one.

    Verify the signature first; only a genuine packet may then be judged on its timestamp and move
    the stream's timestamp (and our own outgoing one) forward. Rejections are counted in
    ``counters`` by reason. An unsigned message on a signed link is counted as ``unsigned`` by the
    unsigned-message callback this installs (which accepts none).
    """
    state = {"signed_failed": False}

    def check_signature(msgbuf, src_system, src_component) -> bool:
        sig = mav.signing
        key = sig.secret_key
        state["signed_failed"] = True
        expected = hashlib.sha256(bytes(key) + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            counters["bad_signature"] += 1
            return False
        tlow, thigh = _SIGN_TS.unpack(bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = sig.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                counters["replayed"] += 1
                return False
        elif timestamp + 6_000_000 < sig.timestamp:  # a new stream more than 60 s behind our clock
            counters["stale_stream"] += 1
            return False
        sig.stream_timestamps[stream] = timestamp
        sig.timestamp = max(sig.timestamp, timestamp)
        state["signed_failed"] = False
        return True

    def allow_unsigned(_mav, _msg_id) -> bool:
        # pymavlink calls this for unsigned messages, and again after a failed signature (counted above)
        if state["signed_failed"]:
            state["signed_failed"] = False
        else:
            counters["unsigned"] += 1
        return False

    mav.check_signature = check_signature
    mav.signing.allow_unsigned_callback = allow_unsigned


_STAMP_SPACE = socket.CMSG_SPACE(16)  # one struct timespec
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)
"""Python's socket module lacks the constant; 35 is Linux's asm-generic value (x86-64, arm64)."""


def _arrival(ancillary, to_monotonic: float) -> float | None:
    """The kernel's arrival stamp of a datagram (SO_TIMESTAMPNS) on the time.monotonic() clock, or None."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack("qq", data[:16])
            return sec + nsec * 1e-9 + to_monotonic
    return None


def wait_any(links, timeout: float) -> bool:
    """Block until one of ``links`` has bytes to read or ``timeout`` [s] passes."""
    fds = [fd for fd in (getattr(link.conn, "fd", None) for link in links) if fd is not None]
    if not fds:
        time.sleep(min(timeout, 0.01))
        return True
    try:
        r, _, _ = select.select(fds, [], [], max(0.0, timeout))
    except (OSError, ValueError):
        return False
    return bool(r)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The fields of a HEARTBEAT the engagement rules read."""

    system: int
    component: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & ARMED_FLAG)

    @property
    def is_vehicle(self) -> bool:
        """An autopilot's heartbeat (not a ground station's, a companion's or a router's)."""
        return self.autopilot != mav2.MAV_AUTOPILOT_INVALID and self.type not in (
            mav2.MAV_TYPE_GCS, mav2.MAV_TYPE_ONBOARD_CONTROLLER)


class MavlinkLink:
    """One pymavlink connection as system ``system`` / component ``component``, optionally signed.

    ``key``: the 32-byte signing key (from :func:`read_key_file`) or None for an unsigned link.
    """

    def __init__(self, url: str, *, system: int, component: int, baud: int | None = None,
                 key: bytes | None = None, link_id: int = 0, lock_to: tuple[int, int] | None = None):
        self.url = url
        self.lock_to = lock_to
        self.peer: tuple[str, int] | None = None
        """The one address a UDP link takes datagrams from (udpout: its destination; udpin: the locked peer)."""
        self.system = system
        self.component = component
        self.rejected: Counter = Counter()
        self.received: Counter = Counter()
        self.sent: Counter = Counter()
        kwargs = {"baud": baud} if baud else {}
        self.conn = mavutil.mavlink_connection(url, source_system=system, source_component=component,
                                               dialect="common", autoreconnect=url.startswith("tcp:"), **kwargs)
        self.mav = self.conn.mav
        self.signed = key is not None
        if key is not None:
            if len(key) != 32:
                raise SigningError("signing key: must be 32 bytes")
            self.conn.setup_signing(bytes(key), sign_outgoing=True, initial_timestamp=signing_timestamp_now(),
                                    link_id=link_id)
            guard_signature_check(self.mav, self.rejected)
        # wire.encode_setpoint packs with this endpoint: this link's sequence numbers and signature
        self.endpoint = wire.MavlinkEndpoint(system=system, component=component)
        self.endpoint.mav = self.mav
        self._udp = url.startswith(("udpin:", "udpout:"))
        self._stamped = False
        if self._udp and _SO_TIMESTAMPNS is not None:
            # the kernel stamps each datagram as it arrives: arrival times free of this process's stalls
            with contextlib.suppress(AttributeError, OSError):
                self.conn.port.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamped = True
        if url.startswith("udpout:"):
            host, port = url.split(":")[1:]
            self.peer = (socket.gethostbyname(host), int(port))

    # -- receiving -------------------------------------------------------------
    def wait(self, timeout: float) -> bool:
        """Block until bytes arrive or ``timeout`` [s] passes; True if something is readable."""
        return wait_any([self], timeout)

    def poll(self, limit: int = 1000) -> list:
        """Every message that has arrived (never blocks); rejected frames are counted, not returned."""
        if self._udp:
            return self._poll_udp(limit)
        out = []
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except (OSError, mav2.MAVError) as err:  # a refused frame the parser raised instead of reporting
                self.rejected["bad_data"] += 1
                if isinstance(err, OSError):
                    break
                continue
            if msg is None:
                break
            if self._accept(msg):
                out.append(msg)
        return out

    def _accept(self, msg) -> bool:
        """Count ``msg`` as received, or as rejected by reason (False)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            if "signature" not in str(getattr(msg, "reason", "")):  # signature failures were counted by the guard
                self.rejected["bad_data"] += 1
            return False
        if msg.get_msgId() < 0 or kind.startswith("UNKNOWN"):
            self.rejected["unknown_id"] += 1
            return False
        if self.signed and not getattr(msg, "_signed", False):
            self.rejected["unsigned"] += 1
            return False
        self.received[kind] += 1
        return True

    def _poll_udp(self, limit: int) -> list:
        """:meth:`poll` on a UDP link: one datagram at a time, so each message's sender is known."""
        sock, mav, out = self.conn.port, self.mav, []
        # SO_TIMESTAMPNS stamps are CLOCK_REALTIME: mapped onto time.monotonic() once per poll
        to_monotonic = time.monotonic() - time.time()
        for _ in range(limit):
            try:
                if self._stamped:
                    data, ancillary, _flags, addr = sock.recvmsg(65535, _STAMP_SPACE)
                else:
                    data, addr = sock.recvfrom(65535)
                    ancillary = ()
            except OSError as err:
                if err.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                continue  # ECONNREFUSED: an ICMP for an earlier datagram, nothing to read
            if self.peer is not None and addr != self.peer:
                self.rejected["other_peer"] += 1
                continue
            try:
                msgs = mav.parse_buffer(data) or []
            except mav2.MAVError:
                self.rejected["bad_data"] += 1
                continue
            arrived = _arrival(ancillary, to_monotonic)
            for msg in msgs:
                if not self._accept(msg):
                    continue
                msg.arrived_monotonic = arrived
                if self.peer is None and self.lock_to is not None:
                    if msg.get_type() != "HEARTBEAT" or (msg.get_srcSystem(), msg.get_srcComponent()) != self.lock_to:
                        self.rejected["before_lock"] += 1
                        continue
                    self.peer = addr
                    self.conn.clients = {addr}
                elif self.peer is None:
                    self.conn.clients.add(addr)  # no lock asked for: pymavlink's udpin
                out.append(msg)
        return out

    @staticmethod
    def heartbeat_of(msg) -> Heartbeat:
        return Heartbeat(system=msg.get_srcSystem(), component=msg.get_srcComponent(), type=msg.type,
                         autopilot=msg.autopilot, base_mode=msg.base_mode, custom_mode=msg.custom_mode,
                         system_status=msg.system_status)

    # -- sending ----------------------------------------------------------------
    def send_heartbeat(self, *, type: int = mav2.MAV_TYPE_ONBOARD_CONTROLLER,
                       autopilot: int = mav2.MAV_AUTOPILOT_INVALID, base_mode: int = 0, custom_mode: int = 0,
                       system_status: int = mav2.MAV_STATE_ACTIVE) -> None:
        """HEARTBEAT; the defaults are a companion computer's (MAV_TYPE_ONBOARD_CONTROLLER, no autopilot)."""
        self.mav.heartbeat_send(type, autopilot, base_mode, custom_mode, system_status)
        self.sent["HEARTBEAT"] += 1

    def command_long(self, target_system: int, target_component: int, command: int, params=(),
                     confirmation: int = 0) -> None:
        """COMMAND_LONG with up to 7 params (the rest 0)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.mav.command_long_send(target_system, target_component, command, confirmation, *p[:7])
        self.sent["COMMAND_LONG"] += 1

    def request_message_interval(self, target_system: int, target_component: int, message_id: int,
                                 rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``message_id`` every 1/rate_hz s."""
        self.command_long(target_system, target_component, mav2.MAV_CMD_SET_MESSAGE_INTERVAL,
                          (message_id, int(round(1e6 / rate_hz))))

    def command_ack(self, command: int, result: int, target_system: int, target_component: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, target_system, target_component)
        self.sent["COMMAND_ACK"] += 1

    def send_local_position(self, t_boot_s: float, ned, vel_ned) -> None:
        """LOCAL_POSITION_NED (the vehicle side: the MAVLink sim server)."""
        n, e, d = (float(x) for x in ned)
        vn, ve, vd = (float(x) for x in vel_ned)
        self.mav.local_position_ned_send(int(t_boot_s * 1000.0) & 0xFFFFFFFF, n, e, d, vn, ve, vd)
        self.sent["LOCAL_POSITION_NED"] += 1

    def send_setpoint(self, *, target_system: int, t: float, accel_world) -> None:
        """SET_POSITION_TARGET_LOCAL_NED to ``target_system``'s autopilot, accel only, packed by
        protocol.wire (which refuses non-finite values; it addresses "follower" f's vehicle as
        system f + 1, so the target is passed as that follower index)."""
        self.write(wire.encode_setpoint(self.endpoint, follower=target_system - 1, t=t, accel=accel_world))
        self.sent["SET_POSITION_TARGET_LOCAL_NED"] += 1

    def write(self, buf: bytes) -> None:
        self.conn.write(buf)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.close()
