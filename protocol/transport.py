"""Zenoh sessions for corral processes: the embedded defaults and the ways to override them.

Defaults (every process of a run on one machine): peer mode, multicast scouting
off, explicit TCP endpoints on loopback, and Zenoh's low-latency unicast
transport (no batching stage, so a put is written to the socket by the thread
that makes it, instead of waking Zenoh's I/O thread: measured, a third fewer
context switches per lockstep step and RTF 0.36 -> 0.5 at N = 5, 0.62 -> 1.19
at N = 20; docs/performance.md). It carries no priorities (QoS off), which a
lockstep run, one message in flight per link, does not use.

Links, peer mode: the sim server listens on the run's endpoint and every
follower connects to it. Then either gossip scouting introduces the followers
to one another (topology "mesh": every pair linked), or gossip is off and a
follower links exactly to the G^f neighbours given to it (topology "graph":
a link per G^f edge, opened by the edge's higher id).

Across machines: ``connect`` (one or more router endpoints) makes the process a
client of a Zenoh router, or ``config_file`` gives a whole Zenoh configuration
(JSON5) used as is.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket

import zenoh

__all__ = ["zenoh_config", "free_loopback_endpoint", "die_with_parent", "undeclare_all", "LOCKSTEP_ZENOH_RUNTIME"]

LOCKSTEP_ZENOH_RUNTIME = ("(rx: (handover: app), tx: (handover: app), acc: (handover: app), "
                          "net: (handover: app), app: (worker_threads: 1))")
"""``ZENOH_RUNTIME`` for the lockstep server and followers: every Zenoh runtime handed over to one
worker thread. A lockstep process has one message in flight at a time, so more threads only add
hand-offs: measured on 2 cores, RTF 0.40 vs 0.33 and 570 vs 720 us of CPU per follower step
(docs/performance.md). Not for a router: a router process with it stopped forwarding after a few
dozen steps (reproduced twice)."""


def zenoh_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 client: bool = False, config_file: str | None = None, gossip: bool = True) -> zenoh.Config:
    """A zenoh.Config: ``config_file`` as is, else peer (or client) mode with the given endpoints.

    Peer mode uses the low-latency transport, so every peer of a run must (Zenoh refuses a link
    between the two kinds); ``gossip=False`` links a peer to its ``connect`` endpoints only.
    Client mode keeps Zenoh's defaults, to match whatever router it is given.
    """
    if config_file:
        return zenoh.Config.from_file(str(config_file))
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("client" if client else "peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([] if client else list(listen or [])))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    if not client:
        cfg.insert_json5("transport/unicast/lowlatency", "true")
        cfg.insert_json5("transport/unicast/qos/enabled", "false")
        # a neighbour's listener may come up a moment after this peer: retry soon, not after 1 s
        cfg.insert_json5("connect/retry", json.dumps(_PEER_CONNECT_RETRY))
        if not gossip:
            cfg.insert_json5("scouting/gossip/enabled", "false")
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


def free_loopback_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/host:port`` on a port the kernel just reported free (bound to 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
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
