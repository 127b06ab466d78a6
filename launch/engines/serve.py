"""``corral sim-server``: the lockstep sim server process, recording the run like every engine.

Wires sim_server.server.LockstepServer (the world over Zenoh) to the run's
Recorder and outputs (streamed as the run goes: launch/analysis/outputs.py), and
judges the run (launch/analysis/verdict.py: summary.json's status and verdict).
SIGINT, SIGTERM and SIGHUP stop the run with its outputs saved. Exit codes (of
this process: the run's outcome is summary.json's status): 0 served to the end,
2 refused input, 3 the run stopped (a follower died or stalled, a stop signal;
the partial outputs are saved all the same).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from protocol.plumbing import flags

__all__ = ["main", "serve"]


def _parser() -> argparse.ArgumentParser:
    from protocol.plumbing.scheduling import SCHEDULING

    ap = flags.Parser(prog="corral sim-server", description="The lockstep sim server of a corral run.")
    ap.add_argument("--scenario", default="paper-tuned")
    ap.add_argument("--duration", type=flags.seconds, default=None)
    ap.add_argument("--seed", type=flags.seed, default=None)
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--out", type=Path, required=True, help="where summary.json and timeseries.npz go")
    flags.add_zenoh(ap)
    flags.add_secure(ap, "the server")
    ap.add_argument("--scheduling", choices=SCHEDULING, default="normal",
                    help="batch or pinned: Zenoh's threads under SCHED_BATCH, the serving thread not "
                         "(protocol.plumbing.scheduling.SCHEDULING)")
    ap.add_argument("--stall-timeout", type=flags.seconds, default=2.0,
                    help="a follower with no setpoint for this long has stalled [s]")
    ap.add_argument("--startup-timeout", type=flags.seconds, default=60.0, help="all followers must join within this [s]")
    ap.add_argument("--rerun-dir", default=None, metavar="DIR", help="log ground truth into DIR/rerun/world.rrd")
    ap.add_argument("--rerun-url", default=None, metavar="URL", help="stream it to a Rerun viewer at URL")
    flags.add_supervision(ap)
    return ap


_LINES = threading.Lock()  # stdout lines come from the main thread and the heartbeat's: whole lines only


def _line(stream, text: str) -> None:
    with _LINES:
        try:
            stream.write(text + "\n")
            stream.flush()
        except OSError:  # the launcher is gone (a broken pipe): the run saves its outputs all the same
            pass


def _heartbeat(stream, period_s: float, done: threading.Event) -> None:
    """protocol.wire.HEARTBEAT every period until ``done``: from start-up to the last output written,
    so the launcher can tell a stopped or hung server (SIGSTOP, a deadlock) from a slow one."""
    from protocol import wire

    while not done.wait(period_s):
        _line(stream, wire.HEARTBEAT)


def serve(sc, *, seed: int, run_id: str, out: Path, zenoh_cfg, stall_timeout_s: float,
          startup_timeout_s: float, scenario_file: str, progress_out=None, rerun_dir=None,
          rerun_url=None, scheduling: str = "normal", report=None, stop=None,
          parent_pid: int | None = None) -> tuple[int, dict]:
    """Run the server to the end (or to a fault); write the outputs (and the end-of-run report to
    ``report``, a path); return (exit code, summary).

    ``stop``: the process's StopSignals (None: no signal stops it early). ``parent_pid``: the
    launcher's, which then gets the heartbeat on ``progress_out``.
    """
    import zenoh

    from launch.analysis.metrics import Recorder
    from launch.analysis.outputs import RunWriter
    from launch.analysis.verdict import apply_verdict
    from launch.progress import StatusProgress
    from protocol import wire
    from protocol.keys import SERVER_ROLE, RunKeys
    from protocol.plumbing.lifetime import Interrupted, parent_gone
    from protocol.plumbing.resources import peak_rss_mib
    from protocol.plumbing.scheduling import restore_serving_thread, schedule_server_threads
    from protocol.reports import ProcessReport, refusals_by_kind
    from sim_server.server import LockstepServer, RunStopped

    keys = RunKeys(run_id)
    beating = threading.Event()  # set: the heartbeat stops
    rec = Recorder(sc, engine="processes", seed=seed, steps=sc.steps, dt=sc.dt, stop=stop)
    writer = RunWriter(out, rec, extra={"scenario_file": scenario_file, "run_id": run_id, "server_pid": os.getpid()})
    progress = None
    if progress_out is not None:
        progress = StatusProgress(sc, lambda *a: _line(progress_out, wire.format_progress(*a)))

    world_log = stream = None
    if rerun_dir or rerun_url:
        from protocol.plumbing.rerun_log import WorldLogger, open_recording

        stream = open_recording(run_id, "world", rerun_dir, send_properties=True, url=rerun_url)
        world_log = WorldLogger(stream, sc)

    def on_sample(k, t, positions, leaders, statuses, u):  # statuses: the step's TeamStatus
        rec.record(k, t, positions, leaders, estimates=statuses.estimate, statuses=statuses, accel=u)
        if world_log is not None:
            world_log.step(k, t, positions, leaders, estimates=statuses.estimate)
        if progress is not None:
            progress(k, t, statuses)

    error = None
    wall = 0.0
    cpu0 = None
    refused = schedule_server_threads(scheduling)  # Zenoh's threads, started by zenoh.open, inherit it
    for what in refused:
        _line(sys.stdout, f"scheduling: {what} refused here, the server's threads keep the kernel's default")
    session = zenoh.open(zenoh_cfg)
    try:
        restore_serving_thread(scheduling, refused)
        server = LockstepServer(sc, seed=seed, session=session, keys=keys, stall_timeout_s=stall_timeout_s,
                                startup_timeout_s=startup_timeout_s, stop=stop)
        stopped = None
        rec.counters_source = server.merged_counters
        writer.extra["rejected_setpoints"] = server.stats.rejected  # counted on: each checkpoint has the count
        # for the launcher (a server started by hand has none), from here (the imports done: they hold the
        # interpreter for seconds under load) to the last output
        if progress_out is not None and parent_pid is not None:
            threading.Thread(target=_heartbeat, args=(progress_out, min(0.25, stall_timeout_s / 4), beating),
                             name="heartbeat", daemon=True).start()
        try:
            server.open()
            rec.warm()
            server.wait_for_followers()
            _line(progress_out or sys.stdout, f"all {sc.team.followers} followers joined; serving {sc.steps} steps")
            if progress is not None:
                progress.t0 = time.perf_counter()
            t0 = time.perf_counter()
            cpu0 = time.process_time()
            try:
                server.run(on_sample)
            finally:
                wall = time.perf_counter() - t0
        except (RunStopped, Interrupted) as err:
            error = str(err)
            stopped = err if isinstance(err, RunStopped) else None
        except Exception as err:  # noqa: BLE001 - whatever happens, the partial run is saved
            error = f"{type(err).__name__}: {err}"
        finally:
            server.close()
            if world_log is not None:
                from protocol.plumbing.rerun_log import close_recording

                if error:
                    world_log.event(rec.samples, rec.t_last, f"run stopped: {error}", level="ERROR")
                world_log.close()
                close_recording(stream)
    finally:
        try:
            session.close()
        except zenoh.ZError as err:  # 200 links under load can outlast Zenoh's close timeout: the run is done
            _line(sys.stderr, f"zenoh session close: {err}")
    lat = np.array(server.stats.step_wall_s) * 1e6
    extra = {
        "scenario_file": scenario_file,
        "run_id": run_id,
        "refused": {SERVER_ROLE: refusals_by_kind(server.stats.refused)},  # kind -> reason -> count
        "rejected_setpoints": dict(server.stats.rejected),
        "server_refused": wire.parse_refusals(wire.format_refusals(server.stats.refused)),
        "duplicate_run_id": bool(stopped is not None and stopped.duplicate_run),
        "flood_key": stopped.flood_key if stopped is not None else None,
        "step_latency_us": ({"p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                             "p99": float(np.percentile(lat, 99)), "max": float(lat.max())} if lat.size else None),
        "server_loop_cpu_s": time.process_time() - cpu0 if cpu0 is not None else None,
        "stage_cpu_us": server.stages.per_step_us(server.served),
    }
    if error and parent_pid is not None and parent_gone(parent_pid):
        error = f"the launcher (pid {parent_pid}) died; {error}"
    counters = server.merged_counters()
    summary = rec.summary(wall_s=wall, counters=counters, status="failed" if error else "ok",
                          error=error, extra=extra)
    writer.finish(apply_verdict(summary, sc), rec.timeseries())
    beating.set()
    if report is not None:
        ProcessReport(role=SERVER_ROLE, steps=rec.samples, peak_rss_mib=peak_rss_mib(),
                      loop_cpu_s=extra["server_loop_cpu_s"], counters=counters,
                      refused=extra["refused"][SERVER_ROLE], error=error).write(report)
    return (3 if error else 0), summary


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--mavlink" in argv:  # the real-time MAVLink vehicle face (launch/engines/mavlink_serve.py)
        from launch.engines.mavlink_serve import main as mavlink_main

        return mavlink_main(argv)
    args = _parser().parse_supervised(argv)
    from protocol.plumbing.lifetime import StopSignals

    with StopSignals() as stop:
        return _main(args, stop)


def _main(args, stop) -> int:
    from protocol.keys import RunKeys
    from protocol.reports import ProcessReport
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.transport import zenoh_config

    try:
        sc = load_scenario(args.scenario, duration_s=args.duration)
        keys = RunKeys(args.run_id)
        ProcessReport.check_path(args.report)
        trust = None
        if args.secure:
            from protocol.keys import SERVER_ROLE
            from protocol.trust import Trust

            trust = Trust.for_role(args.secure, SERVER_ROLE, keys=keys, neighbors=sc.neighbors, mechanism=args.auth)
        cfg = zenoh_config(listen=args.listen, connect=args.connect, client=bool(args.connect),
                           config_file=args.zenoh_config, gossip=not args.no_gossip, trust=trust)
    except (ScenarioError, ValueError) as err:
        print(f"refused: {err}", file=sys.stderr)
        return 2
    seed = sc.seed if args.seed is None else args.seed
    print(f"up: pid {os.getpid()}, run {args.run_id}, seed {seed}", flush=True)
    code, summary = serve(sc, seed=seed, run_id=args.run_id, out=args.out, zenoh_cfg=cfg,
                          stall_timeout_s=args.stall_timeout, startup_timeout_s=args.startup_timeout,
                          scenario_file=args.scenario, progress_out=sys.stdout, rerun_dir=args.rerun_dir,
                          rerun_url=args.rerun_url, scheduling=args.scheduling, report=args.report, stop=stop,
                          parent_pid=args.parent_pid)
    if code:
        _line(sys.stderr, f"stopped: {summary['error']}")
    else:
        _line(sys.stdout, f"done: {summary['steps']} steps, digest {summary['trajectory_digest'][:16]}, "
                          f"status {summary['status']}")
    return code


if __name__ == "__main__":
    sys.exit(main())
