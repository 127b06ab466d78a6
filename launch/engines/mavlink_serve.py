"""``corral sim-server --mavlink``: the vehicle simulator of sim_server.mavlink_vehicles as a process.

Serves every simulated follower as a PX4-like MAVLink vehicle on its own UDP port, in real time, and
records the run like every engine (summary.json, timeseries.npz in --out), with the vehicles'
counters. Exit codes: 0 done, 2 refused input, 3 the run failed.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from sim_server.mavlink_vehicles import MavlinkServer

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    from protocol.plumbing import flags

    ap = flags.Parser(prog="corral sim-server --mavlink",
                                 description="The real-time MAVLink vehicle simulator of a corral flight run.")
    ap.add_argument("--mavlink", action="store_true", help="this mode (always on here)")
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--vehicles", default=None, metavar="FILE",
                    help="the [vehicles] table (default: the scenario's, or scenarios/vehicles/<name>.toml)")
    ap.add_argument("--duration", type=flags.seconds, default=None,
                    help="wall-clock seconds to serve (default run.duration_s)")
    ap.add_argument("--seed", type=flags.seed, default=None)
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--out", type=Path, required=True, help="where summary.json and timeseries.npz go")
    ap.add_argument("--host", default="127.0.0.1", help="address the vehicles' UDP ports bind to")
    ap.add_argument("--ports", default=None, help="comma-separated UDP port per follower (overrides the table)")
    ap.add_argument("--base-port", type=int, default=None, help="follower i (1-based) on BASE + i - 1")
    ap.add_argument("--faults", default=None, metavar="FILE",
                    help="a TOML file of [[faults]] to inject (default: the scenario's own list; docs/flight.md)")
    ap.add_argument("--signing-key-file", default=None, metavar="FILE",
                    help="sign every vehicle link with the key in FILE (else each link's from the table)")
    flags.add_zenoh(ap, gossip=False)
    flags.add_supervision(ap, report=False)
    return ap


def _ports(args, vehicles, n: int) -> list[int]:
    if args.ports:
        ports = [int(p) for p in args.ports.split(",")]
        if len(ports) != n:
            raise ValueError(f"--ports: {len(ports)} ports for {n} followers")
        return ports
    if args.base_port is not None:
        return [args.base_port + i for i in range(n)]
    out = []
    for i in range(n):
        link = vehicles.link_of(i)
        if link.link == "mavlink" and link.url and link.url.split(":")[0] in ("udpout", "udpin"):
            out.append(int(link.url.rsplit(":", 1)[1]))
        else:
            out.append(14601 + i)
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_supervised(sys.argv[1:] if argv is None else argv)
    from protocol.keys import RunKeys
    from protocol.mavlink_link import SigningError, read_key_file
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.vehicles import VehiclesError, load_faults, load_vehicles

    try:
        sc = load_scenario(args.scenario)
        vehicles = load_vehicles(sc, args.vehicles)
        faults = load_faults(sc, args.faults)
        run_keys = RunKeys(args.run_id)
        n = sc.team.followers
        ports = _ports(args, vehicles, n)
        key_files = [args.signing_key_file or vehicles.link_of(i).signing_key_file for i in range(n)]
        keys_by_follower = [read_key_file(f) if f else None for f in key_files]
    except (ScenarioError, VehiclesError, SigningError, ValueError) as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    duration = sc.run.duration_s if args.duration is None else args.duration
    seed = sc.seed if args.seed is None else args.seed
    import zenoh

    from launch.analysis.metrics import Recorder
    from launch.analysis.outputs import write_outputs
    from protocol.transport import zenoh_config

    cfg = zenoh_config(listen=args.listen, connect=args.connect, client=bool(args.connect),
                       config_file=args.zenoh_config)
    rec = Recorder(sc, engine="mavlink", seed=seed, steps=int(round(duration / sc.dt)), dt=sc.dt)
    stopping = {"why": None}

    def _on_signal(signum, _frame):
        stopping["why"] = f"signal {signum}"

    signal.signal(signal.SIGTERM, _on_signal)
    error = None
    wall = 0.0
    with zenoh.open(cfg) as session:
        from protocol.keys import all_status_key
        from protocol.plumbing.status_relay import StatusBoard

        board = StatusBoard(run_keys, sc.team.followers)  # the flight followers' decimated p^d and funnels
        statuses = session.declare_subscriber(all_status_key(run_keys))
        try:
            server = MavlinkServer(sc, vehicles, seed=seed, ports=ports, host=args.host,
                                   keys_by_follower=keys_by_follower, session=session, run_keys=run_keys,
                                   faults=faults, log=lambda text: print(f"@fault {text}", flush=True))
        except OSError as err:
            print(f"refused: cannot bind the vehicle ports {ports}: {err}", file=sys.stderr)
            return 2
        try:
            server.open()
            print(f"up: pid {os.getpid()}, run {args.run_id}, seed {seed}, vehicles on UDP "
                  f"{', '.join(f'{args.host}:{p}' for p in ports)}"
                  f"{' (signed)' if any(keys_by_follower) else ''}, serving {duration:g} s", flush=True)

            def on_sample(k, t, positions, leaders, u):
                while (got := statuses.try_recv()) is not None:
                    board.take(str(got.key_expr), got.payload.to_bytes())
                rec.record(k, t, positions, leaders, estimates=board.team.estimate, statuses=board.team, accel=u)
                if k % int(round(1.0 / sc.dt)) == 0:
                    modes = " ".join(f"f{v.i + 1}:{'OFFBOARD' if v.offboard else 'hold'}{'/armed' if v.armed else ''}"
                                     f"/{v.accepted}" for v in server.vehicles)
                    print(f"@mavlink t={t:.1f} {modes}", flush=True)

            wall = server.run(duration, on_sample, lambda: stopping["why"] is not None)
        except KeyboardInterrupt:
            error = "interrupted (SIGINT)"
        except Exception as err:  # noqa: BLE001 - the partial run is saved whatever happens
            error = f"{type(err).__name__}: {err}"
        finally:
            server.close()
    configured = sc.run.control_rate_hz
    extra = {
        "scenario_file": args.scenario,
        "run_id": args.run_id,
        "mode": "mavlink",
        "control_rate_hz": configured,
        "accel_limit_mps2": vehicles.accel_limit_mps2,
        "all_offboard_at_s": server.all_offboard_at,
        "contained_after_engaged_s": (rec.contained_since - server.all_offboard_at
                                      if rec.contained_now and server.all_offboard_at is not None else None),
        "server_overruns": server.overruns,
        "vehicles": [v.report(configured) for v in server.vehicles],
        "faults": [f.report() for f in server.injected],
        "outside_hull_end_m": server.outside_hull_end(),
        "stopped_by": stopping["why"],
        "status_samples": board.heard.tolist(),
        "status_rejected": dict(board.rejected),
    }
    summary = rec.summary(wall_s=wall, counters={}, status="failed" if error else "ok", error=error, extra=extra)
    write_outputs(args.out, summary, rec.timeseries())
    if error:
        print(f"stopped: {error}", file=sys.stderr, flush=True)
        return 3
    print(f"done: {summary['steps']} periods in {wall:.1f} s, contained from {summary['contained_from_s']}, "
          f"min distance {summary['min_distance_m']:.3f} m, setpoints "
          f"{[v['setpoints_accepted'] for v in extra['vehicles']]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
