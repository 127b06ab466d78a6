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

The run is recorded like every engine (summary.json, timeseries.npz in --out), with the vehicles'
counters: setpoints accepted and their rate, rejections by reason, mode changes, failsafes.
Exit codes: 0 done, 2 refused input, 3 the run failed.
"""

from __future__ import annotations

import math
import time
from collections import Counter

import numpy as np

from protocol.transport import undeclare_all

__all__ = ["SimVehicle", "MavlinkServer"]

# PX4 custom_mode: main mode << 16 | sub mode << 24
_PX4_MAIN_POSCTL = 3
_PX4_MAIN_AUTO = 4
_PX4_MAIN_OFFBOARD = 6
_PX4_SUB_AUTO_LOITER = 3
_HOLD_MODE = (_PX4_MAIN_AUTO << 16) | (_PX4_SUB_AUTO_LOITER << 24)
_OFFBOARD_MODE = _PX4_MAIN_OFFBOARD << 16
_OTHER_SETPOINTS = ("SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET",
                    "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE")
_HOLD_KP = 2.0  # [1/s^2] hold point stiffness
_HOLD_KD = 2.5  # [1/s]


class SimVehicle:
    """Follower i's simulated PX4 vehicle: its link, mode, setpoints and counters (no physics)."""

    def __init__(self, i: int, *, link, system_id: int, origin, accel_limit: float, dt: float):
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
        self.first_setpoint_t: float | None = None
        self.setpoint_times: list[float] = []
        self.rejected: Counter = Counter()
        self.ignored: Counter = Counter()
        self.acks: Counter = Counter()
        self.events: list[tuple[float, str]] = []
        self.failsafes = 0
        self.offboard_since: float | None = None
        self.over_limit = 0
        self.peers_seen = False
        self._ep = wire.MavlinkEndpoint(system=system_id, component=wire.AUTOPILOT_COMPONENT)

    @property
    def offboard(self) -> bool:
        return ((self.custom_mode >> 16) & 0xFF) == _PX4_MAIN_OFFBOARD

    def _set_mode(self, t: float, mode: int, why: str) -> None:
        if mode != self.custom_mode:
            self.events.append((t, f"mode {self.custom_mode:#x} -> {mode:#x} ({why})"))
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
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self.peers_seen = True
                continue
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                try:
                    u = wire.decode_setpoint(msg.get_msgbuf(), self._ep, follower=self.system_id - 1)
                except wire.WireError as err:
                    self.rejected[err.reason] += 1
                    continue
                if self.last_setpoint_t is None or t - self.last_setpoint_t >= 0.5:
                    self._stream_since = t
                self.last_setpoint_t = t
                if self.first_setpoint_t is None:
                    self.first_setpoint_t = t
                self.setpoint_times.append(t)
                self.accepted += 1
                self.setpoint = u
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
                if not self.stream_ok(t):
                    self.events.append((t, "OFFBOARD refused: no setpoint stream > 2 Hz for > 1 s"))
                    return self._ack(msg, "TEMPORARILY_REJECTED")
                self._set_mode(t, _OFFBOARD_MODE, "commanded")
                return self._ack(msg, "ACCEPTED")
            if main == _PX4_MAIN_AUTO and sub == _PX4_SUB_AUTO_LOITER or main == _PX4_MAIN_POSCTL:
                self._set_mode(t, (main << 16) | (sub << 24 if main == _PX4_MAIN_AUTO else 0), "commanded")
                return self._ack(msg, "ACCEPTED")
            return self._ack(msg, "UNSUPPORTED")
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

    def telemetry(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        from pymavlink.dialects.v20 import common as mav2

        from protocol import wire

        if t >= self._next_heartbeat:
            base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self.link.send_heartbeat(type=mav2.MAV_TYPE_QUADROTOR, autopilot=mav2.MAV_AUTOPILOT_PX4, base_mode=base,
                                     custom_mode=self.custom_mode,
                                     system_status=mav2.MAV_STATE_ACTIVE if self.armed else mav2.MAV_STATE_STANDBY)
            self._next_heartbeat = t + 1.0
        if t >= self._next_position - 1e-9:
            self.link.send_local_position(t, wire.world_to_ned(position - self.origin), wire.world_to_ned(velocity))
            step = self.position_interval_s
            self._next_position = max(self._next_position + step, t + 0.5 * step)

    def report(self, configured_hz: float) -> dict:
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
            "over_accel_limit": self.over_limit,
            "failsafes": self.failsafes,
            "armed": self.armed,
            "custom_mode": self.custom_mode,
            "offboard_since_s": self.offboard_since,
            "signing_rejected": dict(self.link.rejected),
            "acks": {f"{c}:{r}": n for (c, r), n in self.acks.items()},
            "events": [f"{t:.3f} {e}" for t, e in self.events],
        }


class MavlinkServer:
    """The world in real time behind N simulated vehicles, and its Zenoh publishers."""

    def __init__(self, sc, vehicles, *, seed: int, ports: list[int], host: str, keys_by_follower: list,
                 session, run_keys):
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
        for i in range(self.n):
            sid = vehicles.system_id(i)
            link = MavlinkLink(f"udpin:{host}:{ports[i]}", system=sid, component=wire.AUTOPILOT_COMPONENT,
                               key=keys_by_follower[i])
            v = SimVehicle(i, link=link, system_id=sid, origin=vehicles.link_of(i).origin_m,
                           accel_limit=vehicles.accel_limit_mps2, dt=self.dt)
            v.port = ports[i]
            self.vehicles.append(v)
        self._ep = wire.MavlinkEndpoint(system=wire.vehicle_system_id(0), component=wire.AUTOPILOT_COMPONENT)
        self._declared = []
        self.overruns = 0
        self.all_offboard_at: float | None = None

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
                v.service(wall)
            pos, vel = world.positions, world.velocities
            u = np.array([v.control(wall, pos[v.i], vel[v.i]) for v in self.vehicles])
            for v in self.vehicles:
                v.telemetry(wall, pos[v.i], vel[v.i])
            self._publish(k, t)
            if self.all_offboard_at is None and all(v.offboard and v.armed for v in self.vehicles):
                self.all_offboard_at = t
            on_sample(k, t, pos, world.leader_positions_true(), u)
            if k < steps:
                world.step_plant(u)
            if stop():
                break
        return time.monotonic() - t0
