"""The vehicle-link configuration of real-time flight (docs/flight.md): one link per follower.

A follower talks to its vehicle over ``zenoh`` (the lockstep sim server, as ``corral run`` does)
or over ``mavlink`` with a pymavlink connection string (``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device with ``baud``). The section also fixes
what the real-time loop needs and the lockstep scenario does not: the acceleration limit, the
staleness limits that make a follower hold, each vehicle's system id and local origin, the
ArduCopter take-off altitude, the detection source and the optional signing key file.

Validated strictly (pydantic), every error names its field (``vehicles.follower[2].url`` ...).
Follower indices in the file are 1-based like the rest of a scenario.

Where it lives: the scenario's optional ``[vehicles]`` table (``Scenario.vehicles``), or a separate
file holding one ``[vehicles]`` table (``--vehicles FILE``, or ``scenarios/vehicles/<scenario
name>.toml``) for site-specific links without a copy of the scenario (see :func:`load_vehicles`).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = ["stream_windows", "STREAM_BREAK_S", "VehicleLink", "Vehicles", "VehiclesError", "parse_vehicles", "load_vehicles", "parse_link",
           "vehicles_file_for", "DETECTION_SOURCES", "Fault", "FAULT_KINDS", "load_faults"]

_VEHICLES_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "vehicles"


def _read_toml(p: Path, what: str) -> dict:
    """The TOML file ``p`` as data; VehiclesError naming ``what`` if it is missing or not TOML."""
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise VehiclesError(f"{what}: no file {p}") from None
    except tomllib.TOMLDecodeError as err:
        raise VehiclesError(f"{what} {p}: not valid TOML: {err}") from None

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]

DETECTION_SOURCES = ("sim", "vehicles")
"""``vehicles.detections`` (and ``corral agent --detections``): see Vehicles.detections."""
_HOSTPORT = re.compile(r"^(udpin|udpout|tcp|tcpin):([A-Za-z0-9_.\-\[\]:]+):([0-9]{1,5})$")
_SERIAL = re.compile(r"^(/dev/[A-Za-z0-9_./\-]+|COM[0-9]+)$")


class VehiclesError(ValueError):
    """A vehicle configuration was refused; the message names the field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def check_url(url: str, baud: int | None) -> str:
    """A pymavlink connection string we accept; ValueError says what is wrong with it."""
    m = _HOSTPORT.match(url)
    if m:
        port = int(m.group(3))
        if not 0 < port < 65536:
            raise ValueError(f"port {port} is not in 1..65535")
        if baud is not None:
            raise ValueError("baud is for serial devices only")
        return url
    if _SERIAL.match(url):
        if baud is None:
            raise ValueError(f"serial device {url} needs a baud rate")
        return url
    raise ValueError(f"{url!r} is not udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
                     "or a serial device (/dev/..., COMn) with baud")


class VehicleLink(_Section):
    """Follower i's link to its vehicle."""

    link: Literal["zenoh", "mavlink"] = "zenoh"
    """``zenoh``: the lockstep sim server; ``mavlink``: a real-time MAVLink vehicle at ``url``."""
    url: str | None = None
    """pymavlink connection string (mavlink links only)."""
    baud: Annotated[int, Field(gt=0)] | None = None
    """Serial links only [bit/s]."""
    system_id: Annotated[int, Field(ge=1, le=255)] | None = None
    """The vehicle's MAVLink system id (default: the follower's 1-based id)."""
    origin_m: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    """Where the vehicle's LOCAL_NED origin is in the shared world frame (ENU) [m]. The local frame's
    axes are north/east/down (as PX4 and ArduPilot keep them), so world = origin + ned_to_world(local)."""
    signing_key_file: str | None = None
    """MAVLink 2 signing: a file holding the 32-byte key (64 hex digits, or 32 raw bytes); never the key itself."""

    @field_validator("origin_m", mode="before")
    @classmethod
    def _toml_array(cls, v):
        return tuple(v) if isinstance(v, list) else v  # TOML has arrays only; strict mode wants a tuple

    @model_validator(mode="after")
    def _check(self) -> "VehicleLink":
        if self.link == "mavlink":
            if self.url is None:
                raise ValueError("url: a mavlink link needs a connection string")
            try:
                check_url(self.url, self.baud)
            except ValueError as err:
                raise ValueError(f"url: {err}") from None
        elif self.url is not None or self.baud is not None:
            raise ValueError("url: only mavlink links have a connection string")
        return self


