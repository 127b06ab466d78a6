"""Zenoh sessions for corral processes: the embedded defaults and the ways to override them.

Defaults (every process of a run on one machine): peer mode, multicast scouting
off, explicit TCP endpoints on loopback.

Links, peer mode: the sim server listens on the run's endpoint and every
follower connects to it. Then either gossip is off and a follower links exactly
to the G^f neighbours given to it (topology "graph", the launcher's default: a
link per G^f edge, opened by the edge's higher id), or gossip scouting
introduces the followers to one another (topology "mesh": every pair linked).
"graph" runs over Zenoh's low-latency unicast transport: no batching stage, so
a put is written to the socket by the thread that makes it instead of waking
Zenoh's I/O thread (measured: a third fewer context switches per lockstep step,
RTF 0.36 -> 0.5 at N = 5 and 0.62 -> 1.19 at N = 20; docs/performance.md). It
carries no priorities (QoS off), which a lockstep run, one message in flight
per link, does not use.

Across machines: ``connect`` (one or more router endpoints) makes the process a
client of a Zenoh router, or ``config_file`` gives a whole Zenoh configuration
(JSON5) used as is.
"""

from __future__ import annotations

import ctypes
import json
import os
import random
import signal
import socket

import zenoh

__all__ = ["zenoh_config", "free_loopback_endpoint", "die_with_parent", "undeclare_all", "LOCKSTEP_ZENOH_RUNTIME",
           "peak_rss_mib", "SCHEDULING", "batch_scheduling", "normal_scheduling", "pin_to_one_cpu",
           "schedule_follower", "schedule_server_threads", "restore_serving_thread"]

LOCKSTEP_ZENOH_RUNTIME = ("(rx: (handover: app), tx: (handover: app), acc: (handover: app), "
                          "net: (handover: app), app: (worker_threads: 1))")
"""``ZENOH_RUNTIME`` for the lockstep server and followers: every Zenoh runtime handed over to one
worker thread. A lockstep process has one message in flight at a time, so more threads only add
hand-offs: measured on 2 cores, RTF 0.40 vs 0.33 and 570 vs 720 us of CPU per follower step
(docs/performance.md). Not for a router: a router process with it stopped forwarding after a few
dozen steps (reproduced twice)."""


SCHEDULING = ("pinned", "batch", "normal")
"""How the lockstep processes ask the kernel to schedule them (``corral run --scheduling``).

``batch``: each follower process, and the sim server's Zenoh threads, run under SCHED_BATCH;
the sim server's main thread, the serial section of every step, stays SCHED_OTHER. A thread
woken under SCHED_BATCH does not preempt the running one, so a put that wakes its receiver no
longer costs the sender an involuntary context switch: measured, 0.5-1.2 -> 0.02-0.16
involuntary switches per step per main thread, 270 -> 220 us of CPU per follower step, RTF
+9-13 % at N = 5, 1 kHz (docs/performance.md).
``pinned`` (the default): ``batch``, and each follower process held to one CPU of those it may
use, follower i on the (i mod C)-th of C: its Zenoh thread wakes its main thread on the same CPU,
with the caches they share warm, and no process migrates. Measured: RTF +13 % over ``batch``.
``normal``: the kernel's defaults. Nothing but timing changes; no privilege is needed."""


def batch_scheduling() -> bool:
    """SCHED_BATCH for the calling thread and every thread it starts from now on (Zenoh's, once
    ``zenoh.open`` runs after this). False where the platform has no such policy or refuses it (a
    sandbox's syscall filter): only timing depends on it, so the run goes on."""
    if not hasattr(os, "SCHED_BATCH"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:
        return False
    return True


def pin_to_one_cpu(index: int) -> int:
    """Hold this process (its threads, and every thread started from now on) to the (index mod C)-th
    of the C CPUs it may use (sorted); returns that CPU (-1 where the platform cannot or refuses)."""
    if not hasattr(os, "sched_setaffinity"):
        return -1
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[index % len(cpus)]
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]  # those started at import (BLAS's) too
    except OSError:
        threads = [0]
    for tid in threads:
        try:
            os.sched_setaffinity(tid, {cpu})
        except ProcessLookupError:
            pass  # a thread that ended meanwhile
        except OSError:
            return -1  # refused (a sandbox): only timing depends on it
    return cpu


