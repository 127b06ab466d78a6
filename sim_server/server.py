"""The lockstep sim server: the world of sim_server.world, served over Zenoh.

Step k, in the tick order of every engine: send each follower its sensors
(LOCAL_POSITION_NED + detections + observed leaders, and the observed leaders
of step k + 1, so a follower can prepare its next estimate as soon as its
setpoint is out: protocol/README.md) for step k; wait until
every follower's setpoint for step k has arrived; hand the sample to the
caller; integrate step k + 1. Nothing but the messages' contents reaches the
world, so the trajectory depends on the scenario and seed only, never on the
order in which setpoints arrive or on the wall clock.

Faults end the run with :class:`RunStopped` naming the follower: its liveliness
token vanished (the process died), or no setpoint came within ``stall_timeout_s``
(it stalled). Malformed setpoints and statuses are refused and counted by kind and
reason, and the server goes on waiting for the real one. A stop signal (``stop``,
noted by the process's handler) ends the run the same way, within a watchdog period
even while it waits.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
import zenoh

from protocol import wire
from protocol.keys import SERVER_ROLE, RunKeys, follower_name, parse_follower_name
from protocol.limits import WireLimits
from protocol.messages import merge_counters
from protocol.plumbing.resources import StageClock
from protocol.transport import subscriber_channel, undeclare_all
from protocol import wire_team
from sim_server.world import World

__all__ = ["LockstepServer", "RunStopped", "ServerStats", "FLOOD_REFUSALS", "STAGES"]

DUPLICATE_QUERY_S = 1.0
"""How long the server asks the network whether its run id is taken, before declaring its own token [s]."""

FLOOD_REFUSALS = 1000
"""Refused messages within one step's wait past which a stall is a flood's doing: the stall is then
reported against the flooded key, never against the follower that was merely late behind it."""


HAND_OUT_S = 0.05
"""Simulated seconds of samples handed to the caller at once [s]: the recorder's per-sample Python then runs
warm, several samples in a row, rather than cold after every step's wait (~4x cheaper per sample here,
docs/performance.md); a killed server loses at most this much on top of the recorder's own checkpoint."""


STAGES = ("receive", "decode", "world", "sensors", "encode", "send", "record", "other")
"""The server tick's stages, in tick order: the CPU of receiving the setpoints (waiting excluded), reading
and checking them, integrating the plant and building the next step's sensors (leader samples and noise,
detections, float32 rounding: one compiled pass, World.step_and_observe), step 0's sensors (before the loop),
encoding them, putting them, recording the sample (recorder, progress), the rest."""


class RunStopped(RuntimeError):
    """The run cannot go on; the message names the follower (or the flooded key) and the step."""

    def __init__(self, message: str, *, follower: int | None = None, step: int | None = None,
                 flood_key: str | None = None, duplicate_run: bool = False):
        super().__init__(message)
        self.follower = follower
        self.step = step
        self.flood_key = flood_key
        self.duplicate_run = duplicate_run


@dataclass
class ServerStats:
    """What the server counted: rejected setpoints by reason, the same by (sender, kind, reason), and
    per-step wait times."""

    rejected: Counter = field(default_factory=Counter)
    refused: Counter = field(default_factory=Counter)
    """Refused messages by (sender: the follower whose key it came on, kind: setpoint | status, reason)."""
    step_wall_s: list = field(default_factory=list)


