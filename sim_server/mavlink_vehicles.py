"""Every simulated follower as a PX4-like MAVLink vehicle, in real time (``corral sim-server --mavlink``).

The world of sim_server.world (the same plant, leaders, disturbances and sensors as every engine)
advances one control period per wall-clock period. Follower i's vehicle listens on its own UDP port
(``udpin``; a follower, or a router such as MAVProxy, connects with ``udpout:HOST:PORT``) and
behaves as a PX4 multirotor does for a companion computer:

* HEARTBEAT at 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, the armed flag, PX4's custom_mode
  (main mode in bits 16-23: OFFBOARD 6; AUTO 4 with sub mode LOITER 3 in bits 24-31 = hold);
* LOCAL_POSITION_NED at the interval a MAV_CMD_SET_MESSAGE_INTERVAL asks for (1 Hz until then),
  in the vehicle's own local frame: local = world_to_ned(p - origin);
* COMMAND_ACK for every COMMAND_LONG addressed to it: SET_MESSAGE_INTERVAL, COMPONENT_ARM_DISARM,
  DO_SET_MODE (OFFBOARD, AUTO.LOITER, POSCTL); anything else is MAV_RESULT_UNSUPPORTED;
* offboard rules: OFFBOARD is refused (MAV_RESULT_TEMPORARILY_REJECTED) unless accepted setpoints
  have streamed at > 2 Hz for > 1 s; in OFFBOARD, no setpoint for 1 s -> failsafe to hold
  (AUTO.LOITER). Outside OFFBOARD, or disarmed, the vehicle holds where it is (a PD loop on the
  hold point, within the acceleration limit): the simulated vehicles start hovering at the world's
  initial positions;
* setpoints: only SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 3135 (accel only),
  addressed to this vehicle, finite (protocol.wire.decode_setpoint checks it) is applied; every other
  setpoint (another mask, frame, target, or another setpoint message) is counted by reason and dropped.

Over Zenoh it publishes what the followers' detection sources need, every period: the sim server's
sensor model (sim_server.world.World.observe: detections within d_r and the noisy leaders in N_i^l)
on each follower's sensors key, and every leader's state on its state key (the ``vehicles`` source,
where followers publish their own vehicles' states and filter by d_r themselves).

Faults as data (protocol.vehicles.Fault, the scenario's ``[[faults]]`` or ``--faults FILE``), each on
its follower's vehicle at its time on this clock, logged when it starts and ends: ``position_glitch``
(K samples offset by X m, seeded direction), ``position_jump`` (offset from then on), ``nan_field``,
``zero_velocity`` (the velocity fields sent as 0), ``silence`` (the vehicle sends nothing; it still
hears), ``foreign_heartbeat`` (an unsigned ArduPilot or GENERIC heartbeat with the vehicle's system id,
sent to the follower through the vehicle's own socket, as a router would pass it), ``reboot`` (down,
then disarmed in POSCTL with its clock from zero), ``reject_offboard`` (OFFBOARD denied), ``exit``
(the signal to the process on the other end of the link: loopback, direct links only). For each,
the summary says what the vehicle did: how far it went from where the fault began and outside the
hull, and the mode it ended in.

The run is recorded like every engine (summary.json, timeseries.npz in --out), with the vehicles'
counters: setpoints accepted and their rate, rejections by reason, mode changes, failsafes.
Exit codes: 0 done, 2 refused input, 3 the run failed.
"""

from __future__ import annotations

import math
import os
import signal
import time
from collections import Counter
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from protocol.transport import undeclare_all
from protocol.vehicles import stream_windows
from sim_server.world import inside_hull

__all__ = ["SimVehicle", "MavlinkServer", "Injected", "hull_distance"]

# PX4 custom_mode: main mode << 16 | sub mode << 24
_PX4_MAIN_POSCTL = 3
_PX4_MAIN_AUTO = 4
_PX4_MAIN_OFFBOARD = 6
_PX4_SUB_AUTO_LOITER = 3
_HOLD_MODE = (_PX4_MAIN_AUTO << 16) | (_PX4_SUB_AUTO_LOITER << 24)
_OFFBOARD_MODE = _PX4_MAIN_OFFBOARD << 16
_OTHER_SETPOINTS = ("SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET",
                    "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE")