class Vehicles(_Section):
    """The ``[vehicles]`` table."""

    accel_limit_mps2: PosFloat = 8.0
    """|u| is clamped to this [m/s^2] before it is sent (a multirotor's usable horizontal accel)."""
    state_stale_s: PosFloat = 0.25
    """Own LOCAL_POSITION_NED older than this -> hold (zero acceleration) [s]."""
    estimate_stale_s: PosFloat = 0.5
    """A G^f neighbour's estimate older than this -> hold [s]."""
    sensors_stale_s: PosFloat = 0.5
    """Detections / leader observations older than this -> hold [s]."""
    heartbeat_timeout_s: PosFloat = 3.0
    """No vehicle HEARTBEAT for this long: the link is lost (reported; engagement starts over) [s]."""
    takeoff_altitude_m: PosFloat = 2.0
    """ArduCopter: MAV_CMD_NAV_TAKEOFF to this altitude before any acceleration setpoint counts [m]."""
    brake_time_constant_s: PosFloat = 0.25
    """Degraded: the brake u = -v / tau, clamped to accel_limit_mps2, damps the velocity to zero; it stops
    a vehicle at v within about v tau (0.25 m from 1 m/s), well inside d_r of flight.toml [s]."""
    degraded_max_s: PosFloat = 3.0
    """A bounded input fault (stale or rejected inputs) that lasts longer than this hands the vehicle back [s]."""
    recover_s: PosFloat = 0.2
    """Inputs clean for this long after a fault: recovered (the controller commands again) [s]."""
    hand_back_timeout_s: PosFloat = 3.0
    """Hand-back: the stream stops once the heartbeat shows the autopilot's hold mode, or after this long
    without it (the autopilot's own offboard-loss failsafe then owns the vehicle) [s]."""
    stopped_speed_mps: PosFloat = 0.2
    """Hand-back without --engage (no mode may be commanded): brake until slower than this, then stop [m/s]."""
    engage_timeout_s: PosFloat = 20.0
    """Not engaged this long after the first engagement request (OFFBOARD refused ...): hand back [s]."""
    reengage: bool = False
    """The operator allows re-engagement after a hand-back, once its fault has cleared (alarms excepted)."""
    gate_accel_mps2: PosFloat = 3.0
    """Own-state jump gates: the acceleration the commands do not explain (disturbances, the autopilot's
    tracking); outside our command the vehicle may add accel_limit_mps2 to it [m/s^2]."""
    position_tolerance_m: PosFloat = 0.5
    """Own-state position gate at zero age (navigation noise, latency) [m]."""
    velocity_tolerance_mps: PosFloat = 1.0
    """Own-state velocity gate at zero age (noise, a command change in flight over the latency) [m/s]."""
    estimate_speed_mps: PosFloat = 10.0
    """A neighbour's estimate p_j^d moving faster than this, or a drift D_j faster, is refused (flight.toml
    measures up to ~4.5 m/s at start-up) [m/s]."""
    estimate_spread_m: PosFloat = 30.0
    """A neighbour's estimate farther than this from this follower's own is refused [m]."""
    detections: Literal[DETECTION_SOURCES] = "sim"
    """Where detections and leader observations come from: ``sim``, the sim server's sensor model on
    each follower's sensors key; ``vehicles``, the positions every vehicle (leaders included) reports
    on its state key, filtered by d_r by each follower itself."""
    follower: list[VehicleLink] = []
    """One entry per follower, in id order; empty: every follower uses ``zenoh``."""

    def link_of(self, i: int) -> VehicleLink:
        """Follower i's (0-based) link, the default one when the table lists none."""
        return self.follower[i] if self.follower else VehicleLink()

    def system_id(self, i: int) -> int:
        """Vehicle system id of follower i (0-based)."""
        sid = self.link_of(i).system_id
        return i + 1 if sid is None else sid

    def check_team(self, followers: int) -> "Vehicles":
        """Refuse a table whose follower list does not match the scenario's team."""
        if self.follower and len(self.follower) != followers:
            raise VehiclesError(f"vehicles.follower: has {len(self.follower)} entries, team.followers is {followers}")
        ids = [self.system_id(i) for i in range(followers)]
        if len(set(ids)) != len(ids):
            raise VehiclesError(f"vehicles.follower: system ids repeat ({ids})")
        return self


