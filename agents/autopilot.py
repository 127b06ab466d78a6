"""Engaging an autopilot: pure state machines for PX4 (OFFBOARD) and ArduCopter (GUIDED).

No I/O: the flight loop (agents/flight.py) feeds them what it hears (HEARTBEAT, COMMAND_ACK, the
altitude, every setpoint it streamed) with the time, and sends the COMMAND_LONGs that
:meth:`Engagement.poll` returns. Which machine: the vehicle's HEARTBEAT ``autopilot`` field
(:func:`recognise`).

Engagement is opt-in. Without it the machine only watches (``engage=False``): the follower
streams and reports, and a pilot may hand the vehicle over from a ground station.

PX4 (v1.12+ accepts accel-only setpoints in OFFBOARD):
  1. stream setpoints at > 2 Hz for > 1 s (PX4 refuses OFFBOARD otherwise);
  2. arm: MAV_CMD_COMPONENT_ARM_DISARM p1 = 1, confirmed by HEARTBEAT base_mode's armed flag;
  3. MAV_CMD_DO_SET_MODE p1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2 = 6 (OFFBOARD), confirmed by
     HEARTBEAT: (custom_mode >> 16) & 0xFF == 6. Then engaged.
ArduCopter (4.1+ accepts accel-only setpoints in GUIDED):
  1. MAV_CMD_DO_SET_MODE p2 = 4 (GUIDED), confirmed by HEARTBEAT custom_mode == 4;
  2. arm, confirmed by the armed flag;
  3. MAV_CMD_NAV_TAKEOFF p7 = the take-off altitude, done when the vehicle is within 10 % of it
     (acceleration setpoints do nothing on the ground, and would cut the take-off short in the
     air): no setpoint is streamed before that. Then engaged.
Each request is repeated every ``retry_s`` until the HEARTBEAT confirms it (a refused COMMAND_ACK
is reported and retried). Once engaged, a HEARTBEAT that shows another mode, or disarmed, means
someone (a pilot, a failsafe) took the vehicle: the machine reports it and stops requesting
(``disengaged``); it never takes a vehicle back by itself.

Handing back (agents/safety.py decides when): :meth:`Engagement.stop` ends every request, and
:meth:`Engagement.hold_command` is the autopilot's own hold mode, confirmed by :meth:`Engagement.in_hold`
from the HEARTBEAT: PX4 AUTO.LOITER (main mode 4, sub mode 3), ArduCopter BRAKE (17; LOITER, 5, counts too).
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Command", "Engagement", "Px4Engagement", "ArduCopterEngagement", "recognise", "make_engagement",
           "MAV_AUTOPILOT_PX4", "MAV_AUTOPILOT_ARDUPILOTMEGA"]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
PX4_OFFBOARD = 6
PX4_AUTO = 4
PX4_AUTO_LOITER = 3
COPTER_GUIDED = 4
COPTER_LOITER = 5
COPTER_BRAKE = 17


def recognise(autopilot: int) -> str | None:
    """``"px4"``, ``"ardupilot"`` or None from HEARTBEAT.autopilot."""
    return {MAV_AUTOPILOT_PX4: "px4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(autopilot)


@dataclass(frozen=True, slots=True)
class Command:
    """One COMMAND_LONG to send to the autopilot."""

    command: int
    params: tuple
    label: str


@dataclass
class Engagement:
    """Common part: heartbeat bookkeeping, retries, the event log."""

    engage: bool
    retry_s: float = 1.0
    heartbeat_timeout_s: float = 3.0
    state: str = "wait_heartbeat"
    events: list = field(default_factory=list)
    armed: bool = False
    custom_mode: int = 0
    last_heartbeat: float | None = None
    _next_try: float = 0.0
    _started_at: float | None = None

    kind = "unknown"
    _holding_states = ("engaged",)
    """States in which the vehicle must stay armed in the engaged mode."""

    # -- inputs ---------------------------------------------------------------------
    def _log(self, t: float, text: str) -> None:
        self.events.append((t, text))

    def on_heartbeat(self, t: float, *, base_mode: int, custom_mode: int) -> None:
        self.last_heartbeat = t
        self.armed = bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.custom_mode = int(custom_mode)
        if self.state == "wait_heartbeat":
            self._to(t, "streaming" if not self.engage else self._first_state())
        elif self.state == "stopped":
            pass
        elif self.state == "link_lost":
            if not self.engage:
                self._to(t, "streaming")
            elif self.engaged_mode():
                self._to(t, "engaged")
            else:
                self._to(t, "disengaged" if self._started_at is not None else self._first_state())
        elif self.state in self._holding_states and not self.engaged_mode():
            self._to(t, "disengaged", "the vehicle left the engaged mode or disarmed (pilot or failsafe): "
                                      "not taking it back")
        self._advance(t)

    def _advance(self, t: float) -> None:
        """Move on at once when the HEARTBEAT confirms the step asked for (no wait for the retry)."""

    def on_ack(self, t: float, command: int, result: int) -> None:
        if result not in (MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS):
            self._log(t, f"command {command} refused (MAV_RESULT {result}); retrying in {self.retry_s:g} s")

    def on_setpoint(self, t: float) -> None:
        """A setpoint was just streamed (the PX4 rule counts them)."""

    def on_altitude(self, t: float, altitude_m: float) -> None:
        """Height above the vehicle's local origin [m] (the ArduCopter take-off watches it)."""

    def stop(self, t: float, why: str) -> None:
        """No more requests, whatever the vehicle does (the follower hands it back)."""
        self._to(t, "stopped", why)

    # -- outputs --------------------------------------------------------------------
    @property
    def engaged(self) -> bool:
        return self.state == "engaged"

    @property
    def requesting_since(self) -> float | None:
        """When the first engagement request went out (None: none yet)."""
        return self._started_at

    @property
    def wants_setpoints(self) -> bool:
        """Whether setpoints may be streamed now (ArduCopter: not during its take-off)."""
        return True

    def poll(self, t: float) -> list[Command]:
        """The commands to send now (often none)."""
        if self.last_heartbeat is not None and t - self.last_heartbeat > self.heartbeat_timeout_s \
                and self.state not in ("link_lost", "wait_heartbeat", "stopped"):
            self._to(t, "link_lost", f"no HEARTBEAT for {self.heartbeat_timeout_s:g} s")
        if not self.engage or self.state in ("streaming", "engaged", "disengaged", "link_lost", "wait_heartbeat",
                                             "stopped"):
            return []
        if t < self._next_try:
            return []
        cmd = self._request(t)
        if cmd is not None:
            self._next_try = t + self.retry_s
            return [cmd]
        return []

    # -- per autopilot ----------------------------------------------------------------
    def _first_state(self) -> str:
        raise NotImplementedError

    def _request(self, t: float) -> Command | None:
        raise NotImplementedError

    def engaged_mode(self) -> bool:
        raise NotImplementedError

    def hold_command(self) -> Command:
        raise NotImplementedError

    def in_hold(self) -> bool:
        raise NotImplementedError

    def _to(self, t: float, state: str, why: str = "") -> None:
        if state != self.state:
            self._log(t, f"{self.kind}: {self.state} -> {state}" + (f" ({why})" if why else ""))
            self.state = state
            self._next_try = t


