"""The transport floor of the lockstep: a processes run's messages with no control math (``corral bench``).

One server process and N follower processes, wired as topology "graph" (each follower
linked to the server and to its G^f neighbours, low-latency transport, one Zenoh worker
thread), exchange per step exactly the messages of a real run, of the real sizes: the
server puts each follower its sensors; a follower holding its sensors and its
neighbours' estimates of the step puts its setpoint (status attached), then its
estimate of the next step. Nothing is computed, and nothing is encoded or decoded unless
asked (``codecs``: every message packed and read as a real run does, pymavlink included, from
fixed numbers: the wire's own cost without the control law or the world). Optional synthetic work, a
busy loop of a given CPU time, stands in for the control code where a real run does
it (the split below, measured in docs/performance.md).

The floor's links are the real run's: secure by default (mTLS with a fresh identity per role, each process
enforcing the run's access rules: protocol.trust, as `corral run`), ``secure=False`` for an ``--insecure``
run's open links. A floor on other links than its run's would not be that run's floor (TLS alone costs
~20 us per message hop: docs/performance.md).

What it answers: what the transport alone costs on this machine, and how much CPU per
step the Python of the control step may take for a given RTF. A busy loop stays in a
few cache lines, while the real step walks the interpreter, numpy and pymavlink with
cold caches after each wake-up, so real code of the same warm cost runs slower: the
synthetic numbers are an upper bound on the RTF of code that costs that much.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from launch.engines.processes import child_env, graph_endpoints
from protocol import wire
from protocol.keys import SERVER_ROLE, RunKeys, follower_name
from protocol.messages import ConsensusMessage
from protocol.scenario import load_scenario
from protocol.plumbing.scheduling import SCHEDULING, restore_serving_thread, schedule_follower, schedule_server_threads
from protocol.plumbing.lifetime import die_with_parent
from protocol.plumbing.ports import free_loopback_endpoint
from protocol.transport import zenoh_config
from sim_server.world import World

__all__ = ["run_floor", "SERVER_SPLIT", "FOLLOWER_SPLIT"]

SERVER_SPLIT = (0.45, 0.40, 0.15)
"""Where a real server step spends its Python (measured, docs/performance.md): integrating, observing
and encoding before the sensors go out; decoding the setpoints as they come; recording after."""
FOLLOWER_SPLIT = (0.9, 0.1)
"""A real follower step: decoding and the control law before its setpoint; its next estimate after."""

_OPTS = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME, express=True,
             reliability=zenoh.Reliability.RELIABLE)


def _busy(seconds: float, _clock=time.thread_time) -> None:
    if seconds > 0.0:
        end = _clock() + seconds
        while _clock() < end:
            pass


class _Step0:
    """Follower 0's messages of a real run's step 0: what the floor sends, at their real sizes.

    Without ``codecs`` they are packed once; with it, packed (and read) at every step, as a run does.
    """

    def __init__(self, sc):
        world = World(sc, sc.seed)
        self.team = world.observe_team(ahead=True)
        self.obs = world.observe_all(ahead=True)[0]
        # an ESTIMATE and a STATUS's 17 numbers in wire order (estimate, leader average, e_d, rho_d, e_v, rho_v,
        # u, v_col, consensus ratio), counters zero: the probe measures their packing, not their values
        self.msg = ConsensusMessage(follower=0, step=0, estimate=self.obs.position, drift=self.obs.velocity,
                                    degree=len(sc.neighbors[0]))
        self.counters: dict = {}
        self.values = [*self.obs.position.tolist(), *self.obs.position.tolist(), 0.1, 1.0, 0.1, 1.0,
                       *self.obs.velocity.tolist(), *self.obs.velocity.tolist(), 0.5]
        self.server_ep = wire.MavlinkEndpoint(system=wire.vehicle_system_id(0), component=wire.AUTOPILOT_COMPONENT)
        self.own_ep = wire.MavlinkEndpoint(system=wire.vehicle_system_id(0), component=wire.ONBOARD_COMPONENT)

    def sensors(self) -> list[bytes]:
        """Every follower's SENSORS of the step, as the sim server encodes them (one pass for the team)."""
        return wire.encode_sensors_team(self.team, self.server_ep)

    def read_setpoint(self, setpoint: bytes, status: bytes, k: int) -> bytes:
        """The server's check of one follower's answer; returns the status for :meth:`read_statuses`."""
        wire.read_setpoint(setpoint, self.server_ep, follower=0)
        return wire.check_status(status, follower=0, step=k)

    def read_statuses(self, statuses: list) -> None:
        wire.decode_team_status(statuses)

    def answer(self, sensors: bytes, estimates: list, k: int) -> tuple[bytes, bytes]:
        """A follower's wire work of one step with a fixed answer: every decode and encode, no control law."""
        obs = wire.read_sensors(sensors, self.own_ep)
        for buf in estimates:
            wire.read_estimate(buf)
        return (wire.encode_setpoint(self.own_ep, follower=0, t=obs[2], accel=obs[4].tolist()),
                wire.encode_status_values(follower=0, step=k, values=self.values, counters=self.counters))

    def estimate(self) -> bytes:
        return wire.encode_estimate(self.msg, 0)


