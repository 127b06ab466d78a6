"""One follower as its own process: agents/driver.py's period fed from Zenoh, in lockstep.

The follower hears exactly three things: its own sensors key (from the sim
server or a vehicle bridge), the estimate keys of its G^f neighbours, and the
server's liveliness. It publishes its estimate on its own key and its setpoint
(MAVLink SET_POSITION_TARGET_LOCAL_NED, the status as attachment); it is the
driver's link.

Receiving: one FIFO channel per key, read by the main thread with a blocking
``recv`` (no Python runs on Zenoh's threads for data; in lockstep the follower
always knows which channel it needs next, and a channel from one publisher
keeps that publisher's order). A watchdog thread turns "nothing for
``timeout_s``" and "the server's token vanished" into a WAKE message put
session-locally into every channel, which the main thread raises as
FollowerStopped.

Join handshake, before step 0: every follower repeats a HELLO on its estimate
key naming the neighbours it has heard; it is ready once it has heard every
neighbour and every neighbour has named it (so each of them subscribes to it),
and its setpoint reaches the server. Only then does it declare its liveliness
token, which is what the server waits for. HELLOs go on until the first
sensors arrive, so a neighbour that joined later also completes.
"""

from __future__ import annotations

import threading
import time

import zenoh

from agents import lockstep
from agents.controllers import make_controller
from agents.driver import advance
from agents.follower import Follower
from agents.jit import kernel
from protocol import wire, wire_kernels
from protocol.limits import WireLimits
from protocol.messages import FollowerObservation
from protocol.keys import SERVER_ROLE, RunKeys, follower_name
from protocol.plumbing.resources import StageClock, peak_rss_mib
from protocol.reports import ProcessReport, refusals_by_kind
from protocol.transport import undeclare_all, subscriber_channel

__all__ = ["FollowerProcess", "FollowerStopped", "STAGES"]

STAGES = ("receive", "decode", "control", "encode", "send", "other")
"""A follower tick's stages, in tick order, for its CPU per stage (CORRAL_STAGE_CPU=1): receiving the sensors and
the neighbours' estimates (waiting excluded), reading and checking them, the controller (the driver's step),
packing the estimate, setpoint and status, putting them, the rest (the loop's bookkeeping, logging)."""


TEST_FAULT_ENV = "CORRAL_TEST_FAULT"
"""Test-only fault hook, ``f<i>:nan_estimate@<step>``: that follower publishes its estimate of that step
with NaN numbers (its own state stays sound). Only tests set it (tests/test_trust.py)."""


def _test_fault(name: str) -> int | None:
    import os

    who, _, what = os.environ.get(TEST_FAULT_ENV, "").partition(":")
    kind, _, step = what.partition("@")
    return int(step) if who == name and kind == "nan_estimate" and step.isdigit() else None


class _NanEstimateAt:
    """The estimate publisher of a follower under the test fault: step ``step``'s estimates go out as NaN."""

    def __init__(self, pub, step: int):
        self._pub, self._step = pub, step

    def put(self, buf: bytes, **kw) -> None:
        if wire.peek_kind(buf) == wire.Kind.ESTIMATE:
            f, k, ex, deg, _ = wire.read_estimate(buf)
            if k == self._step:
                buf = wire.encode_estimate(wire.estimate_message(f, k, deg, [float("nan")] * 6), ex)
        self._pub.put(buf, **kw)

    def undeclare(self) -> None:
        self._pub.undeclare()


_WIRE_KERNELS = {name: kernel(getattr(wire_kernels, name)) for name in wire_kernels.KERNELS}
"""protocol.wire_kernels compiled as every step kernel is (agents.jit: ahead of time in a follower process)."""


class FollowerStopped(RuntimeError):
    """This follower cannot go on (the server vanished or went silent)."""