FAULT_KINDS = {
    # kind: (fields it needs, fields it may have)
    "position_glitch": (("size_m", "samples"), ("seed",)),
    "position_jump": (("size_m",), ("duration_s", "seed")),
    "nan_field": (("fields", "duration_s"), ()),
    "zero_velocity": (("duration_s",), ()),
    "silence": (("duration_s",), ()),
    "foreign_heartbeat": (("autopilot", "duration_s"), ("component",)),
    "reboot": (("duration_s",), ()),
    "reject_offboard": ((), ("duration_s",)),
    "exit": (("signal",), ()),
}
"""What each fault kind of :class:`Fault` needs and may have (docs/flight.md lists what each does)."""


class Fault(_Section):
    """One fault the MAVLink vehicle simulator injects (``[[faults]]``; docs/flight.md, faults as data)."""

    kind: Literal[tuple(FAULT_KINDS)]
    follower: Annotated[int, Field(ge=1)]
    """Whose vehicle (1-based)."""
    at_s: NonNegFloat
    """When, on the simulator's clock, from ``since`` [s]."""
    since: Literal["start", "engaged"] = "start"
    """``at_s`` counts from when the simulator started serving, or from when every vehicle was first
    armed in OFFBOARD (a fault meant for a team in flight, whatever its start-up took)."""
    size_m: PosFloat | None = None
    """position_glitch / position_jump: the offset added to the reported position, in a seeded random
    direction [m]."""
    samples: Annotated[int, Field(ge=1)] | None = None
    """position_glitch: how many LOCAL_POSITION_NED samples carry it."""
    duration_s: PosFloat | None = None
    """How long the fault lasts [s] (position_jump, reject_offboard: for good without it; reboot: the
    time the vehicle is down)."""
    fields: list[Literal["x", "y", "z", "vx", "vy", "vz"]] | None = None
    """nan_field: the LOCAL_POSITION_NED fields sent as NaN."""
    autopilot: Literal["ardupilot", "generic"] | None = None
    """foreign_heartbeat: what the foreign (unsigned) heartbeat, sent with the vehicle's system id, claims."""
    component: Annotated[int, Field(ge=0, le=255)] | None = None
    """foreign_heartbeat: its component id (default 1, the autopilot's)."""
    signal: Literal["TERM", "INT", "KILL"] | None = None
    """exit: the signal sent to the follower process on the other end of the vehicle's link."""
    seed: Annotated[int, Field(ge=0)] | None = None
    """The direction's seed (default: the run's seed and the fault's index)."""

    @model_validator(mode="after")
    def _fields_of_kind(self) -> "Fault":
        need, may = FAULT_KINDS[self.kind]
        for name in need:
            if getattr(self, name) is None:
                raise ValueError(f"{name}: a {self.kind} fault needs it")
        for name in ("size_m", "samples", "duration_s", "fields", "autopilot", "component", "signal", "seed"):
            if getattr(self, name) is not None and name not in need + may:
                raise ValueError(f"{name}: not a field of a {self.kind} fault")
        return self


def load_faults(scenario, path: str | Path | None = None) -> list[Fault]:
    """The faults to inject: from ``path`` (a TOML file of ``[[faults]]`` only), else the scenario's own."""
    if path is None:
        faults = list(getattr(scenario, "faults", []))
    else:
        p = Path(path)
        data = _read_toml(p, "faults")
        if set(data) - {"faults"} or not isinstance(data.get("faults", []), list):
            raise VehiclesError(f"faults {p}: expected [[faults]] entries only, got {sorted(data)}")
        faults = []
        for k, entry in enumerate(data.get("faults", [])):
            try:
                faults.append(Fault.model_validate(entry))
            except ValidationError as err:
                raise VehiclesError(_format(err, f"faults[{k + 1}]")) from None
    for k, f in enumerate(faults):
        if f.follower > scenario.team.followers:
            raise VehiclesError(f"faults[{k + 1}].follower: {f.follower} is not in 1..{scenario.team.followers}")
    return faults


