"""``corral router``: a Zenoh router in a Python process (there is no zenohd on PyPI).

    corral router --listen tcp/127.0.0.1:7447 [--listen tcp/10.0.0.1:7447 ...]
    corral router --listen tcp/10.0.0.1:7447 --secure DIR [--scenario S] [--run-id ID]   (mTLS + the access rules)

Processes started with ``--connect ENDPOINT`` join through it as clients.
Runs until SIGTERM or Ctrl-C; prints ``ready`` once it listens.
"""

from __future__ import annotations

import signal
import sys
import threading

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    from protocol.plumbing import flags

    ap = flags.Parser(prog="corral router", description="A Zenoh router for corral runs across machines.")
    ap.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                    help="an endpoint to listen on (repeatable); name interfaces explicitly, never 0.0.0.0 by accident")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE", help="a full Zenoh configuration instead")
    flags.add_secure(ap, "the router")
    ap.add_argument("--scenario", default="paper-tuned", help="with --secure: the team whose access rules apply")
    ap.add_argument("--run-id", default=None, help="with --secure: confine the rules to this run (default: any run)")
    flags.add_supervision(ap, report=False)
    args = ap.parse_supervised(argv)
    import zenoh

    from protocol.keys import RunKeys
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.transport import zenoh_config
    from protocol.trust import ROUTER_ROLE, Trust

    try:
        trust = None
        if args.secure:
            keys = RunKeys(args.run_id) if args.run_id else RunKeys.every_run()
            trust = Trust.for_role(args.secure, ROUTER_ROLE, keys=keys,
                                   neighbors=load_scenario(args.scenario).neighbors, mechanism=args.auth)
        cfg = zenoh_config(listen=args.listen, config_file=args.zenoh_config, trust=trust, router=True)
    except (ScenarioError, ValueError) as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(cfg):
        print(f"ready: router on {', '.join(args.listen)}", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