def _trust(a, sc, keys: RunKeys, role: str):
    """The role's trust from ``--secure`` (as a real run's process builds it), or None for open links."""
    if not a.secure:
        return None
    from protocol.trust import Trust

    return Trust.for_role(a.secure, role, keys=keys, neighbors=sc.neighbors)


def _server(a) -> dict:
    keys = RunKeys(a.run_id)
    sc = load_scenario(a.scenario)
    step0 = _Step0(sc)
    n, steps = a.followers, a.steps
    pre, each, post = (f * a.server_work_us * 1e-6 for f in SERVER_SPLIT)
    each /= n
    sensors = step0.sensors()  # one per follower
    refused = schedule_server_threads(a.scheduling)  # as a real run's server
    with zenoh.open(zenoh_config(listen=[a.listen], gossip=False, trust=_trust(a, sc, keys, SERVER_ROLE))) as s:
        restore_serving_thread(a.scheduling, refused)
        pubs = [s.declare_publisher(keys.sensors(i), **_OPTS) for i in range(n)]
        sub = s.declare_subscriber(keys.all_setpoints())
        alive: set[str] = set()
        tokens = s.liveliness().declare_subscriber(keys.all_alive(), lambda smp: alive.add(str(smp.key_expr)),
                                                   history=True)
        deadline = time.monotonic() + a.timeout
        while len(alive) < n or not all(p.matching_status.matching for p in pubs):
            if time.monotonic() > deadline:
                raise SystemExit(f"floor server: {len(alive)} of {n} followers joined within {a.timeout:g} s")
            time.sleep(0.01)
        time.sleep(0.5)  # the neighbours' subscriptions travel over links that exist already
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(steps):
            _busy(pre)
            for p, buf in zip(pubs, step0.sensors() if a.codecs else sensors):
                p.put(buf)
            _busy(post)
            statuses = []
            for _ in range(n):
                smp = sub.recv()
                if a.codecs:
                    statuses.append(step0.read_setpoint(smp.payload.to_bytes(), smp.attachment.to_bytes(), k))
                _busy(each)
            if a.codecs:
                step0.read_statuses(statuses)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        for x in (tokens, sub, *pubs):
            x.undeclare()
    return {"wall_s": wall, "cpu_s": cpu}


def _follower(a) -> dict:
    keys = RunKeys(a.run_id)
    i, steps = a.follower, a.steps
    before, after = (f * a.follower_work_us * 1e-6 for f in FOLLOWER_SPLIT)
    sc = load_scenario(a.scenario)
    step0 = _Step0(sc)  # before the clock starts
    setpoint, status = step0.answer(step0.sensors()[i], [], 0)
    estimate = step0.estimate()
    trust = _trust(a, sc, keys, follower_name(i))
    schedule_follower(a.scheduling, i)  # as a real run's follower
    with zenoh.open(zenoh_config(listen=[a.listen], connect=[a.server, *a.peer], gossip=False, trust=trust)) as s:
        pub_sp = s.declare_publisher(keys.setpoint(i), **_OPTS)
        pub_est = s.declare_publisher(keys.estimate(i), **_OPTS)
        sens = s.declare_subscriber(keys.sensors(i))
        nbs = [s.declare_subscriber(keys.estimate(j)) for j in a.neighbor]
        deadline = time.monotonic() + a.timeout
        while not (pub_sp.matching_status.matching and (pub_est.matching_status.matching or not a.neighbor)):
            if time.monotonic() > deadline:
                raise SystemExit(f"floor {follower_name(i)}: not linked within {a.timeout:g} s")
            time.sleep(0.01)
        time.sleep(0.3)
        token = s.liveliness().declare_token(keys.alive(follower_name(i)))
        buf = sens.recv().payload.to_bytes()
        c0 = time.process_time()
        pub_est.put(step0.estimate() if a.codecs else estimate)
        for k in range(steps):
            if k:
                buf = sens.recv().payload.to_bytes()
            bufs = [nb.recv().payload.to_bytes() for nb in nbs]
            _busy(before)
            if a.codecs:
                setpoint, status = step0.answer(buf, bufs, k)
            pub_sp.put(setpoint, attachment=status)
            _busy(after)
            if k < steps - 1:
                pub_est.put(step0.estimate() if a.codecs else estimate)
        cpu = time.process_time() - c0
        time.sleep(0.2)  # the last setpoint is on its way
        for x in (token, *nbs, sens, pub_est, pub_sp):
            x.undeclare()
    return {"cpu_s": cpu}