def normal_scheduling() -> None:
    """SCHED_OTHER for the calling thread only (threads it started keep theirs)."""
    if hasattr(os, "SCHED_OTHER"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass  # it was batch_scheduling that changed it, so it is allowed; nothing to undo otherwise


_BATCHED = ("batch", "pinned")


def schedule_follower(mode: str, index: int) -> list[str]:
    """SCHEDULING ``mode`` for follower ``index``'s process, before ``zenoh.open`` (whose threads
    inherit it); returns what the platform refused (the run goes on: only timing depends on it)."""
    refused = []
    if mode in _BATCHED and not batch_scheduling():
        refused.append("SCHED_BATCH")
    if mode == "pinned" and pin_to_one_cpu(index) < 0:
        refused.append("CPU affinity")
    return refused


def schedule_server_threads(mode: str) -> list[str]:
    """SCHEDULING ``mode`` for the sim server's threads started from now on (call it before
    ``zenoh.open``, then :func:`restore_serving_thread` after); returns what was refused."""
    return ["SCHED_BATCH"] if mode in _BATCHED and not batch_scheduling() else []


def restore_serving_thread(mode: str, refused: list[str]) -> None:
    """The sim server's serving thread back to SCHED_OTHER after :func:`schedule_server_threads`: it runs
    each step's serial section, and is not to wait behind the threads it wakes."""
    if mode in _BATCHED and not refused:
        normal_scheduling()


def zenoh_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 client: bool = False, config_file: str | None = None, gossip: bool = True) -> zenoh.Config:
    """A zenoh.Config: ``config_file`` as is, else peer (or client) mode with the given endpoints.

    ``gossip=False`` (topology "graph") links a peer to its ``connect`` endpoints only, over the
    low-latency transport; every peer of such a run must say the same (Zenoh links only peers of
    one transport kind). With gossip (topology "mesh", and processes started by hand) peers keep
    Zenoh's default transport: with the low-latency one, links that gossip opens were lost (2 of
    7 runs, N = 5 and N = 20, never completed the join). Client mode keeps Zenoh's defaults, to
    match whatever router it is given.
    """
    if config_file:
        return zenoh.Config.from_file(str(config_file))
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("client" if client else "peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([] if client else list(listen or [])))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    if not client:
        # a neighbour's listener may come up a moment after this peer: retry soon, not after 1 s
        cfg.insert_json5("connect/retry", json.dumps(_PEER_CONNECT_RETRY))
        if not gossip:
            cfg.insert_json5("scouting/gossip/enabled", "false")
            cfg.insert_json5("transport/unicast/lowlatency", "true")
            cfg.insert_json5("transport/unicast/qos/enabled", "false")
    return cfg


_PEER_CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}


def undeclare_all(declared: list) -> None:
    """Undeclare Zenoh publishers, subscribers and tokens, newest first, and empty the list.

    One already gone with its session is skipped: closing must never fail half way, or a
    leftover callback subscriber keeps the interpreter from exiting.
    """
    for d in reversed(declared):
        try:
            d.undeclare()
        except Exception:  # noqa: BLE001 - already gone with the session
            pass
    declared.clear()


def _ephemeral_range() -> tuple[int, int]:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            lo, hi = (int(v) for v in f.read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


_HANDED_OUT: set[int] = set()


def free_loopback_endpoint(host: str = "127.0.0.1", *, tries: int = 200) -> str:
    """``tcp/host:port`` on a port that was free a moment ago and lies outside the ephemeral range.

    The endpoint is handed to a process that binds it later. A port from the ephemeral range (what
    binding port 0 gives) can meanwhile become the source port of any outgoing connection, which
    a 51-process run makes by the hundred (measured: 2 of 50 followers failed to listen), so the
    port is drawn at random below (or above) that range and checked by binding it once. A port is
    never handed out twice by one process: a launcher draws one per follower before any binds, and
    51 independent draws from ~27,000 ports collide in a few percent of runs (measured: once in a
    bench's N = 50 run, "Address already in use").
    """
    lo, hi = _ephemeral_range()
    ports = [p for r0, r1 in ((10000, lo - 1), (hi + 1, 65535)) if r1 - r0 >= 1000 for p in range(r0, r1 + 1)]
    rng = random.SystemRandom()
    for _ in range(tries if ports else 0):
        port = rng.choice(ports)  # uniform over every port outside the ephemeral range
        if port in _HANDED_OUT:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return f"tcp/{host}:{port}"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # no room outside: the kernel's pick
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


_PR_SET_PDEATHSIG = 1


def die_with_parent(expected_parent: int | None = None) -> None:
    """Linux: have the kernel SIGTERM this process when its parent dies, so a run leaves no orphans.

    If the parent is already gone (our parent pid is no longer ``expected_parent``) exit at once.
    Elsewhere this does nothing: the launcher's own cleanup still applies.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if expected_parent is not None and os.getppid() != expected_parent:
        os.kill(os.getpid(), signal.SIGTERM)


def peak_rss_mib() -> float:
    """This process's own peak resident set size [MiB]: VmHWM of /proc/self/status.

    Not getrusage's ru_maxrss: Linux keeps the larger of it and the parent's at fork across exec,
    so every child of a launcher that holds 200 MiB would report at least 200 MiB.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