class FollowerProcess:
    """Follower ``follower`` (0-based) of ``scenario`` on ``session`` in run ``keys``."""

    def __init__(self, scenario, *, follower: int, session: zenoh.Session, keys: RunKeys,
                 timeout_s: float, hello_period_s: float):
        self.sc = scenario
        self.i = follower
        self.name = follower_name(follower)
        self.session = session
        self.keys = keys
        self.timeout_s = timeout_s
        self.hello_period_s = hello_period_s
        self.neighbors = list(scenario.neighbors[follower])
        self.controller = make_controller(scenario=scenario, follower=follower)
        self.ep = wire.MavlinkEndpoint(system=wire.vehicle_system_id(follower), component=wire.ONBOARD_COMPONENT)
        self.limits = WireLimits.from_scenario(scenario)
        self.codec = wire.FollowerCodec(_WIRE_KERNELS, limits=self.limits, follower=follower, endpoint=self.ep)
        self.refused: dict[tuple[str, str, str], int] = {}
        """Refused messages by (sender, kind, reason): the sender is whose key it came on."""
        self._accepted: set[int] = set()  # the neighbours that said something valid (their row of received holds it)
        self._next_sensors = 0  # the step whose sensors are due
        self._declared: list = []
        self._heard: set[int] = set()
        self._named_me: set[int] = set()
        self._early: dict[int, list[bytes]] = {j: [] for j in self.neighbors}  # read during the join, in order
        self._server_seen = False
        self._server_gone = False
        self._deadline = time.monotonic() + timeout_s
        self._stop_reason: str | None = None
        self._closing = threading.Event()
        self.subscriptions: list[str] = []
        self.loop_cpu_start = None
        self.answered = 0
        self.stages = StageClock(STAGES)
        self._mark = self.stages.mark
        self._lockstep = None
        """The period as one compiled call (agents/lockstep.py), where it can stand for the driver's: the proposed
        controller, an unsigned endpoint, the wire's layouts known."""
        if isinstance(self.controller, Follower) and wire.sensors_spec(self.limits, follower) is not None \
                and not self.ep.mav.signing.sign_outgoing:
            self._lockstep = lockstep.LockstepPeriod(self.controller, self.limits, follower, self.ep)
            if not self._lockstep.sensed_capacity:
                self._lockstep = None

    # -- transport ----------------------------------------------------------------
    def open(self) -> None:
        s, k = self.session, self.keys
        opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
                    express=True, reliability=zenoh.Reliability.RELIABLE)
        self._pub_est = s.declare_publisher(k.estimate(self.i), **opts)
        self._pub_sp = s.declare_publisher(k.setpoint(self.i), **opts)
        self._declared += [self._pub_est, self._pub_sp]
        fault = _test_fault(self.name)
        if fault is not None:
            self._pub_est = _NanEstimateAt(self._pub_est, fault)
        self._sub_sensors = s.declare_subscriber(k.sensors(self.i), subscriber_channel())
        self._sub_nb = {j: s.declare_subscriber(k.estimate(j), subscriber_channel()) for j in self.neighbors}
        self.subscriptions = [k.sensors(self.i)] + [k.estimate(j) for j in self.neighbors]
        self._declared += [self._sub_sensors, *self._sub_nb.values()]
        self._wakers = [s.declare_publisher(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
                        for key in self.subscriptions]
        self._declared += self._wakers
        self._declared.append(s.liveliness().declare_subscriber(k.alive(SERVER_ROLE), self._on_server, history=True))
        self._watchdog = threading.Thread(target=self._watch, name=f"{self.name}-watchdog", daemon=True)
        self._watchdog.start()

    def close(self) -> None:
        self._closing.set()
        undeclare_all(self._declared)

    def _wake(self, reason: str) -> None:
        if self._stop_reason is None:
            self._stop_reason = reason
        if self._closing.is_set():
            return
        try:
            for w in self._wakers:
                w.put(wire.WAKE)
        except zenoh.ZError:
            pass  # closing concurrently: nobody is waiting any more

    def _on_server(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._server_seen = True
        elif self._server_seen:
            self._server_gone = True
            self._wake(f"{self.name}: the sim server's liveliness token vanished")

    def _watch(self) -> None:
        period = min(0.25, self.timeout_s / 4)
        while not self._closing.wait(period):
            if time.monotonic() > self._deadline:
                self._wake(f"{self.name}: nothing from the network for {self.timeout_s:g} s")
                return

    def _reject(self, reason: str, sender: str = SERVER_ROLE, kind: str = "sensors") -> None:
        key = (sender, kind, reason)
        self.refused[key] = self.refused.get(key, 0) + 1

    def _recv(self, sub) -> bytes:
        buf = sub.recv().payload.to_bytes()
        self._mark("receive")
        if buf == wire.WAKE:
            raise FollowerStopped(self._stop_reason or f"{self.name}: woken")
        return buf

    def _on_hello(self, j: int, buf: bytes) -> None:
        try:
            _, heard = wire.decode_hello(buf, limits=self.limits, sender=j)
        except wire.WireError as err:
            self._reject(err.reason, follower_name(j), "hello")
            return
        self._heard.add(j)
        if self.i in heard:
            self._named_me.add(j)

    # -- phases -----------------------------------------------------------------
    def join(self) -> bytes:
        """The handshake; returns the first sensors message (step 0), which ends it."""
        want = set(self.neighbors)
        deadline = time.monotonic() + self.timeout_s
        self._deadline = deadline
        next_hello = 0.0
        token = None
        poll = self.hello_period_s / 4
        while True:
            now = time.monotonic()
            if now >= next_hello:
                self._pub_est.put(wire.encode_hello(self.i, sorted(self._heard)))
                next_hello = now + self.hello_period_s
            if token is None and self._heard >= want and self._named_me >= want \
                    and self._pub_sp.matching_status.matching:
                self._refuse_duplicate_run()
                token = self.session.liveliness().declare_token(self.keys.alive(self.name))
                self._declared.append(token)
            if self._stop_reason is not None or now >= deadline:
                missing = sorted(follower_name(j) for j in want - (self._heard & self._named_me))
                raise FollowerStopped(self._stop_reason or (
                    f"{self.name}: join handshake incomplete after {self.timeout_s:g} s "
                    f"(neighbours not confirmed: {missing or 'none'}; server seen: {self._server_seen})"))
            got = False
            for j, sub in self._sub_nb.items():
                smp = sub.try_recv()
                while smp is not None:
                    got = True
                    buf = smp.payload.to_bytes()
                    if wire.peek_kind(buf) == wire.Kind.HELLO:
                        self._on_hello(j, buf)
                    elif buf != wire.WAKE:
                        self._early[j].append(buf)  # a neighbour that already started step 0
                    smp = sub.try_recv()
            smp = self._sub_sensors.try_recv()
            if smp is not None:
                buf = smp.payload.to_bytes()
                if buf == wire.WAKE:
                    continue
                if token is None:
                    self._reject("before_ready")
                    continue
                return buf
            if not got:
                time.sleep(poll)

    def _refuse_duplicate_run(self) -> None:
        """FollowerStopped if another process already holds this follower's token: a second run of
        the same id on this network, whose server will hear it (issue 15: two such runs cross-talked)."""
        key = self.keys.alive(self.name)
        if any(r.ok is not None for r in self.session.liveliness().get(key, timeout=1.0)):
            raise FollowerStopped(f"{self.name}: run id {self.keys.run_id!r} is already in use on this network "
                                  f"(another {self.name} holds {key}): refused at start")

    def _neighbour_into(self, j: int, r: int, step: int, exchange: int, received: tuple) -> None:
        """Neighbour j's estimate message of this step and exchange into row ``r`` of ``received`` (the
        controller's (estimates, drifts, degrees)).

        HELLOs still arriving are taken as such; anything else is refused and counted, and the wait
        goes on. One exception: the message of this very step and exchange whose numbers are not
        possible (non-finite, outside the arena, the wrong degree) is j's answer, and a bad one; j's last accepted
        numbers stand in for it (held, as a lost message would be: row r keeps them, only this method writes
        it), so the run goes on, degraded, with j named in its refusals. Before j said anything valid, the
        follower stops. The compiled reader (wire.FollowerCodec) takes what it accepts; the rest is read again
        by the Python readers, which accept it or name the refusal."""
        sub = self._sub_nb[j]
        early = self._early[j]
        lim = self.limits
        per = lim.substeps
        due, last = step * per + exchange, lim.steps * per + per - 1
        accept = self.codec.accept_estimate
        while True:
            buf = early.pop(0) if early else self._recv(sub)
            if accept(buf, j, due, received, r):
                self._accepted.add(j)
                self._mark("decode")
                return
            if wire.peek_kind(buf) == wire.Kind.HELLO:
                self._on_hello(j, buf)
                continue
            k = ex = None
            try:
                _, k, ex, deg, f = wire.read_estimate(buf, sender=j)
                wire.check_step(k * per + ex, due, "estimate", last)
                wire.check_estimate_values(lim, j, k, ex, deg, f)
            except wire.WireError as err:
                self._mark("decode")
                name = follower_name(j)
                self._reject(err.reason, name, "estimate")
                if err.reason in ("nonfinite", "out_of_bounds", "wrong_degree") and k == step and ex == exchange:
                    if j not in self._accepted:
                        raise FollowerStopped(f"{self.name}: {name}'s estimate of step {step} refused ({err}); "
                                              f"it said nothing valid before") from None
                    return
                continue
            estimate, drift, degree = received
            # element by element: a row's slice assignment from a list costs ~4x as much
            degree[r] = deg
            estimate[r, 0], estimate[r, 1], estimate[r, 2], drift[r, 0], drift[r, 1], drift[r, 2] = f
            self._accepted.add(j)
            self._mark("decode")
            return

    # -- the driver's link ------------------------------------------------------------
    def publish_estimate(self, msg) -> None:
        mark = self._mark
        mark("control")
        buf = wire.encode_estimate(msg, 0)
        mark("encode")
        self._pub_est.put(buf)
        mark("send")

    def gather_estimates(self, step: int, controller) -> None:
        """Each G^f neighbour's estimate of ``step``, from its own FIFO channel, into ``controller.received``
        (checked and refused by :meth:`_neighbour_into`)."""
        self._mark("control")
        received = controller.received
        for r, j in enumerate(self.neighbors):
            self._neighbour_into(j, r, step, 0, received)

    def publish_setpoint(self, step: int, t: float, u, controller) -> None:
        mark = self._mark
        mark("control")
        sp = self.codec.encode_setpoint(t, u)
        status = wire.encode_status_values(follower=self.i, step=step, values=controller.status_values(),
                                           counters=controller.report())
        mark("encode")
        self._pub_sp.put(sp, attachment=status)
        mark("send")

    def run(self, on_step=None) -> int:
        """Join, then serve every step of the scenario; returns the number of steps answered.

        ``on_step(k, t, obs, status, counters)`` (optional) sees each step after its setpoint is
        sent: for logging, which must not and cannot change what was sent.
        """
        ctrl = self.controller
        buf = self.join()
        self.loop_cpu_start = time.process_time()
        self.stages.restart()
        mark = self._mark
        steps = self.sc.steps
        timeout = self.timeout_s
        sub_sensors, read_sensors = self._sub_sensors, self.codec.read_sensors
        fast = self._lockstep
        while True:
            self._deadline = time.monotonic() + timeout
            k = self._next_sensors
            if fast is not None:
                outcome = self._lockstep_period(fast, buf, k, on_step)
                if outcome is not None:
                    if outcome >= steps:
                        return self.answered
                    buf = self._recv(sub_sensors)
                    continue
            try:  # the sensors of the step the lockstep is at (a replayed or rewritten one is refused, and
                # the follower waits for the real one)
                _, k, t, pos, vel, det, lp, lv, ahead = read_sensors(buf, k)
                self._next_sensors = k + 1
            except wire.WireError as err:
                self._reject(err.reason)
                mark("decode")
                buf = self._recv(sub_sensors)
                continue
            mark("decode")
            advance(ctrl, self, k, t, pos, vel, det, lp, lv, ahead if k < steps else None)
            self._answered(k, t, pos, vel, det, lp, lv, on_step)
            if k >= steps:
                return self.answered
            buf = self._recv(sub_sensors)

    def _answered(self, k, t, pos, vel, det, lp, lv, on_step) -> None:
        self.answered += 1
        if on_step is not None:
            ctrl = self.controller
            on_step(k, t, FollowerObservation(follower=self.i, step=k, t=t, position=pos, velocity=vel,
                                              detections=det, leader_positions=lp, leader_velocities=lv),
                    ctrl.status(), ctrl.report())
        self._mark("other")

    def _lockstep_period(self, fast: lockstep.LockstepPeriod, buf: bytes, k: int, on_step) -> int | None:
        """Period k by agents.lockstep: the neighbours' estimates received, one compiled call, the answer put;
        returns k, or None where the kernel did not take the period (its messages are then where the Python
        path finds them: the sensors in ``buf``, the estimates back in front of their queues)."""
        if fast.prepared[0] != k:  # step k's message did not go out ahead: the driver sends it first
            return None
        mark = self._mark
        early = self._early
        nbufs = [early[j].pop(0) if early[j] else self._recv(self._sub_nb[j]) for j in self.neighbors]
        outcome, sp_end, status_end, est_end = fast.period(buf, k, b"".join(nbufs))
        mark("control")
        if outcome == lockstep.DONE or outcome == lockstep.FIRST_LEADERS:
            frame = fast.frame
            sp, status = frame[:sp_end].tobytes(), frame[sp_end:status_end].tobytes()
            estimate = frame[status_end:est_end].tobytes() if est_end > status_end else None
            if est_end < 0:  # the kernel would not frame the next message: the wire's writer decides
                estimate = wire.encode_estimate(self.controller.message(), 0)
            mark("encode")
            self._pub_sp.put(sp, attachment=status)
            if outcome == lockstep.FIRST_LEADERS:
                raise ValueError(f"follower {self.i}: first leader observation is not finite")
            if estimate is not None:
                self._pub_est.put(estimate)
            mark("send")
            self._next_sensors = k + 1
            if len(self._accepted) < len(self.neighbors):
                self._accepted.update(self.neighbors)
            if on_step is None:
                self.answered += 1
                mark("other")
            else:
                _, _, t, pos, vel, det, lp, lv, _ = self.codec.read_sensors(buf, k)
                self._answered(k, t, pos, vel, det, lp, lv, on_step)
            return k
        if outcome == lockstep.FIRST_SENSE:
            raise ValueError(f"follower {self.i}: first observation is not finite")
        if outcome == lockstep.UNFRAMED:  # the command is made: the rest of the driver's tick in Python
            _, _, t, pos, vel, det, lp, lv, ahead = self.codec.read_sensors(buf, k)
            self._next_sensors = k + 1
            ctrl = self.controller
            self.publish_setpoint(k, t, ctrl._out[0:3], ctrl)
            if ahead is not None and k < self.sc.steps:
                self.publish_estimate(ctrl.prepare(k + 1, *ahead))
            self._answered(k, t, pos, vel, det, lp, lv, on_step)
            return k
        for j, nb in zip(self.neighbors, nbufs):
            early[j].insert(0, nb)
        return None

    def report(self, error: str | None) -> ProcessReport:
        """The end-of-run report (protocol/reports.py); the controller's refused observations as kind observation."""
        counters = self.controller.report()
        refused = refusals_by_kind(self.refused)
        if counters.get("rejected_observations"):
            refused["observation"] = {"nonfinite": counters["rejected_observations"]}
        loop = None if self.loop_cpu_start is None else time.process_time() - self.loop_cpu_start
        return ProcessReport(role=self.name, steps=self.answered, peak_rss_mib=peak_rss_mib(), loop_cpu_s=loop,
                             counters=counters, refused=refused, error=error,
                             stage_cpu_us=self.stages.per_step_us(self.answered))

    def wait_server_gone(self, timeout_s: float) -> bool:
        """After the last step: stay until the server leaves, so the last setpoint is surely delivered."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self._server_gone:
            time.sleep(0.01)
        return self._server_gone