def run_floor(sc, *, scenario_arg: str, steps: int, server_work_us: float = 0.0, follower_work_us: float = 0.0,
              codecs: bool = False, timeout_s: float = 60.0, scheduling: str = "pinned", secure: bool = True) -> dict:
    """One floor run of ``steps`` lockstep steps over ``sc``'s team and G^f; us per step and CPU per step.

    ``codecs``: every process also encodes and decodes its messages as a real run does (wire,
    pymavlink), from fixed numbers: the cost of the wire without the control law or the world.
    ``scheduling``: as a real run's (protocol.plumbing.scheduling.SCHEDULING). ``secure``: links as a
    default run's (mTLS, a fresh identity per role, access rules); False: an --insecure run's.
    """
    with tempfile.TemporaryDirectory(prefix="corral-floor-") as tmp:
        identities = None
        if secure:
            from launch.secure import issue_identities
            from protocol.trust import identity_roles

            identities = issue_identities(Path(tmp) / "identities", identity_roles(sc.team.followers), label="floor")
        return _run_floor(sc, scenario_arg=scenario_arg, steps=steps, server_work_us=server_work_us,
                          follower_work_us=follower_work_us, codecs=codecs, timeout_s=timeout_s,
                          scheduling=scheduling, identities=identities)


def _run_floor(sc, *, scenario_arg: str, steps: int, server_work_us: float, follower_work_us: float, codecs: bool,
               timeout_s: float, scheduling: str, identities: Path | None) -> dict:
    n = sc.team.followers
    run_id = f"floor-{os.getpid()}-{time.monotonic_ns()}"
    server_ep = free_loopback_endpoint()
    own, peers = graph_endpoints(sc.neighbors)
    common = [sys.executable, "-m", "launch.bench.floor", "--run-id", run_id, "--steps", str(steps),
              "--timeout", repr(timeout_s), "--parent-pid", str(os.getpid()), "--scenario", scenario_arg,
              "--scheduling", scheduling, *(["--codecs"] if codecs else []),
              *(["--secure", str(identities)] if identities is not None else [])]
    env = child_env(os.environ, lockstep=True)
    cmds = [common + ["--role", "server", "--followers", str(n), "--listen", server_ep,
                      "--server-work-us", repr(server_work_us)]]
    for i in range(n):
        cmds.append(common + ["--role", "follower", "--follower", str(i), "--listen", own[i], "--server", server_ep,
                              "--follower-work-us", repr(follower_work_us),
                              *(a for j in sc.neighbors[i] for a in ("--neighbor", str(j))),
                              *(a for ep in peers[i] for a in ("--peer", ep))])
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout_s + steps * 0.02)
            if p.returncode != 0:
                raise RuntimeError(f"floor process exited with {p.returncode}: {err.strip()[-300:]}")
            outs.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    srv = outs[0]
    return {"us_per_step": srv["wall_s"] / steps * 1e6, "rtf": steps * sc.dt / srv["wall_s"],
            "server_cpu_us": srv["cpu_s"] / steps * 1e6,
            "follower_cpu_us": sum(o["cpu_s"] for o in outs[1:]) / n / steps * 1e6}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m launch.bench.floor", description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("server", "follower"), required=True)
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--parent-pid", type=int, default=None)
    ap.add_argument("--listen", required=True)
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--codecs", action="store_true")
    ap.add_argument("--secure", default=None, metavar="DIR", help="the run's identities: mTLS and access rules")
    ap.add_argument("--scheduling", choices=SCHEDULING, default="pinned")
    ap.add_argument("--followers", type=int, default=0)
    ap.add_argument("--follower", type=int, default=0)
    ap.add_argument("--server", default="")
    ap.add_argument("--peer", action="append", default=[])
    ap.add_argument("--neighbor", type=int, action="append", default=[])
    ap.add_argument("--server-work-us", type=float, default=0.0)
    ap.add_argument("--follower-work-us", type=float, default=0.0)
    a = ap.parse_args(argv)
    die_with_parent(a.parent_pid)
    print(json.dumps(_server(a) if a.role == "server" else _follower(a)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
