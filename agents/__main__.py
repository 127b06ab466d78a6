"""``python -m agents`` (also ``corral agent``): run one follower process.

    python -m agents --scenario paper-tuned --follower f3 --run-id RUN --server tcp/127.0.0.1:7447
    python -m agents ... --connect tcp/10.0.0.1:7447        # through a Zenoh router
    python -m agents ... --zenoh-config zenoh.json5

Exit codes: 0 done, 2 refused input, 3 the run stopped (the message says why).
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    from protocol.plumbing import flags
    from protocol.plumbing.scheduling import SCHEDULING

    ap = flags.Parser(prog="corral agent", description="One follower of a corral run, over Zenoh.")
    ap.add_argument("--scenario", default="paper-tuned", help="a TOML path or a bundled name")
    ap.add_argument("--duration", type=flags.seconds, default=None, help="overrides run.duration_s [s]")
    ap.add_argument("--follower", required=True, help="which follower: f1 .. fN (the paper's 1-based ids)")
    ap.add_argument("--run-id", required=True, help="the run's namespace: corral/<run-id>/...")
    ap.add_argument("--server", action="append", default=[], metavar="ENDPOINT",
                    help="peer mode: the sim server's endpoint (this process listens on an ephemeral loopback port)")
    ap.add_argument("--peer", action="append", default=[], metavar="ENDPOINT",
                    help="peer mode: also link to this G^f neighbour's endpoint (repeatable)")
    flags.add_zenoh(ap, listen="one")
    flags.add_secure(ap, "this follower")
    ap.add_argument("--scheduling", choices=SCHEDULING, default="normal",
                    help="batch: this process under SCHED_BATCH (its wake-ups never preempt); pinned: that, on one "
                         "CPU (protocol.plumbing.scheduling.SCHEDULING)")
    ap.add_argument("--timeout", type=flags.seconds, default=30.0,
                    help="give up after this long with nothing from the network [s]")
    ap.add_argument("--hello-period", type=flags.seconds, default=0.02, help="join handshake repeat period [s]")
    ap.add_argument("--rerun-dir", default=None, metavar="DIR",
                    help="log this follower's internals into DIR/rerun/follower<i>.rrd (part of the run's recording)")
    ap.add_argument("--rerun-url", default=None, metavar="URL", help="stream them to a Rerun viewer at URL")
    flags.add_supervision(ap)
    return ap


def _follower_log_step(log, controller):
    """The logger's step, with the per-edge consensus errors and funnels on the steps it keeps."""
    from protocol.plumbing.rerun_log import edge_consensus

    def on_step(k, t, obs, status, counters):
        log.step(k, t, obs, status, counters, consensus=edge_consensus(controller, t) if k % log.every == 0 else None)

    return on_step


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    from agents import flight  # --link mavlink:URL: the real-time follower; --link zenoh: this one
    if flight.routes_here(argv):
        return flight.main(argv)
    argv = flight.without_zenoh_link(argv)
    args = _parser().parse_supervised(argv)
    from protocol.keys import RunKeys, parse_follower_name
    from protocol.reports import ProcessReport
    from protocol.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.scenario, duration_s=args.duration)
        i = parse_follower_name(args.follower)
        if i >= sc.team.followers:
            raise ValueError(f"--follower {args.follower}: the scenario has {sc.team.followers} followers")
        keys = RunKeys(args.run_id)
        ProcessReport.check_path(args.report)
        trust = None
        if args.secure:
            from protocol.trust import Trust

            trust = Trust.for_role(args.secure, args.follower, keys=keys, neighbors=sc.neighbors,
                                   mechanism=args.auth)
    except (ScenarioError, ValueError) as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    import zenoh

    from agents.runtime import FollowerProcess, FollowerStopped
    from protocol.plumbing.scheduling import schedule_follower
    from protocol.transport import zenoh_config

    for what in schedule_follower(args.scheduling, i):  # before zenoh.open: Zenoh's threads inherit it
        print(f"scheduling: {what} refused here, {args.follower} keeps the kernel's default", flush=True)
    try:
        cfg = zenoh_config(listen=[args.listen or "tcp/127.0.0.1:0"], connect=args.connect or (args.server + args.peer),
                           client=bool(args.connect), config_file=args.zenoh_config, gossip=not args.no_gossip,
                           trust=trust)
    except ValueError as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    with zenoh.open(cfg) as session:
        proc = FollowerProcess(sc, follower=i, session=session, keys=keys, timeout_s=args.timeout,
                               hello_period_s=args.hello_period)
        log = rec = None
        error = None
        try:
            if args.rerun_dir or args.rerun_url:
                from protocol.plumbing.rerun_log import FollowerLogger, open_recording

                rec = open_recording(args.run_id, f"follower{i + 1}", args.rerun_dir, send_properties=False,
                                     url=args.rerun_url)
                log = FollowerLogger(rec, i, sc)
            proc.open()
            print(f"up: pid {os.getpid()}, subscribed to {', '.join(proc.subscriptions)}", flush=True)
            proc.run(on_step=_follower_log_step(log, proc.controller) if log is not None else None)
            proc.wait_server_gone(args.timeout)
            print(f"done: {proc.answered} steps answered", flush=True)
            return 0
        except FollowerStopped as err:
            error = str(err)
            print(f"stopped: {err}", file=sys.stderr, flush=True)
            return 3
        except BaseException as err:
            error = f"{type(err).__name__}: {err}"
            raise
        finally:
            from protocol.wire import format_refusals

            print(format_refusals(proc.refused), flush=True)
            proc.close()
            if log is not None:
                from protocol.plumbing.rerun_log import close_recording

                log.close()
                close_recording(rec)
            if args.report:
                proc.report(error).write(args.report)


if __name__ == "__main__":
    sys.exit(main())
