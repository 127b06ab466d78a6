"""``corral router``: a Zenoh router in a Python process (there is no zenohd on PyPI).

    corral router --listen tcp/127.0.0.1:7447 [--listen tcp/10.0.0.1:7447 ...]

Processes started with ``--connect ENDPOINT`` join through it as clients.
Runs until SIGTERM or Ctrl-C; prints ``ready`` once it listens.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="corral router", description="A Zenoh router for corral runs across machines.")
    ap.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                    help="an endpoint to listen on (repeatable); name interfaces explicitly, never 0.0.0.0 by accident")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE", help="a full Zenoh configuration instead")
    ap.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.parent_pid is not None:
        from protocol.plumbing.lifetime import die_with_parent

        die_with_parent(args.parent_pid)
    import zenoh

    if args.zenoh_config:
        cfg = zenoh.Config.from_file(args.zenoh_config)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"router"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps(args.listen))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(cfg):
        print(f"ready: router on {', '.join(args.listen)}", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
