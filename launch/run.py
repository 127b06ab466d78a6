"""Run one engine on one scenario and leave its outputs: the one path ``corral run``, ``corral reference``
and ``corral bench`` share (summary.json with its verdict, the streamed and the finished time series,
the merged recording, the figures).

Every input is checked before anything runs or is written (:func:`check_run`); a refusal is a
ScenarioError naming the field or flag. From then on stop signals (SIGINT, SIGTERM, SIGHUP, once or
more) end the run with its outputs saved (docs/outcomes.md).
"""

from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

from launch.analysis.verdict import apply_verdict, exit_code
from launch.progress import ProgressBar, StatusProgress
from protocol.plumbing.lifetime import StopSignals
from protocol.scenario import ScenarioError, load_scenario

__all__ = ["execute", "check_run", "ENGINES", "MAX_STEPS"]

ENGINES = ("processes", "inprocess", "team")

MAX_STEPS = 10_000_000
"""Control steps a run may take without ``force``: about 25 min in-process and 3 h with processes at
1 kHz on 2 cores (docs/performance.md); past that a slip (run.control_rate_hz = 1e9) is likelier
than intent."""


def check_run(sc, *, seed: int, out: Path | None, force: bool = False) -> None:
    """Refuse, before anything runs, what would fail later: a negative seed, an absurd step count
    (unless ``force``), followers that cannot be placed, an ``out`` that cannot be a folder."""
    if seed < 0:
        raise ScenarioError(f"--seed: {seed} is not a seed (an integer >= 0)")
    if sc.steps > MAX_STEPS and not force:
        raise ScenarioError(f"run.duration_s x run.control_rate_hz: {sc.run.duration_s:g} s at "
                            f"{sc.run.control_rate_hz:g} Hz is {sc.steps:.3g} steps, over {MAX_STEPS:.0e} "
                            "(pass --force to run it anyway)")
    from sim_server.world import World

    try:
        World(sc, seed)  # places the followers: a start that cannot be placed is refused here, by its field
    except ValueError as err:
        raise ScenarioError(str(err)) from None
    if out is not None and out.exists() and not out.is_dir():
        raise ScenarioError(f"--out {out}: exists and is not a folder")


def _fresh_out(scenario: str, engine: str, seed: int) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}-{scenario}-{engine}-s{seed}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