class LockstepServer:
    """Serve ``scenario``'s world with ``seed`` to its N followers over ``session``."""

    def __init__(self, scenario, *, seed: int, session: zenoh.Session, keys: RunKeys,
                 stall_timeout_s: float, startup_timeout_s: float, stop=None):
        self.sc = scenario
        self.world = World(scenario, seed)
        self.n = scenario.team.followers
        self.session = session
        self.keys = keys
        self.stall_timeout_s = stall_timeout_s
        self.startup_timeout_s = startup_timeout_s
        self.stats = ServerStats()
        self.limits = WireLimits.from_scenario(scenario)
        self._step_refused: Counter = Counter()  # refusals per key within the current wait
        self._step_reasons: dict[str, set] = {}  # the (kind, reason)s of those refusals, per sender
        self._last_status: list[bytes | None] = [None] * self.n  # each follower's last accepted STATUS
        self._setpoint_keys = {keys.setpoint(i): i for i in range(self.n)}
        self._alive: set[str] = set()
        self._lost: list[str] = []
        self._deadline: float | None = None
        self._closing = threading.Event()
        self.stop = stop
        """A protocol.plumbing.lifetime.StopSignals (its ``received``), or None."""
        self._ep = wire.MavlinkEndpoint(system=wire.vehicle_system_id(0), component=wire.AUTOPILOT_COMPONENT)
        self._answer_spec, self._answer_bounds = wire.answer_spec(), wire.answer_bounds(self.limits)
        self._declared = []
        self.stages = StageClock(STAGES)
        """The tick's CPU per stage (on with CORRAL_STAGE_CPU=1)."""
        self.served = 0
        """Steps whose setpoints were all in and whose sample was handed out."""

    # -- transport -------------------------------------------------------------
    # Setpoints come through one FIFO channel read by the main thread (no Python on Zenoh's
    # threads per message). Liveliness changes are rare and arrive by callback; they, and the
    # watchdog's stall check, wake the main thread with a session-local WAKE in that channel.
    def _on_alive(self, sample) -> None:
        role = self.keys.role_of_alive(str(sample.key_expr))
        if role == SERVER_ROLE:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.add(role)
        else:
            self._alive.discard(role)
            self._lost.append(role)
            self._wake()

    def _wake(self) -> None:
        if self._closing.is_set():
            return
        try:
            self._waker.put(wire.WAKE)
        except zenoh.ZError:
            pass  # closing concurrently: nobody is waiting any more

    def _watch(self) -> None:
        # While the main thread waits it is woken every period: a stop signal's handler (which
        # runs on the main thread only) then gets its turn, and a passed deadline is seen.
        period = min(0.25, self.stall_timeout_s / 4)
        while not self._closing.wait(period):
            if self._deadline is not None:
                self._wake()

    def _check_stop(self, when: str) -> None:
        if self.stop is not None and self.stop.received:
            raise RunStopped(f"{self.stop.first} received {when}: the run was stopped before its end")

    def open(self) -> None:
        s, k = self.session, self.keys
        self._pubs = [s.declare_publisher(k.sensors(i), congestion_control=zenoh.CongestionControl.BLOCK,
                                          priority=zenoh.Priority.REAL_TIME, express=True,
                                          reliability=zenoh.Reliability.RELIABLE) for i in range(self.n)]
        self._sub = s.declare_subscriber(k.all_setpoints(), subscriber_channel())
        self._waker = s.declare_publisher(k.server_wake(), allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._declared += [*self._pubs, self._sub, self._waker]
        self._declared.append(s.liveliness().declare_subscriber(k.all_alive(), self._on_alive, history=True))
        self._refuse_duplicate_run()
        # step 0's sensors once before the clock starts: the world's and the encoder's compiled kernels load from
        # numba's cache here, not inside the lockstep (the world caches the step; unsigned, the encoder keeps no
        # state: the same bytes are sent at step 0)
        wire.encode_sensors_team(self.world.observe_team(ahead=self.sc.steps > 0), self._ep)
        self.world.warm()
        wire_team.read_answer(b"", b"", 0, 0, self._answer_spec, self._answer_bounds, np.empty(3))
        self._watchdog = threading.Thread(target=self._watch, name="server-watchdog", daemon=True)
        self._watchdog.start()

    def close(self) -> None:
        self._closing.set()
        undeclare_all(self._declared)

    def _refuse_duplicate_run(self) -> None:
        """RunStopped if a sim server of this run id already holds its token on this network: two runs
        of one id would hear each other's followers (issue 15: they cross-talked). Asked at open (a
        client that just connected may not know its router's tokens yet) and again once the followers'
        tokens are in, just before this server declares its own."""
        key = self.keys.alive(SERVER_ROLE)
        if any(r.ok is not None for r in self.session.liveliness().get(key, timeout=DUPLICATE_QUERY_S)):
            raise RunStopped(f"run id {self.keys.run_id!r} is already in use on this network (another sim server "
                             f"holds {key}): refused at start; choose another --run-id", duplicate_run=True)

    def wait_for_followers(self) -> None:
        """Block until every follower holds its token and hears its sensors key; RunStopped on timeout."""
        names = {follower_name(i) for i in range(self.n)}
        deadline = time.monotonic() + self.startup_timeout_s
        next_query = time.monotonic() + DUPLICATE_QUERY_S
        while True:
            if time.monotonic() > next_query:  # another server may have become known only now
                self._refuse_duplicate_run()
                next_query = time.monotonic() + DUPLICATE_QUERY_S
            while (smp := self._sub.try_recv()) is not None:
                if smp.payload.to_bytes() != wire.WAKE:
                    key = str(smp.key_expr)
                    sender = key.split("/")[-2] if key.count("/") >= 2 else "unknown"
                    self._refuse(sender, "setpoint", "before_start", key)
            matched = all(p.matching_status.matching for p in self._pubs)
            if names <= self._alive and matched:
                self._refuse_duplicate_run()
                self._declared.append(self.session.liveliness().declare_token(self.keys.alive(SERVER_ROLE)))
                self._lost.clear()
                return
            self._check_stop("while the followers were joining")
            if time.monotonic() > deadline:
                missing = sorted(names - self._alive) or [follower_name(i) for i, p in enumerate(self._pubs)
                                                           if not p.matching_status.matching]
                raise RunStopped(f"followers {', '.join(missing)} did not join within {self.startup_timeout_s:g} s")
            time.sleep(0.01)

    # -- the loop ----------------------------------------------------------------
    def _collect(self, k: int) -> tuple[np.ndarray, list[bytes]]:
        """Step k's setpoints u (N, 3) [m/s^2; world] and STATUS messages, once every follower's valid one is in.

        Each message is checked on its own (a refused one is counted and never touches the others): by
        protocol.wire_team.read_answer's compiled accepting pass, and what it does not accept by
        wire.read_setpoint and wire.check_status, which accept it or name the refusal.
        """
        n = self.n
        u = np.empty((n + 1, 3))  # row n: where a duplicate's numbers go, never read
        statuses: list = [None] * n
        pending = n
        self._deadline = time.monotonic() + self.stall_timeout_s
        recv = self._sub.recv
        self._step_refused.clear()
        self._step_reasons.clear()
        keys = self.keys
        limits = self.limits
        index = self._setpoint_keys
        read_answer, spec, bounds = wire_team.read_answer, self._answer_spec, self._answer_bounds
        wake_key = keys.server_wake()
        WAKE = wire.WAKE
        mark = self.stages.mark
        while pending:
            smp = recv()
            payload = smp.payload.to_bytes()
            key = str(smp.key_expr)
            att = smp.attachment
            status = att.to_bytes() if att is not None else b""
            mark("receive")
            if key == wake_key and payload == WAKE:
                self._check_stop(f"at step {k}")
                if self._lost:
                    role = self._lost[0]
                    raise RunStopped(f"follower {role} died: its liveliness token vanished at step {k}",
                                     follower=_follower_index(role), step=k)
                if time.monotonic() > self._deadline:
                    raise self._stall(k, [follower_name(i) for i in range(n) if statuses[i] is None])
                mark("other")
                continue
            i = index.get(key)
            row = n if i is None or statuses[i] is not None else i
            if i is None or not read_answer(payload, status, i, k, spec, bounds, u[row]):
                kind = "setpoint"
                try:
                    if i is None:  # not a follower's setpoint key: parse it for the reason
                        i = keys.follower_of(key)
                        if i >= n:
                            raise wire.WireError("unknown_follower", f"{key}: no such follower")
                    u[n] = wire.read_setpoint(payload, self._ep, follower=i, limits=limits)
                    kind = "status"
                    wire.check_status(status, follower=i, step=k, limits=limits)
                except wire.WireError as err:
                    self._refuse(follower_name(i) if i is not None else "unknown", kind, err.reason, key)
                    continue
                except ValueError:
                    self._refuse("unknown", kind, "bad_key", key)
                    continue
                if statuses[i] is None:
                    u[i] = u[n]
            if statuses[i] is not None:
                self._refuse(follower_name(i), "setpoint", "duplicate", key)
                continue
            statuses[i] = status
            self._last_status[i] = status
            pending -= 1
            mark("decode")
        self._deadline = None
        return u[:n], statuses

    def _refuse(self, sender: str, kind: str, reason: str, key: str) -> None:
        self.stats.rejected[reason] += 1
        self.stats.refused[(sender, kind, reason)] += 1
        self._step_refused[key] += 1
        self._step_reasons.setdefault(sender, set()).add(f"{kind} {reason}")

    def _stall(self, k: int, late: list[str]) -> RunStopped:
        """The stall of step k, against the flooded key if this step's wait refused a flood."""
        flood = self._step_refused.most_common(1)
        if flood and flood[0][1] >= FLOOD_REFUSALS:
            key, count = flood[0]
            return RunStopped(f"flood on {key}: {count} messages refused while waiting for step {k} (not a stall of "
                              f"{', '.join(late)}: their setpoints were queued behind it)", step=k, flood_key=key)
        # a follower whose answer of this step was refused has not stalled: say what was refused
        refused = "; ".join(f"{f}'s refused: {', '.join(sorted(self._step_reasons[f]))}" for f in late
                            if f in self._step_reasons)
        return RunStopped(f"follower(s) {', '.join(late)} stalled: no valid setpoint for step {k} within "
                          f"{self.stall_timeout_s:g} s" + (f" ({refused})" if refused else ""),
                          follower=_follower_index(late[0]), step=k)

    def run(self, on_sample) -> None:
        """Serve every step; ``on_sample(k, t, positions, leaders, statuses, u)`` for each step's sample, in step
        order, HAND_OUT_S of them at a time (and the rest when the run ends, however it ends).

        ``statuses`` is the step's TeamStatus (row i: follower i's), ``u`` the (N, 3) setpoints.

        Raises RunStopped on a lost or stalled follower (the samples so far were handed out).
        """
        world, ep = self.world, self._ep
        steps = self.sc.steps
        pubs = self._pubs
        enc = wire.encode_sensors_team
        walls = self.stats.step_wall_s
        mark = self.stages.mark

        def send_sensors(team) -> None:  # step k's, with the leaders of k + 1 if it is served
            bufs = enc(team, ep)
            mark("encode")
            for pub, buf in zip(pubs, bufs):
                pub.put(buf)
            mark("send")

        # The sample of step k is handed out after the sensors of step k + 1 are sent: recording is
        # then done while the followers compute, off the lockstep's critical path, HAND_OUT_S of samples at a time.
        held: deque[tuple] = deque()
        batch = max(1, int(round(HAND_OUT_S / self.sc.dt)))

        def hand_out() -> None:  # the statuses are read only now: the plant needs only u
            while held:  # one at a time: a sample whose caller raised is not handed out again
                k, t, positions, leaders, answers, u = held.popleft()
                on_sample(k, t, positions, leaders, wire.decode_team_status(answers), u)
                self.served += 1

        self.stages.restart()
        t0 = time.perf_counter()
        try:
            send_sensors(world.observe_team(ahead=steps > 0))
            mark("sensors")
            for k in range(steps + 1):
                t, positions, leaders = world.t, world.positions, world.leader_positions_true()
                mark("other")
                u, answers = self._collect(k)
                t1 = time.perf_counter()
                walls.append(t1 - t0)
                t0 = t1
                mark("other")
                if k < steps:  # the plant step and the sensors of step k + 1 (the leaders of k + 2 if served)
                    team = world.step_and_observe(u, ahead=k + 1 < steps)
                    mark("world")
                    send_sensors(team)
                # the world's positions are replaced by each plant step, never written: holding them is a copy
                held.append((k, t, positions, leaders, answers, u))
                if len(held) >= batch:
                    hand_out()
                mark("record")
        finally:
            hand_out()

    @property
    def counters(self) -> list[dict]:
        """Each follower's running counters, from its last accepted status ({} before its first)."""
        return [{} if b is None else wire.decode_status(b)[2] for b in self._last_status]

    def merged_counters(self) -> dict:
        """The followers' last reported counters: sums, and maxima for the worst_* ratios."""
        return merge_counters(self.counters)


def _follower_index(role: str) -> int | None:
    try:
        return parse_follower_name(role)
    except ValueError:
        return None