_BOOT_MODE = _PX4_MAIN_POSCTL << 16  # after a reboot: disarmed, position control
_HOLD_KP = 2.0  # [1/s^2] hold point stiffness
_HOLD_KD = 2.5  # [1/s]
_SETTLE_S = 5.0  # a fault's effects are measured until this long after it ended
_FOREIGN_PERIOD_S = 0.2  # foreign heartbeats at 5 Hz: more than the vehicle's own
_FIELDS = ("x", "y", "z", "vx", "vy", "vz")


def _mode_name(custom_mode: int) -> str:
    """PX4's custom_mode as its name (the ones this simulator has)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    names = {(_PX4_MAIN_OFFBOARD, 0): "OFFBOARD", (_PX4_MAIN_AUTO, _PX4_SUB_AUTO_LOITER): "AUTO.LOITER",
             (_PX4_MAIN_POSCTL, 0): "POSCTL"}
    return names.get((main, sub), f"{custom_mode:#x}")


def hull_distance(point, vertices) -> float:
    """Distance from ``point`` (3,) to the tetrahedron ``vertices`` (4, 3): 0 inside [m]."""
    p = np.asarray(point, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    if inside_hull(p, v)[0]:
        return 0.0
    best = float(np.linalg.norm(v - p, axis=1).min())
    for a, b in combinations(range(4), 2):
        e = v[b] - v[a]
        s = min(max(float(np.dot(p - v[a], e) / np.dot(e, e)), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(p - v[a] - s * e)))
    for a, b, c in combinations(range(4), 3):
        n = np.cross(v[b] - v[a], v[c] - v[a])
        n = n / np.linalg.norm(n)
        h = float(np.dot(p - v[a], n))
        q = p - h * n
        # q inside the triangle: the three edge normals agree
        signs = [np.dot(np.cross(v[y] - v[x], q - v[x]), n) for x, y in ((a, b), (b, c), (c, a))]
        if min(signs) >= 0.0 or max(signs) <= 0.0:
            best = min(best, abs(h))
    return best


def _peer_pid(port: int) -> int | None:
    """The process owning the local UDP socket bound to ``port`` (Linux /proc), or None."""
    inodes = set()
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            rows = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if int(cols[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f"socket:[{cols[9]}]")
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") in inodes for fd in fds):
                return int(pid)
        except OSError:
            continue
    return None


@dataclass
class Injected:
    """One fault of the list on its vehicle: when it ran, and what the vehicle did from then on."""

    index: int
    spec: object
    """The protocol.vehicles.Fault."""
    direction: np.ndarray
    """Unit offset direction of a position glitch or jump (seeded) [world]."""
    applied_at: float | None = None
    ended_at: float | None = None
    samples_left: int = 0
    sent: int = 0
    closed: bool = False
    note: str = ""
    start: np.ndarray | None = None
    excursion_m: float = 0.0
    outside_hull_m: float = 0.0
    outside_hull_end_m: float = 0.0
    back_in_hull_s: float | None = None
    modes: list | None = None
    outcome: str = ""
    """The vehicle's mode at the end of the fault's window, and why it is in it."""
    team_outside_hull_end_m: list | None = None
    """Every vehicle's distance outside the hull at the end of the fault's window [m]."""
    window_cut_by: int | None = None
    """The later fault on the same vehicle that began inside this one's window (1-based), else None."""

    def active(self, t: float) -> bool:
        return self.applied_at is not None and (self.ended_at is None or t < self.ended_at)

    def report(self) -> dict:
        f = self.spec
        return {"index": self.index + 1, "kind": f.kind, "follower": f.follower, "at_s": f.at_s,
                "applied_at_s": self.applied_at, "ended_at_s": self.ended_at, "note": self.note,
                "max_excursion_m": round(self.excursion_m, 3), "outside_hull_max_m": round(self.outside_hull_m, 3),
                "outside_hull_end_m": round(self.outside_hull_end_m, 3), "back_in_hull_s": self.back_in_hull_s,
                "modes_after": self.modes or [], "outcome": self.outcome,
                "team_outside_hull_end_m": self.team_outside_hull_end_m, "window_cut_by": self.window_cut_by}


