"""The real-time follower: the same controller step, fed from a MAVLink vehicle and Zenoh, on the wall clock.

    corral agent --scenario flight --follower f1 --run-id RUN --server tcp/127.0.0.1:7447 \\
        --link mavlink:udpout:127.0.0.1:14601 [--engage] [--signing-key-file KEY] [--detections sim|vehicles]

Every control period (1 / run.control_rate_hz of wall clock, absolute deadlines) the follower:

1. reads its vehicle: HEARTBEAT (recognises PX4 or ArduPilot, feeds the engagement machine of
   agents/autopilot.py), LOCAL_POSITION_NED (its state: world = origin + ned_to_world(local),
   asked for at the control rate with MAV_CMD_SET_MESSAGE_INTERVAL), COMMAND_ACK;
2. reads Zenoh: its G^f neighbours' latest estimates (wire.encode_estimate on RunKeys.estimate(j)),
   and its detections and leader observations from one of two sources (``--detections``):
   ``sim``, the sim server's sensor model (wire.encode_sensors on RunKeys.sensors(i)), or
   ``vehicles``, the states every vehicle reports (followers publish their own, leaders theirs; wire
   .encode_state on keys.vehicle_state_key / leader_state_key), filtered by d_r here;
3. runs one period of the controller (agents/driver.py, this follower as its link) on those
   inputs, each used with its age: the own state and the leaders are moved on by their velocity
   over their age, a neighbour's estimate by its drift D_j over its age (D_j is its node increment
   over one period), all capped at the staleness limit. A neighbour never heard from, or staler than
   ``vehicles.estimate_stale_s``, contributes no edge flow that period;
4. sends one SET_POSITION_TARGET_LOCAL_NED, accel only (type_mask 3135, MAV_FRAME_LOCAL_NED), never
   NaN/inf, as the safety policy of agents/safety.py decides: the controller's u clamped to
   ``vehicles.accel_limit_mps2`` (engaged, recovered), a brake (starting, degraded, handing back), or
   nothing (handed back: the autopilot owns the vehicle). Every state change is reported;
5. publishes its own estimate, and its vehicle's state (with the ``vehicles`` source), and sends
   HEARTBEAT at 1 Hz as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, component
   MAV_COMP_ID_ONBOARD_COMPUTER, the vehicle's system id).

Inputs are checked before they are used: heartbeats, states and acks count only from the vehicle's
own system and component id (an autopilot-type change from that id is an alarm: hand back); acks
only for our own pending commands; the own state through :class:`agents.safety.OwnStateGate`, each
neighbour's estimate through an :class:`agents.safety.EstimateGate`; a neighbour staler than
``estimate_stale_s`` is dropped from G^f if the rest stays connected (its edge funnels re-initialised),
else it is a fault. Every refusal is counted and reported.

Start: nothing is sent before the vehicle's heartbeat identified it. Until its own state and
detections have arrived the follower streams brake setpoints (PX4 needs the stream; near hover they
are about zero). Then it announces its step-0 estimate (a fresh controller's first message)
so its neighbours can start; it starts its own controller once every neighbour has been heard and,
with ``--engage``, once the vehicle is engaged. Without ``--engage`` it never commands a mode or
arms: it streams its commands and reports (a pilot may hand the vehicle over).

Exit (SIGTERM, SIGINT, the end of ``--duration``) is a hand-back: brake, command the hold mode,
stop streaming once it is confirmed (a second signal exits at once).

Exit codes: 0 done (``--duration`` elapsed or SIGTERM/SIGINT), 2 refused input, 3 no vehicle.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from agents import safety
from protocol.plumbing.resources import peak_rss_mib
from protocol.plumbing.status_relay import publish_status
from protocol.transport import undeclare_all
from protocol.vehicles import stream_windows

__all__ = ["main", "routes_here", "without_zenoh_link", "FlightFollower", "aged_message", "clamp_accel"]


def routes_here(argv: list[str]) -> bool:
    """True when ``corral agent`` arguments ask for a vehicle link other than zenoh (``--link V``)."""
    for k, a in enumerate(argv):
        if a == "--link" and k + 1 < len(argv):
            return argv[k + 1] != "zenoh"
        if a.startswith("--link="):
            return a.split("=", 1)[1] != "zenoh"
    return False


def without_zenoh_link(argv: list[str]) -> list[str]:
    """``corral agent`` arguments without ``--link zenoh`` (the lockstep follower's own default)."""
    out, skip = [], False
    for k, a in enumerate(argv):
        if skip:
            skip = False
            continue
        if a == "--link" and k + 1 < len(argv) and argv[k + 1] == "zenoh":
            skip = True
            continue
        if a == "--link=zenoh":
            continue
        out.append(a)
    return out


def clamp_accel(u, limit: float) -> tuple[tuple[float, float, float], str | None]:
    """(u clamped to |u| <= limit, what was done: None, "clamped" or "nonfinite" -> zero)."""
    x, y, z = (float(c) for c in u)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return (0.0, 0.0, 0.0), "nonfinite"
    n = math.sqrt(x * x + y * y + z * z)
    if n > limit:
        s = limit / n
        return (x * s, y * s, z * s), "clamped"
    return (x, y, z), None


def aged_message(msg, *, step: int, age_s: float, period_s: float, max_age_s: float):
    """Neighbour j's message as seen ``age_s`` after it arrived: its estimate moved on by its node drift.

    D_j is p_j^d's own increment over one exchange period, so the estimate now is about
    p_j^d + D_j * age / period (capped at ``max_age_s``). Relabelled to this follower's ``step``
    (the step code pairs messages of one step; here they are the latest of each neighbour).
    """
    from protocol.messages import ConsensusMessage

    a = min(max(age_s, 0.0), max_age_s)
    return ConsensusMessage(follower=msg.follower, step=step, estimate=msg.estimate + msg.drift * (a / period_s),
                            drift=msg.drift, degree=msg.degree)


_ACK_WINDOW_S = 5.0  # a COMMAND_ACK counts only for a command of ours sent this recently


@dataclass
class _Latest:
    value: object
    arrived: float


class FlightFollower:
    """Follower ``follower`` (0-based) of ``scenario`` on a MAVLink ``link`` and a Zenoh ``session``."""

    def __init__(self, scenario, vehicles, *, follower: int, link, session, keys, engage: bool,
                 detections: str, clock=time.monotonic, out=None):
        from agents.controllers import make_controller
        from protocol import wire

        sc = scenario
        self.sc = sc
        self.vehicles = vehicles
        self.i = follower
        self.name = f"f{follower + 1}"
        self.link = link
        self.session = session
        self.keys = keys
        self.engage = engage
        self.detections = detections
        self.clock = clock
        self.out = out or (lambda text: print(text, flush=True))
        self.dt = sc.dt
        self.system_id = vehicles.system_id(follower)
        self.origin = np.asarray(vehicles.link_of(follower).origin_m, dtype=np.float64)
        self.neighbors = list(sc.neighbors[follower])
        self.leader_set = list(sc.leader_sets[follower])
        self.d_r = sc.sensing.detection_radius_m
        self.measured_leader_velocity = sc.sensing.leader_velocity == "measured"
        self._make = lambda: make_controller(scenario=sc, follower=follower)
        self.ctrl = None
        self._period: tuple = (0.0, [])  # this period's time and hold reasons, for gather_estimates
        self._sent = None  # the last estimate published
        self.k = 0
        self.t_ctrl0 = 0.0
        self.ep = wire.MavlinkEndpoint(system=self.system_id, component=wire.ONBOARD_COMPONENT)
        self.engagement = None
        self.autopilot: str | None = None
        self.vehicle_seen_at: float | None = None
        self.state: _Latest | None = None  # (position world, velocity world)
        self.sensors: _Latest | None = None  # FollowerObservation from the sim server
        self.nb: dict[int, _Latest] = {}
        self.agents: dict[tuple[str, int], _Latest] = {}  # (kind, id) -> (position, velocity)
        self.faults_now: list[str] = ["starting"]
        self.alarms: list[str] = []
        """Latched: what made this follower hand back for good (an autopilot change, a reboot)."""
        self.identity: tuple[int, int] | None = None  # (autopilot, type) of the vehicle's first heartbeat
        self.safety = safety.SafetyPolicy(vehicles, may_command=engage)
        self.gate = safety.OwnStateGate(accel_limit=vehicles.accel_limit_mps2, gate_accel=vehicles.gate_accel_mps2,
                                        position_tolerance=vehicles.position_tolerance_m,
                                        velocity_tolerance=vehicles.velocity_tolerance_mps)
        self.estimate_gates = {j: safety.EstimateGate(degree=len(sc.neighbors[j]), speed=vehicles.estimate_speed_mps,
                                                      spread=vehicles.estimate_spread_m,
                                                      tolerance=vehicles.position_tolerance_m, period_s=sc.dt)
                               for j in self.neighbors}
        self.lost: frozenset = frozenset()  # neighbours the consensus goes on without
        self._cut: str | None = None  # why G^f does not survive losing them
        self._pending: dict[int, float] = {}  # command id -> when we sent it (COMMAND_ACKs must match one)
        self._own_estimate: np.ndarray | None = None
        self.exiting = False
        self.decision: safety.Decision | None = None
        self.counts: Counter = Counter()
        self.rejected: Counter = Counter()
        self.events: list[str] = []
        self._declared: list = []
        self._next_heartbeat = 0.0
        self._interval_requested_at: float | None = None
        self._positions_window: list[float] = []
        self._next_report = 1.0
        self.last_u = (0.0, 0.0, 0.0)
        self.last_status = None
        self.overruns = 0
        from agents.tracking import repulsion, repulsive_velocity

        self._obs = None
        self._repulsion = repulsion(scenario)[0]
        self._repulsive_velocity = repulsive_velocity
        repulsive_velocity(np.zeros(3), np.zeros((0, 3)), self._repulsion)  # compiled now, not during a fault
        self.setpoint_sent_at: list[float] = []
        """When each setpoint went out [s of the run]: its stream's fewest in any 1 s window is reported."""
        self.hold_asked_at: list[float] = []
        """When a hand-back (the autopilot's hold mode) was commanded: a stream ends there."""
        self.max_backlog = 10
        """Periods the loop makes up after a stall before it skips them (counted as overruns)."""

    # -- transport ------------------------------------------------------------------
    def open(self) -> None:
        import zenoh

        from protocol.keys import all_states_key, vehicle_state_key

        s, k = self.session, self.keys
        opts = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True)
        self._pub_est = s.declare_publisher(k.estimate(self.i), **opts)
        self._pub_state = s.declare_publisher(vehicle_state_key(k, self.i), **opts)
        self._declared += [self._pub_est, self._pub_state]
        ring = zenoh.handlers.RingChannel
        self._sub_nb = {j: s.declare_subscriber(k.estimate(j), ring(8)) for j in self.neighbors}
        self._declared += list(self._sub_nb.values())
        self._sub_sensors = self._sub_states = None
        if self.detections == "sim":
            self._sub_sensors = s.declare_subscriber(k.sensors(self.i), ring(4))
            self._declared.append(self._sub_sensors)
        else:
            self._sub_states = s.declare_subscriber(all_states_key(k), ring(256))
            self._declared.append(self._sub_states)
        self._warm_up()

    def _warm_up(self) -> None:
        """Run every step once on made-up inputs, so nothing compiles or loads after the first setpoint.

        (Numba's kernels from their cache, numpy's and pymavlink's first calls: left to the first
        periods, they paused the stream 0.4-1.7 s just after start-up, as issue 16 reported.)"""
        from agents.driver import fill_received, sensed
        from protocol import wire
        from protocol.messages import ConsensusMessage, FollowerObservation

        sc = self.sc
        z = np.zeros(3)
        obs = FollowerObservation(follower=self.i, step=0, t=0.0, position=z, velocity=z, detections=np.zeros((0, 3)),
                                  leader_positions=np.eye(3)[:1].repeat(len(self.leader_set), 0),
                                  leader_velocities=np.zeros((len(self.leader_set), 3)))
        ctrl = self._make()
        step, t0, pos, vel, det, lp, lv = sensed(obs)
        ctrl.sense(step, t0, pos, vel, det)
        msg = ctrl.prepare(step, t0, lp, lv)
        wire.decode_estimate(wire.encode_estimate(msg, 0))
        fill_received(ctrl.received, [ConsensusMessage(follower=j, step=0, estimate=msg.estimate, drift=msg.drift,
                                                       degree=len(sc.neighbors[j])) for j in self.neighbors])
        ctrl.exchange()
        u = ctrl.command()
        ctrl.status_values()
        clamp_accel(u, self.vehicles.accel_limit_mps2)
        wire.encode_setpoint(wire.MavlinkEndpoint(system=self.system_id, component=wire.ONBOARD_COMPONENT),
                             follower=self.system_id - 1, t=0.0, accel=safety.brake(z, 1.0, 1.0))
        gate = safety.OwnStateGate(accel_limit=1.0, gate_accel=1.0, position_tolerance=1.0, velocity_tolerance=1.0)
        gate.offer(z, z, 0.0)
        gate.advance(self.dt, z, True)
        gate.offer(z, (math.nan, 0.0, 0.0), 0.02)

    def close(self) -> None:
        undeclare_all(self._declared)
        self.link.close()

    def _event(self, t: float, text: str) -> None:
        line = f"{t:8.3f} {text}"
        self.events.append(line)
        self.out(f"@event {self.name} {line}")

    # -- inputs ---------------------------------------------------------------------
    def service_link(self, t: float) -> None:
        """Everything the vehicle sent since the last call."""
        from protocol import wire
        from protocol.mavlink_link import MavlinkLink

        for msg in self.link.poll():
            if msg.get_srcSystem() != self.system_id:
                self.counts["other_system"] += 1
                continue
            if msg.get_srcComponent() != wire.AUTOPILOT_COMPONENT:
                self.counts["other_component"] += 1
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                hb = MavlinkLink.heartbeat_of(msg)
                if self.identity is None:
                    if not hb.is_vehicle:
                        self.counts["not_a_vehicle"] += 1
                        continue
                    self.identity = (hb.autopilot, hb.type)
                    self._vehicle_found(t, hb)
                elif (hb.autopilot, hb.type) != self.identity:
                    self._alarm(t, f"the vehicle's heartbeat changed to autopilot {hb.autopilot}, type {hb.type} "
                                   f"(was {self.identity[0]}, {self.identity[1]})")
                    continue
                self.vehicle_seen_at = t
                if self.engagement is not None:
                    self.engagement.on_heartbeat(t, base_mode=hb.base_mode, custom_mode=hb.custom_mode)
                    self._engagement_events()
            elif kind == "LOCAL_POSITION_NED":
                self._positions_window.append(t)
                got = self.gate.offer(self.origin + np.array(wire.ned_to_world((msg.x, msg.y, msg.z))),
                                      wire.ned_to_world((msg.vx, msg.vy, msg.vz)), msg.time_boot_ms * 1e-3)
                if self.gate.rebooted:
                    self._alarm(t, "the vehicle rebooted (its clock went back)")
                if got is None:
                    continue
                self.state = _Latest(got, t)
                if self.engagement is not None:
                    self.engagement.on_altitude(t, -float(msg.z))
                    self._engagement_events()
            elif kind == "COMMAND_ACK":
                c, r = int(msg.command), int(msg.result)
                ours = msg.target_system in (0, self.system_id) and msg.target_component in (0, wire.ONBOARD_COMPONENT)
                if not ours or t - self._pending.get(c, -math.inf) > _ACK_WINDOW_S:
                    self.counts["foreign_ack"] += 1
                    continue
                if self.engagement is not None:
                    self.engagement.on_ack(t, c, r)
                if r not in (0, 5):
                    self._event(t, f"vehicle refused command {c} (MAV_RESULT {r})")

    def _alarm(self, t: float, text: str) -> None:
        if text not in self.alarms:
            self.alarms.append(text)
            self._event(t, f"alarm: {text}")

    def _vehicle_found(self, t: float, hb) -> None:
        from agents.autopilot import recognise

        self.autopilot = recognise(hb.autopilot)
        self._new_engagement(t)
        what = self.autopilot or f"an autopilot of MAV_AUTOPILOT {hb.autopilot} (not PX4 or ArduPilot)"
        self._event(t, f"vehicle {self.system_id} found: {what}, type {hb.type}"
                       + ("" if self.engagement is not None or not self.engage else "; cannot engage it: stream only"))
        self._request_interval(t)

    def _new_engagement(self, t: float) -> None:
        """A fresh engagement machine for the identified vehicle (at start, and on an allowed re-engagement)."""
        from agents.autopilot import make_engagement

        self.engagement = make_engagement(self.identity[0], engage=self.engage,
                                          takeoff_altitude_m=self.vehicles.takeoff_altitude_m,
                                          heartbeat_timeout_s=self.vehicles.heartbeat_timeout_s)

    def _engagement_events(self) -> None:
        """Report what the engagement machine logged."""
        while self.engagement.events:
            self._event(*self.engagement.events.pop(0))

    def _request_interval(self, t: float) -> None:
        from pymavlink.dialects.v20 import common as mav2

        from protocol import wire

        self.link.request_message_interval(self.system_id, wire.AUTOPILOT_COMPONENT,
                                           mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.sc.run.control_rate_hz)
        self._pending[mav2.MAV_CMD_SET_MESSAGE_INTERVAL] = t
        self._interval_requested_at = t
        self.counts["interval_requests"] += 1

    def service_zenoh(self, t: float) -> None:
        from protocol import wire
        from protocol.keys import agent_of_state_key

        for j, sub in self._sub_nb.items():
            while (smp := sub.try_recv()) is not None:
                buf = smp.payload.to_bytes()
                if wire.peek_kind(buf) != wire.Kind.ESTIMATE:
                    continue
                try:
                    msg, _ = wire.decode_estimate(buf)
                except wire.WireError as err:
                    self.rejected[err.reason] += 1
                    continue
                if msg.follower != j:
                    self.rejected["wrong_follower"] += 1
                    continue
                refusal = self.estimate_gates[j].refusal(t, msg.estimate, msg.drift, msg.degree, self._own_estimate)
                if refusal is not None:
                    self.rejected[refusal] += 1
                    continue
                self.nb[j] = _Latest(msg, t)
        if self._sub_sensors is not None:
            while (smp := self._sub_sensors.try_recv()) is not None:
                try:
                    obs = wire.decode_sensors(smp.payload.to_bytes(), self.ep)
                except wire.WireError as err:
                    self.rejected[err.reason] += 1
                    continue
                if obs.follower != self.i:
                    self.rejected["wrong_follower"] += 1
                    continue
                self.sensors = _Latest(obs, t)
        if self._sub_states is not None:
            while (smp := self._sub_states.try_recv()) is not None:
                try:
                    who = agent_of_state_key(self.keys, str(smp.key_expr))
                    leader, agent, _step, _t, p, v = wire.decode_state(smp.payload.to_bytes())
                except (wire.WireError, ValueError) as err:
                    self.rejected[getattr(err, "reason", "bad_key")] += 1
                    continue
                if who != ("l" if leader else "f", agent):
                    self.rejected["wrong_agent"] += 1
                    continue
                if who != ("f", self.i):
                    self.agents[who] = _Latest((p, v), t)

    # -- one period -------------------------------------------------------------------
    def _observation(self, t: float):
        """(FollowerObservation or None, the bounded faults now: stale inputs)."""
        from protocol.messages import FollowerObservation

        vs = self.vehicles
        reasons = []
        if self.state is None:
            return None, ["no vehicle state yet"]
        age = t - self.state.arrived
        if age > vs.state_stale_s:
            reasons.append(f"own state {age:.2f} s old")
        p, v = self.state.value
        p = p + v * min(age, vs.state_stale_s)
        if self.detections == "sim":
            if self.sensors is None:
                return None, reasons + ["no detections yet"]
            s_age = t - self.sensors.arrived
            if s_age > vs.sensors_stale_s:
                reasons.append(f"detections {s_age:.2f} s old")
            o = self.sensors.value
            lp = o.leader_positions
            if o.leader_velocities.shape == lp.shape:
                lp = lp + o.leader_velocities * min(s_age, vs.sensors_stale_s)
            det, lv = o.detections, o.leader_velocities
        else:
            rows_l, rows_lv = [], []
            for j in self.leader_set:
                got = self.agents.get(("l", j))
                if got is None:
                    return None, reasons + [f"no state of leader l{j + 1} yet"]
                a = t - got.arrived
                if a > vs.sensors_stale_s:
                    reasons.append(f"leader l{j + 1} {a:.2f} s old")
                lpj, lvj = got.value
                rows_l.append(lpj + lvj * min(a, vs.sensors_stale_s))
                rows_lv.append(lvj)
            lp = np.array(rows_l)
            lv = np.array(rows_lv) if self.measured_leader_velocity else np.zeros((0, 3))
            det_rows = []
            for (_kind, _id), got in self.agents.items():
                a = t - got.arrived
                if a > 5.0:
                    continue  # gone: not a detection any more
                q, w = got.value
                q = q + w * min(a, vs.sensors_stale_s)
                if float(np.linalg.norm(q - p)) <= self.d_r:
                    det_rows.append(q)
            det = np.array(det_rows).reshape(-1, 3)
        obs = FollowerObservation(follower=self.i, step=self.k, t=t - self.t_ctrl0, position=p, velocity=v,
                                  detections=np.asarray(det, dtype=np.float64).reshape(-1, 3),
                                  leader_positions=np.asarray(lp, dtype=np.float64).reshape(-1, 3),
                                  leader_velocities=np.asarray(lv, dtype=np.float64).reshape(-1, 3))
        return obs, reasons

    def tick(self, t: float) -> None:
        """One control period at time ``t`` [s since start]."""
        from agents.driver import advance, begin, sensed
        from protocol import wire

        vs = self.vehicles
        self.service_link(t)
        self.service_zenoh(t)
        if t >= self._next_heartbeat:
            self.link.send_heartbeat()
            self._next_heartbeat = t + 1.0
        self._watch_rate(t)
        eng = self.engagement
        obs, reasons = self._observation(t)
        # the brake's clearance needs this period's own position and detections: a stale one would push blind
        fresh = obs is not None and not any(r.startswith(("own state", "detections")) for r in reasons)
        self._obs = obs if fresh else None
        u_ctrl = None
        if obs is not None and self.ctrl is None:
            begin(self._make(), self, *sensed(obs))  # a fresh controller announces p_i^d(0) so the neighbours can start
            heard = all(j in self.nb for j in self.neighbors)
            if not heard:
                reasons.append("neighbours " + ", ".join(f"f{j + 1}" for j in self.neighbors if j not in self.nb)
                               + " not heard yet")
            if self.engage and not (eng is not None and eng.engaged):
                reasons.append(f"not engaged ({eng.state if eng is not None else 'no vehicle'})")
            if not reasons:
                self.ctrl = self._make()
                self.t_ctrl0 = t
                self.k = 0
                self._event(t, "controller started")
                obs, reasons = self._observation(t)
        if obs is not None and self.ctrl is not None:
            self._period = (t, reasons)  # gather_estimates adds a neighbour too stale to use to the reasons
            u_ctrl = advance(self.ctrl, self, *sensed(obs))
            self.k += 1
        self._command(t, u_ctrl, reasons)
        if self.detections == "vehicles" and self.state is not None and t - self.state.arrived <= vs.state_stale_s:
            p, v = self.state.value
            self._pub_state.put(wire.encode_state(agent=self.i, leader=False, step=self.k, t=t, position=p, velocity=v))
        if t >= self._next_report:
            self._next_report = t + 1.0
            self.out(self.progress_line(t))

    def _clearance(self) -> tuple[float, float, float]:
        """Eq. (8)'s v_col from this period's detections (zero without any, or with a stale own state or
        stale detections): what a brake steers toward."""
        o = self._obs
        if o is None or not o.detections.size or not np.isfinite(o.detections).all():
            return 0.0, 0.0, 0.0
        return self._repulsive_velocity(o.position, o.detections, self._repulsion)[0]

    # -- the link of agents/driver.py: this follower's controller runs one period over it -------
    def publish_estimate(self, msg) -> None:
        from protocol import wire

        self._sent = msg
        self._own_estimate = msg.estimate
        self._pub_est.put(wire.encode_estimate(msg, 0))

    def gather_estimates(self, step: int, controller) -> None:
        """Each neighbour's latest estimate moved on by its age (:func:`aged_message`); one staler than
        ``vehicles.estimate_stale_s`` (or never heard) is lost: this follower's own message stands in for
        it, so it contributes no edge flow.

        Losing neighbours the rest of G^f does without (connected, every follower reaching a leader
        observer) re-initialises this follower's edge funnels and the consensus goes on; otherwise the
        loss is a fault: brake, and hand back if it lasts.
        """
        t, faults = self._period
        vs = self.vehicles
        estimate, drift, degree = controller.received
        stale = []
        for r, j in enumerate(self.neighbors):
            got = self.nb.get(j)
            age = math.inf if got is None else t - got.arrived
            if age > vs.estimate_stale_s:
                stale.append(j)
                msg = self._sent
                degree[r] = len(self.sc.neighbors[j])
            else:
                msg = aged_message(got.value, step=step, age_s=age, period_s=self.dt, max_age_s=vs.estimate_stale_s)
                degree[r] = msg.degree
            estimate[r] = msg.estimate
            drift[r] = msg.drift
        lost = frozenset(stale)
        if lost != self.lost:
            self._cut = safety.graph_after_loss(self.sc.neighbors, self.sc.leader_sets, lost) if lost else None
            est = getattr(controller, "estimator", None)
            if est is not None and self._cut is None:
                est.reset(est.estimate)  # every edge funnel sized again from its error now (Table 1's rule)
            names = ", ".join(f"f{j + 1}" for j in sorted(lost)) or "none"
            self._event(t, f"neighbours lost: {names}; " + (self._cut or "consensus on the remaining graph, "
                                                                         "edge funnels re-initialised"))
            self.lost = lost
        if self._cut is not None:
            faults.append(f"neighbours lost: {self._cut}")

    def publish_setpoint(self, step: int, t: float, u, controller) -> None:
        self.last_status = controller.status()  # the vehicle's setpoint is the tick's (engagement, hold, clamp)
        publish_status(self.session, self.keys, self.sc, self.i, step, self.last_status)

    def _command(self, t: float, u_ctrl, faults: list[str]) -> None:
        """The safety policy's period: what is sent to the vehicle (or not), and the hand-back commands."""

        vs, eng = self.vehicles, self.engagement
        u = None
        if u_ctrl is not None:
            u, what = clamp_accel(u_ctrl, vs.accel_limit_mps2)
            if what:
                self.counts[what] += 1
            if what == "nonfinite":
                u = None
                faults.append("the controller's command is not finite")
        if eng is not None and eng.state == "link_lost":
            faults.append(f"no vehicle heartbeat for {vs.heartbeat_timeout_s:g} s")
        alarms = list(self.alarms)
        if (self.engage and eng is not None and not eng.engaged and eng.requesting_since is not None
                and t - eng.requesting_since > vs.engage_timeout_s and self.safety.state == safety.STARTING):
            alarms.append(f"not engaged within {vs.engage_timeout_s:g} s of the first request ({eng.state})")
        taken = None
        if eng is not None and eng.state == "disengaged":
            taken = "the vehicle left the engaged mode or disarmed (a pilot or a failsafe)"
        v = self.gate.v if self.gate.v is not None else np.zeros(3)
        before = self.safety.state
        d = self.safety.step(t, faults=faults, alarms=alarms,
                             controlling=u is not None and (not self.engage or (eng is not None and eng.engaged)),
                             identified=self.identity is not None, in_hold=eng is not None and eng.in_hold(),
                             taken_over=taken, exiting=self.exiting, speed=float(np.linalg.norm(v)))
        self.decision = d
        self.faults_now = faults
        while self.safety.events:
            self._event(*self.safety.events.pop(0))
        if d.state != before and d.state == safety.HAND_BACK and eng is not None:
            eng.stop(t, "handing back")
        if d.reengage and self.identity is not None:
            self._new_engagement(t)
            eng = self.engagement
        if d.request_hold and eng is not None:
            self._send_command(t, eng.hold_command())
            self.hold_asked_at.append(t)
        if d.command == "control" and u is not None:
            sent = u
        elif d.command != "none":
            sent = safety.brake(v, vs.brake_time_constant_s, vs.accel_limit_mps2, toward=self._clearance())
        else:
            sent = None
        self.last_u = sent or (0.0, 0.0, 0.0)
        applied = False
        if sent is not None and self.identity is not None and (eng is None or eng.wants_setpoints):
            self.link.send_setpoint(target_system=self.system_id, t=t, accel_world=sent)
            self.counts["setpoints"] += 1
            self.setpoint_sent_at.append(t)
            if eng is not None:
                eng.on_setpoint(t)
                applied = eng.engaged_mode()
        self.gate.advance(self.dt, sent if applied else (0.0, 0.0, 0.0), applied)
        if eng is not None:
            for cmd in eng.poll(t):
                self._send_command(t, cmd)
            self._engagement_events()

    def _send_command(self, t: float, cmd) -> None:
        from protocol import wire

        self.link.command_long(self.system_id, wire.AUTOPILOT_COMPONENT, cmd.command, cmd.params)
        self._pending[cmd.command] = t
        self._event(t, f"request: {cmd.label}")

    def _watch_rate(self, t: float) -> None:
        """Ask again for LOCAL_POSITION_NED at the control rate when it does not arrive at that rate."""
        w = self._positions_window
        while w and w[0] < t - 1.0:
            w.pop(0)
        if self.vehicle_seen_at is None or self._interval_requested_at is None:
            return
        if t - self._interval_requested_at > 2.0 and len(w) < 0.8 * self.sc.run.control_rate_hz:
            self._request_interval(t)

    def progress_line(self, t: float) -> str:
        st = self.last_status
        age = (t - self.state.arrived) if self.state else math.inf
        eng = self.engagement.state if self.engagement else "-"
        extra = ""
        if st is not None:
            extra = (f" e_d/rho_d={st.distance_error / st.distance_funnel:.2f}"
                     f" e_v/rho_v={st.velocity_error / st.velocity_funnel:.2f}")
        return (f"@flight {self.name} t={t:.1f} engagement={eng} safety={self.safety.state} "
                f"state_age={age:.3f} |u|={math.sqrt(sum(c * c for c in self.last_u)):.2f}{extra}")

    def report(self, t: float) -> dict:
        return {
            "follower": self.name, "system_id": self.system_id, "autopilot": self.autopilot,
            "engagement": self.engagement.state if self.engagement else None,
            "safety": self.safety.report(t), "alarms": self.alarms, "faults_now": self.faults_now,
            "lost_neighbours": [f"f{j + 1}" for j in sorted(self.lost)],
            "controller_steps": self.k, "overruns": self.overruns,
            "setpoint_rate_min_1s_hz": stream_windows(self.setpoint_sent_at, self.hold_asked_at),
            "counts": dict(self.counts), "rejected": dict(self.rejected),
            "state_rejected": dict(self.gate.rejected), "state_replaced": dict(self.gate.replaced),
            "link_rejected": dict(self.link.rejected), "link_sent": dict(self.link.sent),
            "link_received": dict(self.link.received),
            "controller": self.ctrl.report() if self.ctrl is not None else None,
        }

    def run(self, duration_s: float | None, stop, vehicle_timeout_s: float) -> int:
        """The wall-clock loop; returns 0 when done, 3 when no vehicle answered within the timeout.

        ``stop()`` > 0 asks for an exit, which is a hand-back (the loop goes on until the policy has
        handed the vehicle back, or ``hand_back_timeout_s`` and a period more); ``stop()`` > 1 exits at once.
        """
        start = self.clock()
        next_t = start
        dt = self.dt
        exit_by = math.inf
        while True:
            now = self.clock()
            t = now - start
            level = stop()
            if not self.exiting and (level or (duration_s is not None and t >= duration_s)):
                self.exiting = True
                exit_by = t + self.vehicles.hand_back_timeout_s + 1.0
                self._event(t, "exit asked: handing back" if level else "duration elapsed: handing back")
            if level > 1 or t >= exit_by or (self.exiting and self.decision is not None and self.decision.done):
                break
            if self.vehicle_seen_at is None and t > vehicle_timeout_s:
                self._event(t, f"no vehicle HEARTBEAT from system {self.system_id} within {vehicle_timeout_s:g} s")
                return 3
            if now < next_t:
                self.link.wait(min(next_t - now, 0.005))
                self.service_link(self.clock() - start)
                continue
            self.tick(t)
            next_t += dt
            # a late period is made up at once (the vehicle keeps its setpoint rate through a short
            # stall of this process); more than max_backlog periods behind, they are skipped and counted
            late = self.clock() - next_t
            if late > self.max_backlog * dt:
                skipped = int(late // dt)
                self.overruns += skipped
                next_t += skipped * dt
        return 0


def _parser() -> argparse.ArgumentParser:
    from protocol.plumbing import flags
    from protocol.vehicles import DETECTION_SOURCES

    ap = flags.Parser(prog="corral agent --link mavlink:URL",
                                 description="One follower in real time on a MAVLink vehicle (docs/flight.md).")
    ap.add_argument("--scenario", default="flight", help="a TOML path or a bundled name")
    ap.add_argument("--vehicles", default=None, metavar="FILE",
                    help="the [vehicles] table (default: the scenario's, or scenarios/vehicles/<name>.toml)")
    ap.add_argument("--follower", required=True, help="f1 .. fN")
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--link", required=True,
                    help="mavlink:URL (udpin:H:P, udpout:H:P, tcp:H:P, tcpin:H:P, /dev/... with --baud), "
                         "or 'scenario': this follower's link in the vehicles table")
    ap.add_argument("--baud", type=int, default=None, help="serial links")
    ap.add_argument("--engage", action="store_true",
                    help="arm and take the vehicle (PX4 OFFBOARD / ArduCopter GUIDED + take-off); "
                         "without it the follower only streams and reports")
    ap.add_argument("--reengage", action="store_true",
                    help="the operator allows re-engagement after a hand-back once its fault cleared "
                         "(vehicles.reengage; never after an alarm)")
    ap.add_argument("--signing-key-file", default=None, metavar="FILE",
                    help="MAVLink 2 signing with the 32-byte key in FILE (mode 600; overrides the table)")
    ap.add_argument("--detections", choices=DETECTION_SOURCES, default=None,
                    help="detections and leader observations: the sim server's sensors, or the vehicles' "
                         "reported states filtered by d_r (default: the table's)")
    ap.add_argument("--server", action="append", default=[], metavar="ENDPOINT", help="Zenoh peer to connect to")
    flags.add_zenoh(ap, listen="", gossip=False)
    ap.add_argument("--duration", type=flags.seconds, default=None,
                    help="stop after this many seconds (default: on SIGTERM)")
    ap.add_argument("--vehicle-timeout", type=flags.seconds, default=30.0,
                    help="give up if no vehicle heartbeat by then [s]")
    flags.add_supervision(ap, report=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_supervised(sys.argv[1:] if argv is None else argv)
    from protocol.keys import RunKeys, parse_follower_name
    from protocol.mavlink_link import MavlinkLink, SigningError, read_key_file
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.vehicles import VehiclesError, load_vehicles, parse_link
    from protocol import wire

    try:
        sc = load_scenario(args.scenario)
        vehicles = load_vehicles(sc, args.vehicles)
        if args.reengage:
            vehicles = vehicles.model_copy(update={"reengage": True})
        i = parse_follower_name(args.follower)
        if i >= sc.team.followers:
            raise ValueError(f"--follower {args.follower}: the scenario has {sc.team.followers} followers")
        link_cfg = vehicles.link_of(i) if args.link == "scenario" else parse_link(args.link, baud=args.baud)
        if link_cfg.link != "mavlink":
            raise ValueError(f"--link: follower {args.follower}'s link is zenoh: run `corral agent` without --link")
        key_file = args.signing_key_file or vehicles.link_of(i).signing_key_file
        key = read_key_file(key_file) if key_file else None
        keys = RunKeys(args.run_id)
    except (ScenarioError, VehiclesError, SigningError, ValueError) as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    detections = args.detections or vehicles.detections
    stopping = {"level": 0}

    def _on_signal(_signum, _frame):
        stopping["level"] += 1  # the first one hands back, a second exits at once

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    import zenoh

    from protocol.transport import zenoh_config

    cfg = zenoh_config(listen=["tcp/127.0.0.1:0"], connect=args.connect or args.server, client=bool(args.connect),
                       config_file=args.zenoh_config)
    sid = vehicles.system_id(i)
    try:
        # udpin: the first sender of the vehicle's heartbeat (signed, when signing is on) is the only peer
        link = MavlinkLink(link_cfg.url, system=sid, component=wire.ONBOARD_COMPONENT, baud=link_cfg.baud, key=key,
                           lock_to=(sid, wire.AUTOPILOT_COMPONENT))
    except (OSError, ValueError) as err:
        print(f"refused: cannot open {link_cfg.url}: {err}", file=sys.stderr)
        return 2
    with zenoh.open(cfg) as session:
        f = FlightFollower(sc, vehicles, follower=i, link=link, session=session, keys=keys, engage=args.engage,
                           detections=detections)
        code = 0
        t_end = 0.0
        try:
            f.open()
            print(f"up: pid {os.getpid()}, {args.follower} on {link_cfg.url} (system {sid}"
                  f"{', signed' if key else ''}), {sc.run.control_rate_hz:g} Hz, detections from {detections}, "
                  f"{'engage' if args.engage else 'stream only'}", flush=True)
            t0 = time.monotonic()
            code = f.run(args.duration, lambda: stopping["level"], args.vehicle_timeout)
            t_end = time.monotonic() - t0
        finally:
            summary = f.report(t_end)
            f.close()
        summary.update(cpu_s=round(time.process_time(), 3), peak_rss_mib=round(peak_rss_mib(), 1),
                       wall_s=round(t_end, 3))
        print(("done: " if code == 0 else "stopped: ") + json.dumps(summary), flush=True)
        return code


if __name__ == "__main__":
    sys.exit(main())