def _viewer_url(mode: str, url: str | None) -> str | None:
    """The gRPC URL every process streams to: given (connect), or a viewer we start (spawn)."""
    if mode == "connect":
        if not url:
            raise ScenarioError("--rerun connect needs --rerun-url URL")
        return url
    if mode == "spawn":
        import subprocess

        from protocol.plumbing.rerun_log import rerun_binary
        from protocol.plumbing.ports import free_loopback_endpoint

        port = int(free_loopback_endpoint().rsplit(":", 1)[1])
        # the viewer is the user's: its own session, left running after the run
        subprocess.Popen([str(rerun_binary()), "--bind", "127.0.0.1", "--port", str(port)],
                         start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return f"rerun+http://127.0.0.1:{port}/proxy"
    return None


def _finish_outputs(out: Path, summary: dict, *, rerun: str, figures: bool) -> dict:
    """Merge the recording's parts and draw the figures; a failure here is reported, never loses the run."""
    import json

    notes = {}
    if rerun == "save":
        from protocol.plumbing.rerun_log import merge_recordings

        parts = sorted((out / "rerun").glob("*.rrd"))
        try:
            merge_recordings(parts, out / "recording.rrd")
            notes["recording"] = str(out / "recording.rrd")
            for part in parts:  # merged: one file, as `rerun OUT/recording.rrd` expects
                part.unlink()
            (out / "rerun").rmdir()
        except (OSError, RuntimeError) as err:
            notes["recording_error"] = str(err)
    if figures:
        try:
            from launch.analysis.figures import make_figures

            notes["figures"] = [str(p) for p in make_figures(out)]
        except Exception as err:  # noqa: BLE001 - figures are a view of the outputs, not the outputs
            notes["figures_error"] = f"{type(err).__name__}: {err}"
    if notes:
        from launch.analysis.outputs import write_json_atomic

        summary.update(notes)
        path = out / "summary.json"
        saved = json.loads(path.read_text())
        saved.update(notes)
        write_json_atomic(path, saved)
    return summary


def execute(*, command: str, scenario: str, engine: str = "inprocess", seed: int | None = None,
            duration: float | None = None, out: Path | None = None, quiet: bool = True,
            launch_options=None, rerun: str = "off", rerun_url: str | None = None,
            figures: bool = False, force: bool = False) -> tuple[int, Path, dict]:
    """Run one engine on one scenario and write its outputs; returns (exit code, out dir, summary).

    ``rerun``: off | save (OUT/recording.rrd) | spawn | connect (``rerun_url``); ``figures``: OUT/figures/;
    ``force``: run past MAX_STEPS. The exit code is the verdict's (launch.analysis.verdict.EXIT_CODES).
    Raises ScenarioError for a refused input (nothing written) and Interrupted for a stop signal
    before the run started.
    """
    with StopSignals() as stop:
        sc = load_scenario(scenario, duration_s=duration)
        seed = sc.seed if seed is None else seed
        check_run(sc, seed=seed, out=Path(out) if out else None, force=force)
        engine_name = "reference" if command == "reference" else engine
        if engine_name == "team":
            from launch.engines.team import check_team

            check_team(sc)
        out = Path(out or _fresh_out(sc.name, engine_name, seed))
        if command == "reference":
            rerun = "off"  # the reference engine has no per-follower step to log
        url = _viewer_url(rerun, rerun_url)
        if stop.received:
            stop.raise_at(0.0)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ScenarioError(f"--out {out}: cannot make this folder: {err.strerror}") from None
        from launch.bench.teams import write_scenario

        write_scenario(sc, out / "scenario.toml")  # resolved: generated graphs and derived gains as run
        for warning in sc.warnings:
            print(f"corral: warning: {warning}", file=sys.stderr)
        if engine_name == "processes":
            from launch.engines.processes import LaunchOptions, new_run_id, run_processes

            opt = launch_options or LaunchOptions()
            opt.run_id = opt.run_id or new_run_id(sc.name)
            opt.rerun_dir = str(out) if rerun == "save" else None
            opt.rerun_url = url
            code, summary = run_processes(sc, scenario_arg=scenario, seed=seed, duration=duration, out=out,
                                          quiet=quiet, options=opt, stop=stop)
        else:
            summary = _run_here(sc, command=command, engine=engine_name, scenario=scenario, seed=seed, out=out,
                                quiet=quiet, rerun=rerun, url=url, stop=stop)
            code = exit_code(summary["status"])
        # a second stop signal: the data is saved, leave the figures (corral report OUT draws them)
        return code, out, _finish_outputs(out, summary, rerun=rerun, figures=figures and len(stop.received) < 2)


def _run_here(sc, *, command: str, engine: str, scenario: str, seed: int, out: Path, quiet: bool, rerun: str, url,
              stop: StopSignals) -> dict:
    """The in-process, team or reference engine in this process, its outputs streamed to ``out``; the summary."""
    from launch.analysis.metrics import Recorder
    from launch.analysis.outputs import RunWriter

    bar = ProgressBar(sc.run.duration_s, quiet)
    progress = None if bar.quiet else StatusProgress(sc, bar.update)  # nothing to draw: no per-step tracking
    logger = stream = None
    run_id = out.name
    if rerun != "off" and command != "reference":
        from launch.engines.processes import new_run_id
        from protocol.plumbing.rerun_log import RunLogger, open_recording

        run_id = new_run_id(sc.name)
        stream = open_recording(run_id, "inprocess", out if rerun == "save" else None, url=url)
        logger = RunLogger(stream, sc)
    rec = Recorder(sc, engine=engine, seed=seed, steps=sc.steps, dt=sc.dt, stop=stop)
    extra = {"scenario_file": scenario, "run_id": run_id}
    writer = RunWriter(out, rec, extra=extra)
    if command == "reference":
        from launch.engines.reference import run_reference

        rec, counters, wall, error = run_reference(sc, seed=seed, progress=progress, recorder=rec)
    else:
        from launch.engines.inprocess import run_inprocess
        from launch.engines.team import run_team

        run = run_team if engine == "team" else run_inprocess
        rec, counters, wall, error = run(sc, seed=seed, progress=progress, logger=logger, recorder=rec)
    bar.close()
    if logger is not None:
        from protocol.plumbing.rerun_log import close_recording

        logger.close()
        close_recording(stream)
    summary = rec.summary(wall_s=wall, counters=counters, status="failed" if error else "ok", error=error,
                          extra=extra)
    writer.finish(apply_verdict(summary, sc), rec.timeseries())
    return summary