def parse_link(text: str, *, baud: int | None = None) -> VehicleLink:
    """``--link`` on the command line: ``zenoh`` or ``mavlink:URL`` (URL as in the scenario)."""
    if text == "zenoh":
        return VehicleLink()
    if not text.startswith("mavlink:"):
        raise VehiclesError(f"--link: {text!r} is neither 'zenoh' nor 'mavlink:URL'")
    try:
        return VehicleLink(link="mavlink", url=text[len("mavlink:"):], baud=baud)
    except ValidationError as err:
        raise VehiclesError(_format(err, "--link")) from None


def _format(err: ValidationError, root: str) -> str:
    """Pydantic's errors as ``root.field[2].sub: message`` (1-based list indices, as in the file)."""
    lines = []
    for e in err.errors():
        loc = root + "".join(f"[{x + 1}]" if isinstance(x, int) else f".{x}" for x in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        head = msg.split(": ", 1)[0]
        if ": " in msg and head.isidentifier():
            lines.append(f"{loc}.{msg}")  # a model check naming its own field
        else:
            lines.append(f"{loc}: {msg}")
    return "; ".join(lines)


def parse_vehicles(data: dict) -> Vehicles:
    """Validate the ``[vehicles]`` table given as plain data (as read from TOML)."""
    if not isinstance(data, dict):
        raise VehiclesError("vehicles: expected a table")
    try:
        return Vehicles.model_validate(data)
    except ValidationError as err:
        raise VehiclesError(_format(err, "vehicles")) from None


def vehicles_file_for(scenario_name: str) -> Path:
    """The section file of a bundled scenario: scenarios/vehicles/<name>.toml."""
    return _VEHICLES_DIR / f"{scenario_name}.toml"


def load_vehicles(scenario, path: str | Path | None = None) -> Vehicles:
    """The scenario's vehicle table, checked against its team.

    From ``path`` if given; else the scenario's own ``vehicles`` field when the schema has one and it
    is set; else scenarios/vehicles/<scenario.name>.toml when it exists; else the defaults (every
    follower on ``zenoh``).
    """
    if path is None:
        own = getattr(scenario, "vehicles", None)
        if own is not None:
            return own.check_team(scenario.team.followers)
        p = vehicles_file_for(scenario.name)
        if not p.exists():
            return Vehicles().check_team(scenario.team.followers)
    else:
        p = Path(path)
    data = _read_toml(p, "vehicles")
    if set(data) != {"vehicles"}:
        raise VehiclesError(f"vehicles {p}: expected one [vehicles] table, got {sorted(data) or 'nothing'}")
    return parse_vehicles(data["vehicles"]).check_team(scenario.team.followers)


STREAM_BREAK_S = 1.0
"""A gap this long ends a setpoint stream (PX4 fails safe after it); shorter ones are pauses [s]."""


def stream_windows(times, ends=()) -> int | None:
    """The fewest setpoints in any 1 s window of a stream, after each stream's first second.

    A stream ends at a gap of ``STREAM_BREAK_S`` (the vehicle's failsafe owns it then) and where the
    vehicle was commanded out of OFFBOARD (``ends``: a hand-back); shorter gaps are pauses, and count.
    None if no stream lasted 2 s.
    """
    ts = np.asarray(times, dtype=np.float64)
    if ts.size < 2:
        return None
    cut = np.diff(ts) >= STREAM_BREAK_S
    for t in ends:
        k = int(np.searchsorted(ts, t))
        if 0 < k < ts.size:
            cut[k - 1] = True
    cuts = np.flatnonzero(cut) + 1
    worst = None
    for seg in np.split(ts, cuts):
        starts = seg[(seg >= seg[0] + 1.0) & (seg + 1.0 <= seg[-1])]
        if starts.size:
            n = int((np.searchsorted(seg, starts + 1.0, side="left") - np.searchsorted(seg, starts)).min())
            worst = n if worst is None else min(worst, n)
    return worst
