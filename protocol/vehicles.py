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

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = ["VehicleLink", "Vehicles", "VehiclesError", "parse_vehicles", "load_vehicles", "parse_link",
           "vehicles_file_for", "URL_SCHEMES", "DETECTION_SOURCES"]

_VEHICLES_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "vehicles"

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]

URL_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")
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
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise VehiclesError(f"vehicles: no file {p}") from None
    except tomllib.TOMLDecodeError as err:
        raise VehiclesError(f"vehicles {p}: not valid TOML: {err}") from None
    if set(data) != {"vehicles"}:
        raise VehiclesError(f"vehicles {p}: expected one [vehicles] table, got {sorted(data) or 'nothing'}")
    return parse_vehicles(data["vehicles"]).check_team(scenario.team.followers)
