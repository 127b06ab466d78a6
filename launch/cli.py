"""The ``corral`` command line: run, reference, bench.

    corral run [--scenario PATH|NAME] [--engine processes|inprocess|team] [--seed N] [--duration S] [--out DIR]
    corral sim-server ...            (launch/engines/serve.py: the lockstep server process)
    corral agent ...                 (agents/__main__.py: one follower process)
    corral router --listen EP ...    (launch/engines/router.py: a Zenoh router, for runs across machines)
    corral secure init DIR           (launch/secure.py: a CA and every role's identity, for runs across machines)
    corral reference [same flags]
    corral bench [--duration S]
    corral report OUT                (launch/analysis/report.py)
    corral compare [SCENARIO] ...    (launch/analysis/compare.py)
    corral sweep SPEC.toml --out DIR (launch/sweep/: seeds x scenario fields, local workers or a Dask cluster)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.plumbing import flags
from launch.analysis.verdict import EXIT_CODES, verdict_lines
from protocol.plumbing.lifetime import Interrupted

# launch.run (numpy, pydantic, the engines) is imported by main, where a Ctrl-C is caught

__all__ = ["main"]


def _run_id(text: str) -> str:
    from protocol.keys import RUN_ID_PATTERN

    if not RUN_ID_PATTERN.match(text):
        raise argparse.ArgumentTypeError(f"{text!r}: use 1-64 of A-Z a-z 0-9 _ . - (it is one key-expression chunk)")
    return text


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper-tuned", help="a TOML path or a bundled name (paper, paper-tuned)")
    p.add_argument("--seed", type=flags.seed, default=None, help="overrides the scenario's seed (an integer >= 0)")
    p.add_argument("--duration", type=flags.seconds, default=None, help="overrides run.duration_s [s]")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: a fresh one under runs/)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    from launch.run import MAX_STEPS

    p.add_argument("--force", action="store_true", help=f"run more than {MAX_STEPS:.0e} control steps")


def _parser() -> argparse.ArgumentParser:
    from launch.engines.processes import TOPOLOGIES
    from launch.run import ENGINES
    from protocol.plumbing.scheduling import SCHEDULING
    from protocol.recording import RERUN_MODES

    ap = flags.Parser(prog="corral", description="Distributed containment control (Bechlioulis 2024).",
                      epilog="exit codes: 0 ok, 2 an input refused, 3 failed, 4 degraded (docs/outcomes.md)")
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="the sampled closed loop: each follower's own step code")
    _add_run_flags(run)
    run.add_argument("--engine", choices=ENGINES, default="processes",
                     help="processes: 1 sim server + N follower processes over Zenoh; inprocess: one process, "
                          "one follower at a time; team: one process, every follower in one compiled pass")
    run.add_argument("--stall-timeout", type=flags.seconds, default=2.0,
                     help="processes: a follower silent this long has stalled and the run stops [s]")
    flags.add_zenoh(run, listen="one", gossip=False)  # processes: the sim server's --listen, every process's others
    run.add_argument("--rerun", choices=RERUN_MODES, default="save",
                     help="save: OUT/recording.rrd from every process (default); spawn: a viewer; "
                          "connect: stream to --rerun-url; off")
    run.add_argument("--rerun-url", default=None, metavar="URL",
                     help="with --rerun connect: e.g. rerun+http://127.0.0.1:9876/proxy")
    run.add_argument("--no-figures", action="store_true", help="skip OUT/figures/")
    run.add_argument("--topology", choices=TOPOLOGIES, default="graph",
                     help="processes on one machine: graph (peers linked along G^f and to the server), "
                          "mesh (every pair of peers linked) or router (every process a client of a local router)")
    run.add_argument("--insecure", action="store_true",
                     help="processes: open links and no access rules (the default is secure: every process "
                          "authenticated with its own identity and confined to its keys; docs/security.md)")
    run.add_argument("--secure", default=None, metavar="DIR", dest="secure_dir",
                     help="processes: use DIR's identities (corral secure init) instead of fresh ones per run, "
                          "e.g. those an external --connect router trusts")
    run.add_argument("--auth", choices=("tls", "usrpwd"), default="tls",
                     help="processes, secure: mTLS (default) or user/password (router topologies only)")
    run.add_argument("--run-id", type=_run_id, default=None, help="processes: the run's key namespace (default: fresh)")
    run.add_argument("--scheduling", choices=SCHEDULING, default="pinned",
                     help="processes: pinned (the default: batch, and each follower held to one CPU), batch "
                          "(followers and the server's Zenoh threads under SCHED_BATCH) or normal (the kernel's "
                          "defaults); docs/performance.md")
    ref = sub.add_parser("reference", help="the continuous-time closed loop, solved to tight tolerances")
    _add_run_flags(ref)
    bench = sub.add_parser("bench", help="benchmarks that print numbers (docs/performance.md)")
    bench.add_argument("--duration", type=float, default=2.0, help="simulated seconds per measurement")
    bench.add_argument("--repeats", type=int, default=3)
    bench.add_argument("--only", action="append", default=None, metavar="SECTION",
                       help="inprocess, processes, floor, scale, rerun, security (repeatable; default: all)")
    bench.add_argument("--scale-duration", type=float, default=5.0, help="simulated seconds of the N = 20/50 runs")
    bench.add_argument("--keep", type=Path, default=None, help="keep the runs' outputs in this folder")
    return ap


# subcommands whose module owns its own argument parser: ``corral NAME ...`` -> module.main(rest)
_DELEGATED = {"report": "launch.analysis.report", "compare": "launch.analysis.compare", "sweep": "launch.sweep", "view": "launch.analysis.view", "sim-server": "launch.engines.serve",
              "agent": "agents.__main__", "router": "launch.engines.router",
              "secure": "launch.secure"}


def _launch_options(args):
    if getattr(args, "engine", None) != "processes":
        return None
    from launch.engines.processes import LaunchOptions

    return LaunchOptions(stall_timeout_s=args.stall_timeout, connect=args.connect, zenoh_config=args.zenoh_config,
                         listen=args.listen, run_id=args.run_id, topology=args.topology,
                         scheduling=args.scheduling, insecure=args.insecure, secure_dir=args.secure_dir,
                         auth=args.auth)


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(sys.argv[1:] if argv is None else list(argv))
    except KeyboardInterrupt:  # a Ctrl-C before a run's own handlers are in place (imports, a delegated command)
        print("corral: interrupted", file=sys.stderr)
        return EXIT_CODES["failed"]


def _main(argv: list[str]) -> int:
    if argv and argv[0] in _DELEGATED:
        import importlib

        return importlib.import_module(_DELEGATED[argv[0]]).main(argv[1:])
    args = _parser().parse_args(argv)
    if args.command == "bench":
        from launch.bench.sections import run_bench

        return run_bench(duration=args.duration, repeats=args.repeats, only=args.only,
                         scale_duration=args.scale_duration, keep=args.keep)
    from launch.run import execute
    from protocol.scenario import ScenarioError

    try:
        code, out, summary = execute(
            command=args.command, scenario=args.scenario, engine=getattr(args, "engine", "inprocess"),
            seed=args.seed, duration=args.duration, out=args.out, quiet=args.quiet,
            launch_options=_launch_options(args), rerun=getattr(args, "rerun", "off"),
            rerun_url=getattr(args, "rerun_url", None),
            figures=args.command == "run" and not getattr(args, "no_figures", False), force=args.force,
        )
    except ScenarioError as err:
        print(f"corral: refused: {err}", file=sys.stderr)
        return EXIT_CODES["refused"]
    except Interrupted as err:
        print(f"corral: {err} (before it started: nothing was written)", file=sys.stderr)
        return EXIT_CODES["failed"]
    except ValueError as err:
        from launch.engines.processes import OptionError

        if not isinstance(err, OptionError):
            raise
        print(f"corral: refused: {err}", file=sys.stderr)
        return EXIT_CODES["refused"]
    _end_screen(out, summary)
    return code


def _end_screen(out: Path, summary: dict) -> None:
    """What the run measured, its verdict, and where its files are."""
    if summary.get("status") == "failed":
        print(f"corral: run failed: {summary.get('error')}", file=sys.stderr)
    keys = ("engine", "seed", "duration_s", "rtf", "min_distance_m", "collisions", "contained_from_s",
            "estimate_error_tail_m", "theorem1_bound_m", "consensus_breaches", "distance_breaches",
            "velocity_breaches", "peak_accel_mps2", "finite", "security")
    for k in keys:
        v = summary.get(k)
        print(f"  {k:24s} {v:.6g}" if isinstance(v, float) else f"  {k:24s} {'null' if v is None else v}")
    for line in verdict_lines(summary):
        print(line)
    series = out / "timeseries.npz"
    if not series.exists():
        series = out / "timeseries.arrows"
    print(f"summary:   {out / 'summary.json'} (time series: {series})")
    if summary.get("recording"):
        print(f"recording: {summary['recording']}  (open: rerun {summary['recording']})")
    if summary.get("figures"):
        print(f"figures:   {out / 'figures'}/ ({len(summary['figures'])} PNG; rebuild: corral report {out})")
    for key in ("recording_error", "figures_error", "stream_error"):
        if summary.get(key):
            print(f"warning: {key.replace('_', ' ')}: {summary[key]}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