class Px4Engagement(Engagement):
    """PX4: stream > 2 Hz for > 1 s, arm, OFFBOARD, confirmed from the HEARTBEAT."""

    kind = "px4"
    min_rate_hz: float = 2.0
    min_stream_s: float = 1.0
    _stream_since: float | None = None  # set per instance by on_setpoint
    _last_sp: float | None = None

    def _first_state(self) -> str:
        return "wait_stream"

    def engaged_mode(self) -> bool:
        return self.armed and ((self.custom_mode >> 16) & 0xFF) == PX4_OFFBOARD

    def hold_command(self) -> Command:
        return Command(MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_AUTO, PX4_AUTO_LOITER),
                       "set AUTO.LOITER (hand back)")

    def in_hold(self) -> bool:
        return ((self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF) == (PX4_AUTO, PX4_AUTO_LOITER)

    def on_setpoint(self, t: float) -> None:
        if self._last_sp is None or t - self._last_sp >= 1.0 / self.min_rate_hz:
            self._stream_since = t  # a gap: the stream starts over
        self._last_sp = t

    def stream_ok(self, t: float) -> bool:
        """Setpoints at > 2 Hz (no gap of 0.5 s) for more than 1 s, up to now."""
        if self._stream_since is None or self._last_sp is None:
            return False
        return t - self._last_sp < 1.0 / self.min_rate_hz and self._last_sp - self._stream_since > self.min_stream_s

    def _request(self, t: float) -> Command | None:
        if self.state == "wait_stream":
            if self.stream_ok(t):
                self._to(t, "arming" if not self.armed else "offboard")
            else:
                return None
        if self.state == "arming":
            if self.armed:
                self._to(t, "offboard")
            else:
                self._started_at = self._started_at or t
                return Command(MAV_CMD_COMPONENT_ARM_DISARM, (1,), "arm")
        if self.state == "offboard":
            if not self.stream_ok(t):
                self._to(t, "wait_stream", "the setpoint stream stalled before OFFBOARD")
                return None
            if self.engaged_mode():
                self._to(t, "engaged")
                return None
            self._started_at = self._started_at or t
            return Command(MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD), "set OFFBOARD")
        return None

    def _advance(self, t: float) -> None:
        if self.state == "arming" and self.armed:
            self._to(t, "offboard")
        if self.state == "offboard" and self.engaged_mode():
            self._to(t, "engaged")


