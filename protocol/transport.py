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

import json

import zenoh
__all__ = ["zenoh_config", "undeclare_all", "LOCKSTEP_ZENOH_RUNTIME", "subscriber_channel", "CHANNEL_CAPACITY"]

CHANNEL_CAPACITY = 1 << 16
"""Messages a lockstep subscriber's FIFO channel holds. Zenoh's default (256) blocks Zenoh's receiving
thread when full, and with it every other key of the process: a flood of 10,000 messages on one key
then starved the others (measured: a message on another key never arrived), so an innocent process
looked stalled. A lockstep key has one or two messages in flight; the rest is room for a flood to be
read and refused in order."""


def subscriber_channel():
    """The FIFO channel of a lockstep data subscriber (:data:`CHANNEL_CAPACITY`)."""
    return zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)

LOCKSTEP_ZENOH_RUNTIME = ("(rx: (handover: app), tx: (handover: app), acc: (handover: app), "
                          "net: (handover: app), app: (worker_threads: 1))")
"""``ZENOH_RUNTIME`` for the lockstep server and followers: every Zenoh runtime handed over to one
worker thread. A lockstep process has one message in flight at a time, so more threads only add
hand-offs: measured on 2 cores, RTF 0.40 vs 0.33 and 570 vs 720 us of CPU per follower step
(docs/performance.md). Not for a router: a router process with it stopped forwarding after a few
dozen steps (reproduced twice)."""


def zenoh_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 client: bool = False, config_file: str | None = None, gossip: bool = True,
                 trust=None, router: bool = False) -> zenoh.Config:
    """A zenoh.Config: ``config_file`` as is, else peer (or client, or router) mode with the given endpoints.

    ``gossip=False`` (topology "graph") links a peer to its ``connect`` endpoints only, over the
    low-latency transport; every peer of such a run must say the same (Zenoh links only peers of
    one transport kind). With gossip (topology "mesh", and processes started by hand) peers keep
    Zenoh's default transport: with the low-latency one, links that gossip opens were lost (2 of
    7 runs, N = 5 and N = 20, never completed the join). Client mode keeps Zenoh's defaults, to
    match whatever router it is given. ``trust`` (a protocol.trust.Trust) authenticates every link
    and enforces the run's access rules (docs/security.md); it cannot be combined with a config file.
    """
    if config_file:
        if trust is not None:
            raise ValueError("--zenoh-config carries its own security: it cannot be combined with --secure")
        return zenoh.Config.from_file(str(config_file))
    mode = "router" if router else "client" if client else "peer"
    cfg: dict = {"mode": mode, "scouting": {"multicast": {"enabled": False}},
                 "listen": {"endpoints": [] if client else list(listen or [])},
                 "connect": {"endpoints": list(connect or [])}}
    if mode == "peer":
        # a neighbour's listener may come up a moment after this peer: retry soon, not after 1 s
        cfg["connect"]["retry"] = dict(_PEER_CONNECT_RETRY)
        if not gossip:
            cfg["scouting"]["gossip"] = {"enabled": False}
            cfg["transport"] = {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}
    if trust is not None:
        cfg = trust.apply(cfg, listens=bool(cfg["listen"]["endpoints"]))
    return zenoh.Config.from_json5(json.dumps(cfg))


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