class SimVehicle:
    """Follower i's simulated PX4 vehicle: its link, mode, setpoints and counters (no physics)."""

    def __init__(self, i: int, *, link, system_id: int, origin, accel_limit: float, dt: float, faults=()):
        from protocol import wire

        self.i = i
        self.link = link
        self.system_id = system_id
        self.origin = np.asarray(origin, dtype=np.float64)
        self.accel_limit = accel_limit
        self.dt = dt
        self.armed = False
        self.custom_mode = _HOLD_MODE
        self.hold_point: np.ndarray | None = None
        self.setpoint = np.zeros(3)
        self.last_setpoint_t: float | None = None
        self._stream_since: float | None = None
        self.position_interval_s = 1.0
        self._next_position = 0.0
        self._next_heartbeat = 0.0
        self.accepted = 0
        self.setpoint_times: list[float] = []
        """When each accepted setpoint arrived [s of the run]: the kernel's stamp where the link has one."""
        self.clock_origin: float | None = None
        """time.monotonic() at the run's t = 0 (set by MavlinkServer.run): maps arrival stamps onto t."""
        self.rejected: Counter = Counter()
        self.ignored: Counter = Counter()
        self.acks: Counter = Counter()
        self.events: list[tuple[float, str]] = []
        self.failsafes = 0
        self.offboard_since: float | None = None
        self.over_limit = 0
        self._ep = wire.MavlinkEndpoint(system=system_id, component=wire.AUTOPILOT_COMPONENT)
        self.faults: list[Injected] = list(faults)
        self.mute = self.deaf = False
        self.boot_t0 = 0.0
        self.peak_setpoint = 0.0
        self.zero_setpoints_at_speed = 0
        self.speed = 0.0
        self.modes: list[tuple[float, int, str]] = []
        self._next_foreign = 0.0

    @property
    def offboard(self) -> bool:
        return ((self.custom_mode >> 16) & 0xFF) == _PX4_MAIN_OFFBOARD

    def _set_mode(self, t: float, mode: int, why: str) -> None:
        if mode != self.custom_mode:
            self.events.append((t, f"mode {self.custom_mode:#x} -> {mode:#x} ({why})"))
            self.modes.append((t, mode, why))
            self.custom_mode = mode
            if self.offboard:
                self.offboard_since = t
            else:
                self.offboard_since = None
                self.hold_point = None

    def stream_ok(self, t: float) -> bool:
        """Accepted setpoints at > 2 Hz (no 0.5 s gap) for more than 1 s, up to now."""
        return (self._stream_since is not None and self.last_setpoint_t is not None
                and t - self.last_setpoint_t < 0.5 and self.last_setpoint_t - self._stream_since > 1.0)

    # -- link ----------------------------------------------------------------------
    def service(self, t: float) -> None:
        """Handle everything that arrived."""
        from protocol import wire

        for msg in self.link.poll():
            if self.deaf:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                continue
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                try:
                    u = wire.decode_setpoint(msg.get_msgbuf(), self._ep, follower=self.system_id - 1)
                except wire.WireError as err:
                    self.rejected[err.reason] += 1
                    continue
                arrived = getattr(msg, "arrived_monotonic", None)
                ts = t if arrived is None or self.clock_origin is None else arrived - self.clock_origin
                if self.last_setpoint_t is None or ts - self.last_setpoint_t >= 0.5:
                    self._stream_since = ts
                self.last_setpoint_t = ts
                self.setpoint_times.append(ts)
                self.accepted += 1
                self.setpoint = u
                n = float(np.linalg.norm(u))
                self.peak_setpoint = max(self.peak_setpoint, n)
                if n == 0.0 and self.offboard and self.armed and self.speed > 0.2:
                    self.zero_setpoints_at_speed += 1
                continue
            if kind in _OTHER_SETPOINTS:
                self.rejected[kind] += 1
                continue
            if kind == "COMMAND_LONG":
                if msg.target_system in (0, self.system_id) and msg.target_component in (0, wire.AUTOPILOT_COMPONENT):
                    self._command(t, msg)
                continue
            self.ignored[kind] += 1

    def _ack(self, msg, result_name: str) -> None:
        from protocol.mavlink_link import MAV_RESULT

        self.acks[(int(msg.command), result_name)] += 1
        if not self.mute:
            self.link.command_ack(msg.command, MAV_RESULT[result_name], msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, t: float, msg) -> None:
        from pymavlink.dialects.v20 import common as mav2

        c = int(msg.command)
        if c == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(msg.param1) != mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                return self._ack(msg, "UNSUPPORTED")
            us = msg.param2
            if us < 0:
                self.position_interval_s = math.inf
            elif us == 0:
                self.position_interval_s = 1.0
            else:
                self.position_interval_s = max(us * 1e-6, self.dt)
            self._next_position = t
            return self._ack(msg, "ACCEPTED")
        if c == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 >= 0.5
            if arm != self.armed:
                self.events.append((t, "armed" if arm else "disarmed"))
            self.armed = arm
            return self._ack(msg, "ACCEPTED")
        if c == mav2.MAV_CMD_DO_SET_MODE:
            if not int(msg.param1) & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self._ack(msg, "UNSUPPORTED")
            main, sub = int(msg.param2), int(msg.param3)
            if main == _PX4_MAIN_OFFBOARD:
                if any(f.spec.kind == "reject_offboard" and f.active(t) for f in self.faults):
                    self.events.append((t, "OFFBOARD denied (fault)"))
                    return self._ack(msg, "DENIED")
                if not self.stream_ok(t):
                    self.events.append((t, "OFFBOARD refused: no setpoint stream > 2 Hz for > 1 s"))
                    return self._ack(msg, "TEMPORARILY_REJECTED")
                self._set_mode(t, _OFFBOARD_MODE, "commanded")
                return self._ack(msg, "ACCEPTED")
            if main == _PX4_MAIN_AUTO and sub == _PX4_SUB_AUTO_LOITER or main == _PX4_MAIN_POSCTL:
                self._set_mode(t, (main << 16) | (sub << 24 if main == _PX4_MAIN_AUTO else 0), "commanded")
                return self._ack(msg, "ACCEPTED")
        return self._ack(msg, "UNSUPPORTED")

    # -- physics input ------------------------------------------------------------------
    def control(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """The acceleration the vehicle applies over the coming period [m/s^2; world]."""
        if self.offboard and (self.last_setpoint_t is None or t - self.last_setpoint_t > 1.0):
            self.failsafes += 1
            self._set_mode(t, _HOLD_MODE, "failsafe: no setpoint for 1 s")
        if self.offboard and self.armed:
            u = self.setpoint
            n = float(np.linalg.norm(u))
            if n > self.accel_limit * (1.0 + 1e-6):  # float32 fields: a clamped |u| = limit reads back a hair above
                self.over_limit += 1
                u = u * (self.accel_limit / n)
            return u
        if self.hold_point is None:
            self.hold_point = np.array(position, dtype=np.float64)
        u = -_HOLD_KP * (position - self.hold_point) - _HOLD_KD * velocity
        n = float(np.linalg.norm(u))
        return u * (self.accel_limit / n) if n > self.accel_limit else u

    # -- faults ---------------------------------------------------------------------------
    def faults_tick(self, t: float, engaged_at: float | None, log) -> None:
        """Start and end this vehicle's faults at ``t``; ``engaged_at``: when every vehicle was first in
        OFFBOARD (None: not yet); ``log(text)`` reports each."""
        for f in self.faults:
            spec = f.spec
            origin = 0.0 if spec.since == "start" else engaged_at
            if f.applied_at is None and origin is not None and t >= origin + spec.at_s:
                f.applied_at = t
                f.samples_left = spec.samples or 0
                if spec.duration_s is not None:
                    f.ended_at = t + spec.duration_s
                if spec.kind == "exit":
                    f.ended_at = t
                    f.note = self._signal_peer(spec.signal)
                elif spec.kind == "reboot":
                    self.mute = self.deaf = True
                log(f"fault {f.index + 1} on f{self.i + 1} at {t:.3f} s: {self._describe(f)}")
                self.events.append((t, f"fault {f.index + 1}: {spec.kind}"))
            elif f.applied_at is not None and f.ended_at is not None and f.ended_at <= t and not f.closed:
                f.closed = True
                if spec.kind == "reboot":
                    self._reboot(t)
                log(f"fault {f.index + 1} on f{self.i + 1} ended at {t:.3f} s")
        self.mute = self.deaf or any(f.spec.kind == "silence" and f.active(t) for f in self.faults)
        if t >= self._next_foreign:
            for f in self.faults:
                if f.spec.kind == "foreign_heartbeat" and f.active(t):
                    self._foreign_heartbeat(f.spec)
                    f.sent += 1
                    f.note = f"{f.sent} sent"
                    self._next_foreign = t + _FOREIGN_PERIOD_S

    def _describe(self, f: Injected) -> str:
        spec = f.spec
        what = {k: getattr(spec, k) for k in ("size_m", "samples", "duration_s", "fields", "autopilot", "component",
                                               "signal") if getattr(spec, k) is not None}
        if spec.kind in ("position_glitch", "position_jump"):
            what["direction"] = [round(float(x), 4) for x in f.direction]
        return spec.kind + " " + " ".join(f"{k}={v}" for k, v in what.items()) + (f" ({f.note})" if f.note else "")

    def _signal_peer(self, name: str) -> str:
        peer = self.link.peer
        if peer is None:
            return "no peer to signal"
        pid = _peer_pid(peer[1])
        if pid is None or pid == os.getpid():
            return f"no process owns {peer[0]}:{peer[1]} here"
        try:
            os.kill(pid, getattr(signal, f"SIG{name}"))
        except OSError as err:
            return f"SIG{name} to pid {pid} failed: {err.strerror}"
        return f"SIG{name} sent to pid {pid}"

    def _foreign_heartbeat(self, spec) -> None:
        from pymavlink.dialects.v20 import common as mav2

        autopilot = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA if spec.autopilot == "ardupilot" else mav2.MAV_AUTOPILOT_GENERIC
        comp = 1 if spec.component is None else spec.component
        m = mav2.MAVLink(None, srcSystem=self.system_id, srcComponent=comp)  # unsigned: a third party has no key
        self.link.write(m.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, autopilot, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           0, mav2.MAV_STATE_ACTIVE).pack(m))

    def _reboot(self, t: float) -> None:
        """Back from a reboot: disarmed, POSCTL, its clock and its message rates from scratch."""
        self.mute = self.deaf = False
        self.armed = False
        self._set_mode(t, _BOOT_MODE, "rebooted")
        self.boot_t0 = t
        self.position_interval_s = 1.0
        self._next_position = self._next_heartbeat = t
        self._stream_since = self.last_setpoint_t = None
        self.setpoint = np.zeros(3)
        self.events.append((t, "rebooted"))

    def _reported(self, t: float, position: np.ndarray, velocity: np.ndarray) -> list[float]:
        """LOCAL_POSITION_NED's six fields as the faults make them."""
        from protocol import wire

        p = np.array(position, dtype=np.float64)
        for f in self.faults:
            k = f.spec.kind
            if k == "position_jump" and f.active(t):
                p = p + f.spec.size_m * f.direction
            elif k == "position_glitch" and f.active(t) and f.samples_left > 0:
                p = p + f.spec.size_m * f.direction
                f.samples_left -= 1
                if f.samples_left == 0:
                    f.ended_at = t + 1e-9  # ended with this sample
        fields = [*wire.world_to_ned(p - self.origin), *wire.world_to_ned(velocity)]
        for f in self.faults:
            if f.active(t) and f.spec.kind == "nan_field":
                for name in f.spec.fields:
                    fields[_FIELDS.index(name)] = math.nan
            elif f.active(t) and f.spec.kind == "zero_velocity":
                fields[3:] = [0.0, 0.0, 0.0]
        return fields

    def telemetry(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        from pymavlink.dialects.v20 import common as mav2

        self.speed = float(np.linalg.norm(velocity))
        if self.mute:
            return
        if t >= self._next_heartbeat:
            base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self.link.send_heartbeat(type=mav2.MAV_TYPE_QUADROTOR, autopilot=mav2.MAV_AUTOPILOT_PX4, base_mode=base,
                                     custom_mode=self.custom_mode,
                                     system_status=mav2.MAV_STATE_ACTIVE if self.armed else mav2.MAV_STATE_STANDBY)
            self._next_heartbeat = t + 1.0
        if t >= self._next_position - 1e-9:
            f = self._reported(t, position, velocity)
            self.link.send_local_position(t - self.boot_t0, f[:3], f[3:])
            step = self.position_interval_s
            self._next_position = max(self._next_position + step, t + 0.5 * step)

    def report(self, configured_hz: float) -> dict:
        fewest = stream_windows(self.setpoint_times, [t for t, mode, why in self.modes
                                                      if why == "commanded" and mode != _OFFBOARD_MODE])
        ts = np.array(self.setpoint_times)
        rate = float((ts.size - 1) / (ts[-1] - ts[0])) if ts.size > 1 and ts[-1] > ts[0] else 0.0
        gaps = np.diff(ts) if ts.size > 1 else np.zeros(0)
        # the fewest setpoints in any 1 s window of the stream
        worst_1s = None
        if ts.size and ts[-1] - ts[0] >= 1.0:
            ends = np.searchsorted(ts, ts + 1.0, side="left")
            starts = np.arange(ts.size)
            valid = ts + 1.0 <= ts[-1]
            worst_1s = int((ends - starts)[valid].min()) if valid.any() else None
        return {
            "system_id": self.system_id,
            "port": getattr(self, "port", None),
            "setpoints_accepted": self.accepted,
            "setpoints_rejected": dict(self.rejected),
            "other_messages": dict(self.ignored),
            "setpoint_rate_hz": rate,
            "setpoint_rate_ratio": rate / configured_hz if configured_hz else None,
            "setpoint_max_gap_s": float(gaps.max()) if gaps.size else None,
            "setpoints_fewest_in_1s": worst_1s,
            "setpoint_rate_min_1s_hz": fewest,
            "peak_setpoint_mps2": self.peak_setpoint,
            "zero_setpoints_at_speed": self.zero_setpoints_at_speed,
            "over_accel_limit": self.over_limit,
            "failsafes": self.failsafes,
            "armed": self.armed,
            "custom_mode": self.custom_mode,
            "offboard_since_s": self.offboard_since,
            "link_rejected": dict(self.link.rejected),
            "acks": {f"{c}:{r}": n for (c, r), n in self.acks.items()},
            "events": [f"{t:.3f} {e}" for t, e in self.events],
        }


class MavlinkServer:
    """The world in real time behind N simulated vehicles, and its Zenoh publishers."""

    def __init__(self, sc, vehicles, *, seed: int, ports: list[int], host: str, keys_by_follower: list,
                 session, run_keys, faults=(), log=print):
        from protocol import wire
        from protocol.mavlink_link import MavlinkLink
        from sim_server.world import World

        self.sc = sc
        self.world = World(sc, seed)
        self.n = sc.team.followers
        self.dt = sc.dt
        self.session = session
        self.keys = run_keys
        self.vehicles = []
        self.log = log
        self.injected = [Injected(k, f, self._direction(seed, k, f)) for k, f in enumerate(faults)]
        for i in range(self.n):
            sid = vehicles.system_id(i)
            # the vehicle answers only the follower's own heartbeat's sender (system id, component 191)
            link = MavlinkLink(f"udpin:{host}:{ports[i]}", system=sid, component=wire.AUTOPILOT_COMPONENT,
                               key=keys_by_follower[i], lock_to=(sid, wire.ONBOARD_COMPONENT))
            v = SimVehicle(i, link=link, system_id=sid, origin=vehicles.link_of(i).origin_m,
                           accel_limit=vehicles.accel_limit_mps2, dt=self.dt,
                           faults=[f for f in self.injected if f.spec.follower == i + 1])
            v.port = ports[i]
            self.vehicles.append(v)
        self._ep = wire.MavlinkEndpoint(system=wire.vehicle_system_id(0), component=wire.AUTOPILOT_COMPONENT)
        self._declared = []
        self.overruns = 0
        self.all_offboard_at: float | None = None
        self.all_engaged_wall: float | None = None
        self.last_sample: tuple | None = None

    @staticmethod
    def _direction(seed: int, k: int, fault) -> np.ndarray:
        """A seeded unit vector: the fault's own seed, else the run's with the fault's index."""
        rng = np.random.default_rng([fault.seed] if fault.seed is not None else [seed, k])
        d = rng.normal(size=3)
        return d / np.linalg.norm(d)

    def outside_hull_end(self) -> list[float] | None:
        """Every vehicle's distance outside the leaders' hull at the last sample [m]."""
        if self.last_sample is None:
            return None
        pos, leaders = self.last_sample
        return [round(hull_distance(p, leaders), 3) for p in pos]

    def _cut_by_next(self, f: Injected, t: float) -> bool:
        """Whether a later fault on ``f``'s vehicle began by ``t``: it closes ``f``'s window (named in
        ``f.window_cut_by``, the first such fault)."""
        later = [g for g in self.injected if g is not f and g.spec.follower == f.spec.follower
                 and g.applied_at is not None and g.applied_at <= t
                 and (g.applied_at > f.applied_at or (g.applied_at == f.applied_at and g.index > f.index))]
        if later and f.window_cut_by is None:
            f.window_cut_by = min(later, key=lambda g: (g.applied_at, g.index)).index + 1
        return bool(later)

    def _measure(self, t: float, positions: np.ndarray, leaders: np.ndarray) -> None:
        """Each fault's effect: excursion from where it began, distance outside the hull, modes after."""
        for f in self.injected:
            if f.applied_at is None or t - (f.ended_at if f.ended_at is not None else t) > _SETTLE_S:
                continue
            if self._cut_by_next(f, t):
                continue  # a later fault on this vehicle began: from then on its effects are that fault's
            p = positions[f.spec.follower - 1]
            if f.start is None:
                f.start = p.copy()
            out = hull_distance(p, leaders)
            f.team_outside_hull_end_m = [round(hull_distance(q, leaders), 3) for q in positions]
            # while it lasts (an instant one, an exit: for _SETTLE_S); after it, control moves it with the team
            if f.active(t) or (f.ended_at == f.applied_at and t - f.applied_at <= _SETTLE_S):
                f.excursion_m = max(f.excursion_m, float(np.linalg.norm(p - f.start)))
            f.outside_hull_m = max(f.outside_hull_m, out)
            f.outside_hull_end_m = out
            if f.back_in_hull_s is None and out == 0.0 and f.ended_at is not None and t >= f.ended_at:
                f.back_in_hull_s = round(t - f.ended_at, 3)
            v = self.vehicles[f.spec.follower - 1]
            f.modes = [f"{tm:.3f} {_mode_name(mode)} ({why})" for tm, mode, why in v.modes if tm >= f.applied_at]
            why = v.modes[-1][2] if v.modes else "since start"
            f.outcome = f"{_mode_name(v.custom_mode)}{'' if v.armed else ' disarmed'} ({why})"

    def open(self) -> None:
        import zenoh

        from protocol.keys import leader_state_key

        opts = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True)
        s, k = self.session, self.keys
        self._sensors = [s.declare_publisher(k.sensors(i), **opts) for i in range(self.n)]
        self._leaders = [s.declare_publisher(leader_state_key(k, j), **opts) for j in range(self.sc.team.leaders)]
        self._declared += [*self._sensors, *self._leaders]

    def close(self) -> None:
        undeclare_all(self._declared)
        for v in self.vehicles:
            v.link.close()

    def _publish(self, k: int, t: float) -> None:
        from protocol import wire

        world = self.world
        for pub, obs in zip(self._sensors, world.observe_all()):
            pub.put(wire.encode_sensors(obs, self._ep))
        lp, lv = world.leader_positions_true(), world.leader_velocities_true()
        for j, pub in enumerate(self._leaders):
            pub.put(wire.encode_state(agent=j, leader=True, step=k, t=t, position=lp[j], velocity=lv[j]))

    def run(self, duration_s: float, on_sample, stop) -> float:
        """Serve until ``duration_s`` of wall clock has passed (or ``stop()``); returns the wall time."""
        from protocol.mavlink_link import wait_any

        world, dt = self.world, self.dt
        steps = int(round(duration_s / dt))
        t0 = time.monotonic()
        for v in self.vehicles:
            v.clock_origin = t0
        for k in range(steps + 1):
            due = t0 + k * dt
            while True:
                now = time.monotonic()
                rest = due - now
                if rest <= 0:
                    break
                # wake for incoming setpoints and commands while waiting for the period's end
                wait_any([v.link for v in self.vehicles], min(rest, 0.005))
                for v in self.vehicles:
                    v.service(now - t0)
            if now - due > dt:
                self.overruns += 1
            t = world.t
            wall = now - t0
            for v in self.vehicles:
                v.faults_tick(wall, self.all_engaged_wall, self.log)
                v.service(wall)
            pos, vel = world.positions, world.velocities
            u = np.array([v.control(wall, pos[v.i], vel[v.i]) for v in self.vehicles])
            for v in self.vehicles:
                v.telemetry(wall, pos[v.i], vel[v.i])
            self._publish(k, t)
            if self.all_offboard_at is None and all(v.offboard and v.armed for v in self.vehicles):
                self.all_offboard_at, self.all_engaged_wall = t, wall
            leaders = world.leader_positions_true()
            self._measure(wall, pos, leaders)
            self.last_sample = (pos, leaders)
            on_sample(k, t, pos, leaders, u)
            if k < steps:
                world.step_plant(u)
            if stop():
                break
        return time.monotonic() - t0
