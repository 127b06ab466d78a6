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
__all__ = ["zenoh_config", "undeclare_all", "LOCKSTEP_ZENOH_RUNTIME"]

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
