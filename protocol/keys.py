"""Zenoh key expressions: the only place a key string is built.

One namespace per run, ``corral/<run_id>/...``. Follower names are the paper's
1-based ids (``f1`` .. ``fN``); in memory followers are 0-based.

    corral/<run>/f<i>/estimate   follower i -> its G^f neighbours (ConsensusMessage)
    corral/<run>/f<i>/sensors    sim server -> follower i (LOCAL_POSITION_NED + detections + leaders)
    corral/<run>/f<i>/setpoint   follower i -> sim server (SET_POSITION_TARGET_LOCAL_NED + status)
    corral/<run>/alive/<role>    liveliness token of every process (role: server | f<i>)
"""

from __future__ import annotations

import re

__all__ = ["RunKeys", "follower_name", "parse_follower_name", "SERVER_ROLE", "RUN_ID_PATTERN", "leader_name",
           "vehicle_state_key", "leader_state_key", "all_states_key", "agent_of_state_key", "status_key",
           "all_status_key"]

SERVER_ROLE = "server"
RUN_ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_FOLLOWER = re.compile(r"^f([1-9][0-9]*)$")


def follower_name(i: int) -> str:
    """The wire and log name of 0-based follower ``i``: ``f<i+1>``, as the paper numbers them."""
    if i < 0:
        raise ValueError(f"follower id must be >= 0, got {i}")
    return f"f{i + 1}"


def parse_follower_name(name: str) -> int:
    """0-based id of ``f<k>``; ValueError names anything else."""
    m = _FOLLOWER.match(name)
    if not m:
        raise ValueError(f"not a follower name: {name!r} (expected f1, f2, ...)")
    return int(m.group(1)) - 1


class RunKeys:
    """Every key expression of run ``run_id``."""

    def __init__(self, run_id: str):
        if not RUN_ID_PATTERN.match(run_id):
            raise ValueError(f"run id {run_id!r}: use 1-64 of A-Z a-z 0-9 _ . - (it is one key-expression chunk)")
        self.run_id = run_id
        self.root = f"corral/{run_id}"

    @classmethod
    def every_run(cls) -> "RunKeys":
        """The key expressions of every run at once (root ``corral/*``): for a router that serves many."""
        keys = cls.__new__(cls)
        keys.run_id, keys.root = "*", "corral/*"
        return keys

    def estimate(self, i: int) -> str:
        """Where follower i publishes its consensus estimate (its neighbours subscribe here)."""
        return f"{self.root}/{follower_name(i)}/estimate"

    def sensors(self, i: int) -> str:
        """Where the sim server sends follower i its state, detections and observed leaders."""
        return f"{self.root}/{follower_name(i)}/sensors"

    def setpoint(self, i: int) -> str:
        """Where follower i sends its acceleration setpoint."""
        return f"{self.root}/{follower_name(i)}/setpoint"

    def all_setpoints(self) -> str:
        """What the sim server subscribes to: every follower's setpoint key."""
        return f"{self.root}/*/setpoint"

    def server_wake(self) -> str:
        """A key inside the server's setpoint subscription that no follower uses: the server's own
        watchdog publishes here, session-local only, to wake its blocked receive."""
        return f"{self.root}/{SERVER_ROLE}/setpoint"

    def alive(self, role: str) -> str:
        """Liveliness token of one process: ``server`` or a follower name."""
        if role != SERVER_ROLE:
            parse_follower_name(role)
        return f"{self.root}/alive/{role}"

    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    def role_of_alive(self, key: str) -> str:
        """The role whose liveliness token ``key`` is."""
        prefix = f"{self.root}/alive/"
        if not key.startswith(prefix):
            raise ValueError(f"{key!r} is not a liveliness key of run {self.run_id}")
        return key[len(prefix):]

    def follower_of(self, key: str) -> int:
        """0-based follower id from any ``corral/<run>/f<i>/...`` key."""
        prefix = f"{self.root}/"
        if not key.startswith(prefix):
            raise ValueError(f"{key!r} is not a key of run {self.run_id}")
        return parse_follower_name(key[len(prefix):].split("/", 1)[0])


# ---- real-time flight (agents/flight.py, sim_server/mavlink_vehicles.py) -------------------------
#   corral/<run>/f<i>/state      follower i's vehicle as it reports itself (world frame; wire.encode_state)
#   corral/<run>/l<j>/state      leader j, the same (the MAVLink sim server publishes the simulated leaders)
#   corral/<run>/f<i>/status     follower i's internals, decimated, for whoever records (wire.encode_status)
_LEADER = re.compile(r"^l([1-9][0-9]*)$")


def leader_name(j: int) -> str:
    """The wire name of 0-based leader ``j``: ``l<j+1>``."""
    if j < 0:
        raise ValueError(f"leader id must be >= 0, got {j}")
    return f"l{j + 1}"


def vehicle_state_key(keys: RunKeys, i: int) -> str:
    """Where follower i publishes its own vehicle's position and velocity (the ``vehicles`` detection source)."""
    return f"{keys.root}/{follower_name(i)}/state"


def leader_state_key(keys: RunKeys, j: int) -> str:
    """Where leader j's position and velocity are published."""
    return f"{keys.root}/{leader_name(j)}/state"


def status_key(keys: RunKeys, i: int) -> str:
    """Where flight follower i publishes its decimated status (p^d, the funnels, ...) for the recorder."""
    return f"{keys.root}/{follower_name(i)}/status"


def all_status_key(keys: RunKeys) -> str:
    """Every flight follower's status key (what the recorder subscribes to)."""
    return f"{keys.root}/*/status"


def all_states_key(keys: RunKeys) -> str:
    """Every follower's and leader's state key."""
    return f"{keys.root}/*/state"


def agent_of_state_key(keys: RunKeys, key: str) -> tuple[str, int]:
    """(``"f"`` or ``"l"``, 0-based id) of a state key; ValueError for anything else."""
    prefix = f"{keys.root}/"
    if not key.startswith(prefix) or not key.endswith("/state"):
        raise ValueError(f"{key!r} is not a state key of run {keys.run_id}")
    name = key[len(prefix):-len("/state")]
    m = _LEADER.match(name)
    if m:
        return "l", int(m.group(1)) - 1
    return "f", parse_follower_name(name)