class ArduCopterEngagement(Engagement):
    """ArduCopter: GUIDED, arm, take off to the altitude, then stream."""

    kind = "ardupilot"
    _holding_states = ("engaged", "takeoff")

    def __init__(self, *, engage: bool, takeoff_altitude_m: float, retry_s: float = 1.0,
                 heartbeat_timeout_s: float = 3.0):
        super().__init__(engage=engage, retry_s=retry_s, heartbeat_timeout_s=heartbeat_timeout_s)
        self.takeoff_altitude_m = float(takeoff_altitude_m)
        self.altitude_m: float | None = None

    def _first_state(self) -> str:
        return "guided"

    def engaged_mode(self) -> bool:
        return self.armed and self.custom_mode == COPTER_GUIDED

    def hold_command(self) -> Command:
        return Command(MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_BRAKE), "set BRAKE (hand back)")

    def in_hold(self) -> bool:
        return self.custom_mode in (COPTER_BRAKE, COPTER_LOITER)

    @property
    def wants_setpoints(self) -> bool:
        return not self.engage or self.state == "engaged"

    def on_altitude(self, t: float, altitude_m: float) -> None:
        self.altitude_m = float(altitude_m)
        if self.state == "takeoff" and self._at_altitude():
            self._to(t, "engaged")

    def _at_altitude(self) -> bool:
        return self.altitude_m is not None and self.altitude_m >= 0.9 * self.takeoff_altitude_m

    def _advance(self, t: float) -> None:
        if self.state == "guided" and self.custom_mode == COPTER_GUIDED:
            self._to(t, "arming")
        if self.state == "arming" and self.armed:
            self._to(t, "takeoff")

    def _request(self, t: float) -> Command | None:
        if self.state == "guided":
            if self.custom_mode == COPTER_GUIDED:
                self._to(t, "arming")
            else:
                self._started_at = self._started_at or t
                return Command(MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_GUIDED), "set GUIDED")
        if self.state == "arming":
            if not self.armed:
                return Command(MAV_CMD_COMPONENT_ARM_DISARM, (1,), "arm")
            self._to(t, "takeoff")
        if self.state == "takeoff":
            if self._at_altitude():
                self._to(t, "engaged")
                return None
            if self.altitude_m is not None and self.altitude_m > 0.2:
                return None  # climbing: the take-off was taken
            return Command(MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, self.takeoff_altitude_m), "take off")
        return None


def make_engagement(autopilot: int, *, engage: bool, takeoff_altitude_m: float, retry_s: float = 1.0,
                    heartbeat_timeout_s: float = 3.0) -> Engagement | None:
    """The machine for HEARTBEAT.autopilot ``autopilot``; None for an autopilot we cannot engage."""
    kind = recognise(autopilot)
    if kind == "px4":
        return Px4Engagement(engage=engage, retry_s=retry_s, heartbeat_timeout_s=heartbeat_timeout_s)
    if kind == "ardupilot":
        return ArduCopterEngagement(engage=engage, takeoff_altitude_m=takeoff_altitude_m, retry_s=retry_s,
                                    heartbeat_timeout_s=heartbeat_timeout_s)
    return None
