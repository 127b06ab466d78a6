"""The safety policy of a real-time follower: one state machine, and the plausibility gates of its inputs.

Pure logic over numbers and times (no I/O, no clock): agents/flight.py feeds it what it heard and
what it sent, and does what it decides. docs/flight.md has the table of states; in short:

* ``starting``: the vehicle is not ours yet (engagement, neighbours not heard): brake setpoints, which
  PX4 needs as a stream before OFFBOARD and ignores outside it;
* ``engaged``: the controller's u (clamped to the acceleration limit) on fresh, plausible inputs;
* ``degraded``: a bounded input fault (own state stale or refused, detections stale, no heartbeat, a
  neighbour lost whose loss would cut G^f): brake, u = -v / tau within the acceleration limit, never
  zero acceleration at speed;
* ``recovered``: the inputs were clean for ``recover_s`` after a fault: the controller commands again;
* ``hand_back``: degraded for longer than ``degraded_max_s``, an alarm (the autopilot changed, the
  vehicle rebooted, engagement refused), or a clean exit: brake and command the autopilot's own hold
  mode until its heartbeat confirms it (or ``hand_back_timeout_s``);
* ``handed_back``: the stream is stopped, the autopilot owns the vehicle; re-engagement only if the
  operator allowed it (``reengage``) and the fault has cleared (never after an alarm or an exit).

The gates: :class:`OwnStateGate` (the vehicle's LOCAL_POSITION_NED: finite per field, velocity from
position differences when its fields are NaN or all zero, jump gates grown from the acceleration
limit over the sample's age) and :class:`EstimateGate` (a neighbour's p_j^d: finite, its degree,
bounded, its step plausible for its age). :func:`graph_after_loss` says whether G^f survives losing
followers.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

__all__ = ["SafetyPolicy", "Decision", "OwnStateGate", "EstimateGate", "graph_after_loss", "brake"]

STARTING, ENGAGED, DEGRADED, RECOVERED, HAND_BACK, HANDED_BACK = (
    "starting", "engaged", "degraded", "recovered", "hand_back", "handed_back")


def brake(velocity, tau_s: float, limit: float, toward=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """u = (w - v) / tau, scaled down to |u| <= limit: damps v to w (from speed v in about v / limit + 3 tau).

    ``toward`` w: zero (a stop), or eq. (8)'s repulsive velocity v_col from the detections, so a vehicle
    braking next to another (a neighbour whose follower died leaves its vehicle on its last setpoint for
    the autopilot's offboard-loss timeout) still steps away from it."""
    x, y, z = ((float(w) - float(c)) / tau_s for c, w in zip(velocity, toward))
    n = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(n):
        return 0.0, 0.0, 0.0  # no usable velocity: nothing better than zero
    s = limit / n if n > limit else 1.0
    return x * s, y * s, z * s


def graph_after_loss(neighbors: list[list[int]], leader_sets: list[list[int]], lost) -> str | None:
    """None if G^f without the followers ``lost`` (0-based) is connected and every remaining follower
    reaches one that observes a leader; else why not (what eq. 2's consensus needs of the graph)."""
    lost = set(lost)
    keep = [i for i in range(len(neighbors)) if i not in lost]
    if not keep:
        return "no follower left"
    seen, todo = {keep[0]}, [keep[0]]
    while todo:
        for j in neighbors[todo.pop()]:
            if j not in lost and j not in seen:
                seen.add(j)
                todo.append(j)
    gone = ", ".join(f"f{j + 1}" for j in sorted(lost))
    if len(seen) != len(keep):
        cut = ", ".join(f"f{j + 1}" for j in keep if j not in seen)
        return f"G^f without {gone} is not connected ({cut} cut off)"
    if not any(leader_sets[i] for i in keep):
        return f"no follower left without {gone} observes a leader"
    return None


class OwnStateGate:
    """Plausibility of the vehicle's own state samples (position, velocity in the world frame).

    Between accepted samples the gate dead-reckons the state with the accelerations commanded, and
    the region a genuine sample can lie in grows from (``position_tolerance``, ``velocity_tolerance``)
    at zero age with the acceleration nothing commanded explains: ``gate_accel`` while the vehicle
    applies our commands, ``accel_limit + gate_accel`` while its autopilot flies it. A sample outside
    is refused (``position_jump``, ``velocity_jump``) and the dead-reckoned state goes on; a non-finite
    position is refused; non-finite or all-zero velocity fields (a position-only estimator) are
    replaced by the position difference over the vehicle's own sample times. Every refusal and
    replacement is counted.
    """

    def __init__(self, *, accel_limit: float, gate_accel: float, position_tolerance: float,
                 velocity_tolerance: float):
        self.accel_limit = accel_limit
        self.gate_accel = gate_accel
        self.tol_p = position_tolerance
        self.tol_v = velocity_tolerance
        self.p: np.ndarray | None = None
        """Dead-reckoned position since the last accepted sample (3,) [m; world]."""
        self.v: np.ndarray | None = None
        """Dead-reckoned velocity (3,) [m/s; world]."""
        self.r_p = self.r_v = 0.0
        self._last: tuple[np.ndarray, float] | None = None  # last accepted (position, vehicle time [s])
        self.rejected: Counter = Counter()
        self.replaced: Counter = Counter()
        self.rebooted = False
        """The vehicle's clock went back by more than a second: it restarted (its frame may have moved)."""

    def advance(self, dt: float, u, applied: bool) -> None:
        """One period of dead reckoning: ``u`` was commanded, and the vehicle applies it if ``applied``."""
        if self.p is None:
            return
        a = np.asarray(u, dtype=np.float64) if applied else np.zeros(3)
        self.p = self.p + self.v * dt + 0.5 * a * dt * dt
        self.v = self.v + a * dt
        extra = self.gate_accel if applied else self.accel_limit + self.gate_accel
        self.r_p += self.r_v * dt + 0.5 * extra * dt * dt
        self.r_v += extra * dt

    def offer(self, position, velocity, vehicle_time_s: float | None):
        """The sample as accepted, (position, velocity) with replaced fields, or None if refused."""
        p = np.asarray(position, dtype=np.float64)
        v = np.array(velocity, dtype=np.float64)
        if not np.isfinite(p).all():
            self.rejected["position_nonfinite"] += 1
            return None
        last = self._last
        if last is not None and vehicle_time_s is not None:
            if vehicle_time_s < last[1] - 1.0:
                self.rebooted = True
                self.rejected["vehicle_clock_went_back"] += 1
                self._last = last = None
                self.p = None  # re-anchored on this sample: a restarted estimator may have a new origin
            elif vehicle_time_s <= last[1]:
                self.rejected["out_of_order"] += 1
                return None
        diff = None
        if last is not None and vehicle_time_s is not None:
            diff = (p - last[0]) / (vehicle_time_s - last[1])
        finite = np.isfinite(v)
        if finite.all() and not v.any() and diff is not None:
            v = diff
            self.replaced["velocity_zero_fields"] += 1
        elif not finite.all():
            fill = diff if diff is not None else (self.v if self.v is not None else np.zeros(3))
            v = np.where(finite, v, fill)
            self.replaced["velocity_nonfinite"] += 1
            finite = None  # a replaced velocity is the position's: no separate velocity gate
        if self.p is not None:
            if float(np.linalg.norm(p - self.p)) > self.r_p:
                self.rejected["position_jump"] += 1
                return None
            if finite is not None and float(np.linalg.norm(v - self.v)) > self.r_v:
                self.rejected["velocity_jump"] += 1
                return None
        self.p, self.v = p, v
        self.r_p, self.r_v = self.tol_p, self.tol_v
        self._last = (p, vehicle_time_s if vehicle_time_s is not None else math.nan)
        return p, v


class EstimateGate:
    """Plausibility of one G^f neighbour's estimates: finite, its degree, bounded, steps plausible.

    Refused (and counted by reason): a non-finite estimate or drift; a degree other than G^f's; a
    drift D_j faster than ``speed`` over one period; an estimate farther than ``spread`` from this
    follower's own; a step from the last accepted estimate larger than ``speed`` times the time
    between their arrivals plus ``tolerance``.
    """

    def __init__(self, *, degree: int, speed: float, spread: float, tolerance: float, period_s: float):
        self.degree = degree
        self.speed = speed
        self.spread = spread
        self.tolerance = tolerance
        self.period_s = period_s
        self._last: tuple[np.ndarray, float] | None = None

    def refusal(self, t: float, estimate, drift, degree: int, own_estimate=None) -> str | None:
        """None if the message is plausible (and it becomes the reference), else the reason."""
        e = np.asarray(estimate, dtype=np.float64)
        d = np.asarray(drift, dtype=np.float64)
        if not (np.isfinite(e).all() and np.isfinite(d).all()):
            return "estimate_nonfinite"
        if degree != self.degree:
            return "estimate_wrong_degree"
        if float(np.linalg.norm(d)) > self.speed * self.period_s:
            return "estimate_drift_implausible"
        if own_estimate is not None and float(np.linalg.norm(e - own_estimate)) > self.spread:
            return "estimate_out_of_bounds"
        if self._last is not None:
            step = float(np.linalg.norm(e - self._last[0]))
            if step > self.speed * max(t - self._last[1], 0.0) + self.tolerance:
                return "estimate_jump"
        self._last = (e, t)
        return None


@dataclass(frozen=True, slots=True)
class Decision:
    """What the follower does this period."""

    state: str
    command: str
    """``control`` (the controller's u), ``brake`` or ``none`` (no setpoint: the stream is stopped)."""
    request_hold: bool
    """Send the autopilot's hold-mode command now."""
    reengage: bool
    """Start engagement over (the operator allowed it and the fault has cleared)."""
    done: bool
    """Handed back: nothing is left to hand back, an exit may proceed."""


class SafetyPolicy:
    """The per-follower state machine of docs/flight.md, over ``limits`` (the ``[vehicles]`` table).

    ``may_command``: the follower may command modes (``--engage``); without it a hand-back only brakes
    until the vehicle is slower than ``stopped_speed_mps`` and then stops the stream.
    """

    def __init__(self, limits, *, may_command: bool, retry_s: float = 1.0):
        self.limits = limits
        self.may_command = may_command
        self.retry_s = retry_s
        self.state = STARTING
        self.since = 0.0
        self.events: list[tuple[float, str]] = []
        """Transitions not yet reported (the caller drains them)."""
        self.history: list[str] = []
        self.episodes: list[dict] = []
        """Every fault episode: start, end [s], what, and how it ended (recovered / handed back)."""
        self.cause = ""
        self._alarm = False
        self._clean_since: float | None = None
        self._next_hold = 0.0
        self._recovering = False

    def _to(self, t: float, state: str, why: str) -> None:
        self.events.append((t, f"safety: {self.state} -> {state} ({why})"))
        self.history.append(f"{t:.3f} {self.state} -> {state} ({why})")
        if state in (DEGRADED, HAND_BACK) and self.state not in (DEGRADED, HAND_BACK):
            self.episodes.append({"start_s": round(t, 3), "what": why, "end_s": None, "outcome": None})
        if self.episodes and self.episodes[-1]["end_s"] is None and state in (RECOVERED, HANDED_BACK):
            ep = self.episodes[-1]
            ep.update(end_s=round(t, 3), outcome="recovered" if state == RECOVERED else "handed back",
                      lasted_s=round(t - ep["start_s"], 3))
        self.state, self.since = state, t
        self._clean_since = None

    def step(self, t: float, *, faults: list[str], alarms: list[str], controlling: bool, identified: bool,
             in_hold: bool, taken_over: str | None, exiting: bool, speed: float) -> Decision:
        """One period: the bounded ``faults`` and ``alarms`` now (reasons), whether the controller
        commands on an engaged vehicle (``controlling``), whether the vehicle is identified, whether its
        heartbeat shows the hold mode, who took it over (None: nobody), an exit asked for, its speed."""
        lim = self.limits
        s = self.state
        reengage = False
        if s == HANDED_BACK:
            clean = not faults and not alarms and not exiting
            self._clean_since = (self._clean_since if self._clean_since is not None else t) if clean else None
            if (lim.reengage and not self._alarm and clean and self._clean_since is not None
                    and t - self._clean_since >= lim.recover_s):
                self._to(t, STARTING, "the fault cleared and the operator allows re-engagement")
                self._recovering = reengage = True
        elif s == HAND_BACK:
            if self.may_command and in_hold:
                self._to(t, HANDED_BACK, "the autopilot's hold mode confirmed by its heartbeat; stream stopped")
            elif not self.may_command and speed <= lim.stopped_speed_mps:
                self._to(t, HANDED_BACK, f"stopped ({speed:.2f} m/s); stream stopped")
            elif taken_over:
                self._to(t, HANDED_BACK, f"{taken_over}; stream stopped")
            elif t - self.since >= lim.hand_back_timeout_s:
                self._to(t, HANDED_BACK, f"hold not confirmed within {lim.hand_back_timeout_s:g} s; stream "
                                         "stopped: the autopilot's offboard-loss failsafe owns the vehicle")
        elif s == STARTING and (exiting or alarms) and not identified:
            self._to(t, HANDED_BACK, "exit before the vehicle was identified" if exiting else alarms[0])
        elif alarms or exiting:
            why = alarms[0] if alarms else "exit"
            self._alarm = self._alarm or bool(alarms) or exiting
            self.cause = why
            self._to(t, HAND_BACK, why)
        elif taken_over and s != STARTING:
            self._to(t, HANDED_BACK, f"{taken_over}: not taking it back")
            self._alarm = True
        elif s == STARTING:
            if controlling and not faults:
                self._to(t, RECOVERED if self._recovering else ENGAGED, "the controller commands")
        elif s in (ENGAGED, RECOVERED):
            if faults:
                self.cause = "; ".join(faults)
                self._to(t, DEGRADED, self.cause)
        elif s == DEGRADED:
            if faults or not controlling:
                self._clean_since = None
                if t - self.since >= lim.degraded_max_s:
                    self._to(t, HAND_BACK, f"degraded for {lim.degraded_max_s:g} s ({self.cause})")
            else:
                if self._clean_since is None:
                    self._clean_since = t
                if t - self._clean_since >= lim.recover_s:
                    self._to(t, RECOVERED, f"inputs clean for {lim.recover_s:g} s after "
                                           f"{t - self.since:.2f} s degraded")
        s = self.state
        request_hold = False
        if s == HAND_BACK and self.may_command and t >= self._next_hold:
            request_hold = True
            self._next_hold = t + self.retry_s
        command = {ENGAGED: "control", RECOVERED: "control", HANDED_BACK: "none"}.get(s, "brake")
        return Decision(state=s, command=command, request_hold=request_hold, reengage=reengage,
                        done=s == HANDED_BACK)

    def report(self, t: float) -> dict:
        return {"state": self.state, "since_s": round(self.since, 3), "cause": self.cause,
                "episodes": self.episodes, "transitions": self.history}
