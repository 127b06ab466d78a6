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
4. sends one SET_POSITION_TARGET_LOCAL_NED, accel only (type_mask 3135, MAV_FRAME_LOCAL_NED),
   clamped to ``vehicles.accel_limit_mps2``, never NaN/inf. It is zero acceleration (hold) whenever
   an input is staler than its limit (own state, the observed leaders, a neighbour), and before
   engagement; every change of hold is reported, and the command resumes by itself when the
   inputs are fresh again;
5. publishes its own estimate, and its vehicle's state (with the ``vehicles`` source), and sends
   HEARTBEAT at 1 Hz as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, component
   MAV_COMP_ID_ONBOARD_COMPUTER, the vehicle's system id).

Start: until its own state and detections have arrived the follower only streams zero setpoints
(PX4 needs the stream). Then it announces its step-0 estimate (a fresh controller's first message)
so its neighbours can start; it starts its own controller once every neighbour has been heard and,
with ``--engage``, once the vehicle is engaged. Without ``--engage`` it never commands a mode or
arms: it streams its commands and reports (a pilot may hand the vehicle over).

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

from protocol.plumbing.resources import peak_rss_mib
from protocol.plumbing.status_relay import publish_status
from protocol.transport import undeclare_all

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
        self.hold_reasons: tuple = ("starting",)
        self.hold_since = 0.0
        self.holds = 0
        self.hold_s = 0.0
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
        from agents.autopilot import make_engagement
        from protocol import wire
        from protocol.mavlink_link import MavlinkLink

        for msg in self.link.poll():
            if msg.get_srcSystem() != self.system_id:
                self.counts["other_system"] += 1
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                hb = MavlinkLink.heartbeat_of(msg)
                if not hb.is_vehicle or hb.component != wire.AUTOPILOT_COMPONENT:
                    continue
                if self.vehicle_seen_at is None:
                    self._vehicle_found(t, hb, make_engagement)
                self.vehicle_seen_at = t
                if self.engagement is not None:
                    self.engagement.on_heartbeat(t, base_mode=hb.base_mode, custom_mode=hb.custom_mode)
                    self._engagement_events()
            elif kind == "LOCAL_POSITION_NED":
                p = self.origin + np.array(wire.ned_to_world((msg.x, msg.y, msg.z)))
                v = np.array(wire.ned_to_world((msg.vx, msg.vy, msg.vz)))
                if not (np.isfinite(p).all() and np.isfinite(v).all()):
                    self.rejected["nonfinite_state"] += 1
                    continue
                self.state = _Latest((p, v), t)
                self._positions_window.append(t)
                if self.engagement is not None:
                    self.engagement.on_altitude(t, -float(msg.z))
                    self._engagement_events()
            elif kind == "COMMAND_ACK":
                if self.engagement is not None:
                    self.engagement.on_ack(t, int(msg.command), int(msg.result))
                if int(msg.result) not in (0, 5):
                    self._event(t, f"vehicle refused command {int(msg.command)} (MAV_RESULT {int(msg.result)})")

    def _vehicle_found(self, t: float, hb, make_engagement) -> None:
        from agents.autopilot import recognise

        self.autopilot = recognise(hb.autopilot)
        self.engagement = make_engagement(hb.autopilot, engage=self.engage,
                                          takeoff_altitude_m=self.vehicles.takeoff_altitude_m,
                                          heartbeat_timeout_s=self.vehicles.heartbeat_timeout_s)
        what = self.autopilot or f"an autopilot of MAV_AUTOPILOT {hb.autopilot} (not PX4 or ArduPilot)"
        self._event(t, f"vehicle {self.system_id} found: {what}, type {hb.type}"
                       + ("" if self.engagement is not None or not self.engage else "; cannot engage it: stream only"))
        if self.engagement is not None:
            self.engagement.on_heartbeat(t, base_mode=hb.base_mode, custom_mode=hb.custom_mode)
        self._request_interval(t)

    def _engagement_events(self) -> None:
        """Report what the engagement machine logged."""
        e = self.engagement
        while e.events:
            t, text = e.events.pop(0)
            self._event(t, text)

    def _request_interval(self, t: float) -> None:
        from pymavlink.dialects.v20 import common as mav2

        from protocol import wire

        self.link.request_message_interval(self.system_id, wire.AUTOPILOT_COMPONENT,
                                           mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.sc.run.control_rate_hz)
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
        """(FollowerObservation or None, hold reasons)."""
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
        from agents.driver import begin, sensed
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
        u = (0.0, 0.0, 0.0)
        if obs is None:
            pass
        elif self.ctrl is None:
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
            u_ctrl = self._control(t, obs, reasons)
            if self.engage and not (eng is not None and eng.engaged):
                reasons.append(f"not engaged ({eng.state if eng is not None else 'no vehicle'})")
            if not reasons:
                u, what = clamp_accel(u_ctrl, vs.accel_limit_mps2)
                if what:
                    self.counts[what] += 1
        self._hold(t, tuple(reasons))
        self.last_u = u
        if eng is None or eng.wants_setpoints:
            if self.vehicle_seen_at is not None or eng is None:
                self.link.send_setpoint(target_system=self.system_id, t=t, accel_world=u)
                self.counts["setpoints"] += 1
                if eng is not None:
                    eng.on_setpoint(t)
        if eng is not None:
            for cmd in eng.poll(t):
                self.link.command_long(self.system_id, wire.AUTOPILOT_COMPONENT, cmd.command, cmd.params)
                self._event(t, f"request: {cmd.label}")
            self._engagement_events()
        if self.detections == "vehicles" and self.state is not None and t - self.state.arrived <= vs.state_stale_s:
            p, v = self.state.value
            self._pub_state.put(wire.encode_state(agent=self.i, leader=False, step=self.k, t=t, position=p, velocity=v))
        if t >= self._next_report:
            self._next_report = t + 1.0
            self.out(self.progress_line(t))

    # -- the controller: one period of agents/driver.py, this follower its link ------------
    def _control(self, t: float, obs, reasons: list):
        """u of the controller's period on ``obs``; a neighbour's estimate too stale to use adds to ``reasons``."""
        from agents.driver import advance, sensed

        self._period = (t, reasons)
        u = advance(self.ctrl, self, *sensed(obs))
        self.k += 1
        return u

    def publish_estimate(self, msg) -> None:
        from protocol import wire

        self._sent = msg
        self._pub_est.put(wire.encode_estimate(msg, 0))

    def gather_estimates(self, step: int, controller) -> None:
        """Each neighbour's latest estimate moved on by its age (:func:`aged_message`). One staler than
        ``vehicles.estimate_stale_s`` (or never heard) holds the command; this follower's own message
        stands in for it, so it contributes no edge flow."""
        t, reasons = self._period
        stale_s = self.vehicles.estimate_stale_s
        estimate, drift, degree = controller.received
        for r, j in enumerate(self.neighbors):
            got = self.nb.get(j)
            age = math.inf if got is None else t - got.arrived
            if age > stale_s:
                reasons.append(f"estimate of f{j + 1} " + ("never heard" if got is None else f"{age:.2f} s old"))
                msg = self._sent
                degree[r] = got.value.degree if got else len(self.sc.neighbors[j])
            else:
                msg = aged_message(got.value, step=step, age_s=age, period_s=self.dt, max_age_s=stale_s)
                degree[r] = msg.degree
            estimate[r] = msg.estimate
            drift[r] = msg.drift

    def publish_setpoint(self, step: int, t: float, u, controller) -> None:
        self.last_status = controller.status()  # the vehicle's setpoint is the tick's (engagement, hold, clamp)
        publish_status(self.session, self.keys, self.sc, self.i, step, self.last_status)

    def _watch_rate(self, t: float) -> None:
        """Ask again for LOCAL_POSITION_NED at the control rate when it does not arrive at that rate."""
        w = self._positions_window
        while w and w[0] < t - 1.0:
            w.pop(0)
        if self.vehicle_seen_at is None or self._interval_requested_at is None:
            return
        if t - self._interval_requested_at > 2.0 and len(w) < 0.8 * self.sc.run.control_rate_hz:
            self._request_interval(t)

    def _hold(self, t: float, reasons: tuple) -> None:
        held = bool(reasons)
        was = bool(self.hold_reasons)
        if held and not was:
            self.holds += 1
            self.hold_since = t
            self._event(t, "hold (zero acceleration): " + "; ".join(reasons))
        elif was and not held:
            self.hold_s += t - self.hold_since
            self._event(t, f"resumed after {t - self.hold_since:.2f} s of hold ({'; '.join(self.hold_reasons)})")
        elif held and {r.split(" ")[0] for r in reasons} != {r.split(" ")[0] for r in self.hold_reasons}:
            self._event(t, "hold: " + "; ".join(reasons))
        self.hold_reasons = reasons

    def progress_line(self, t: float) -> str:
        st = self.last_status
        age = (t - self.state.arrived) if self.state else math.inf
        eng = self.engagement.state if self.engagement else "-"
        extra = ""
        if st is not None:
            extra = (f" e_d/rho_d={st.distance_error / st.distance_funnel:.2f}"
                     f" e_v/rho_v={st.velocity_error / st.velocity_funnel:.2f}")
        return (f"@flight {self.name} t={t:.1f} engagement={eng} hold={'yes' if self.hold_reasons else 'no'} "
                f"state_age={age:.3f} |u|={math.sqrt(sum(c * c for c in self.last_u)):.2f}{extra}")

    def report(self, t: float) -> dict:
        if self.hold_reasons:
            self.hold_s += t - self.hold_since
            self.hold_since = t
        return {
            "follower": self.name, "system_id": self.system_id, "autopilot": self.autopilot,
            "engagement": self.engagement.state if self.engagement else None,
            "controller_steps": self.k, "holds": self.holds, "hold_s": round(self.hold_s, 3),
            "holding_now": list(self.hold_reasons), "overruns": self.overruns,
            "counts": dict(self.counts), "rejected": dict(self.rejected),
            "link_rejected": dict(self.link.rejected), "link_sent": dict(self.link.sent),
            "link_received": dict(self.link.received),
            "controller": self.ctrl.report() if self.ctrl is not None else None,
        }

    def run(self, duration_s: float | None, stop, vehicle_timeout_s: float) -> int:
        """The wall-clock loop; returns 0 when done, 3 when no vehicle answered within the timeout."""
        start = self.clock()
        next_t = start
        dt = self.dt
        while not stop():
            now = self.clock()
            t = now - start
            if duration_s is not None and t >= duration_s:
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
    from protocol.vehicles import DETECTION_SOURCES

    ap = argparse.ArgumentParser(prog="corral agent --link mavlink:URL",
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
    ap.add_argument("--signing-key-file", default=None, metavar="FILE",
                    help="MAVLink 2 signing with the 32-byte key in FILE (mode 600; overrides the table)")
    ap.add_argument("--detections", choices=DETECTION_SOURCES, default=None,
                    help="detections and leader observations: the sim server's sensors, or the vehicles' "
                         "reported states filtered by d_r (default: the table's)")
    ap.add_argument("--server", action="append", default=[], metavar="ENDPOINT", help="Zenoh peer to connect to")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh router (client mode)")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: on SIGTERM)")
    ap.add_argument("--vehicle-timeout", type=float, default=30.0, help="give up if no vehicle heartbeat by then [s]")
    ap.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    from protocol.plumbing.lifetime import die_with_parent

    if args.parent_pid is not None:
        die_with_parent(args.parent_pid)
    from protocol.keys import RunKeys, parse_follower_name
    from protocol.mavlink_link import MavlinkLink, SigningError, read_key_file
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.vehicles import VehiclesError, load_vehicles, parse_link
    from protocol import wire

    try:
        sc = load_scenario(args.scenario)
        vehicles = load_vehicles(sc, args.vehicles)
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
    stopping = {"why": None}

    def _on_signal(signum, _frame):
        stopping["why"] = f"signal {signum}"

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    import zenoh

    from protocol.transport import zenoh_config

    cfg = zenoh_config(listen=["tcp/127.0.0.1:0"], connect=args.connect or args.server, client=bool(args.connect),
                       config_file=args.zenoh_config)
    sid = vehicles.system_id(i)
    try:
        link = MavlinkLink(link_cfg.url, system=sid, component=wire.ONBOARD_COMPONENT, baud=link_cfg.baud, key=key)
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
            code = f.run(args.duration, lambda: stopping["why"] is not None, args.vehicle_timeout)
            t_end = time.monotonic() - t0
        finally:
            summary = f.report(t_end)
            f.close()
        cpu = time.process_time()
        rss = peak_rss_mib()
        summary.update(cpu_s=round(cpu, 3), peak_rss_mib=round(rss, 1), wall_s=round(t_end, 3))
        print(("done: " if code == 0 else "stopped: ") + json.dumps(summary), flush=True)
        return code


if __name__ == "__main__":
    sys.exit(main())
