"""Run one engine on one scenario and leave its outputs: the one path ``corral run``, ``corral reference``
and ``corral bench`` share (summary.json, timeseries.npz, the merged recording, the figures)."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

from launch.analysis.metrics import write_outputs
from launch.progress import ProgressBar, StatusProgress
from protocol.scenario import ScenarioError, load_scenario

__all__ = ["execute", "ENGINES"]

ENGINES = ("processes", "inprocess")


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
        summary.update(notes)
        path = out / "summary.json"
        saved = json.loads(path.read_text())
        saved.update(notes)
        path.write_text(json.dumps(saved, indent=2) + "\n")
    return summary


def execute(*, command: str, scenario: str, engine: str = "inprocess", seed: int | None = None,
            duration: float | None = None, out: Path | None = None, quiet: bool = True,
            launch_options=None, rerun: str = "off", rerun_url: str | None = None,
            figures: bool = False) -> tuple[int, Path, dict]:
    """Run one engine on one scenario and write its outputs; returns (exit code, out dir, summary).

    ``rerun``: off | save (OUT/recording.rrd) | spawn | connect (``rerun_url``); ``figures``: OUT/figures/.
    """
    sc = load_scenario(scenario, duration_s=duration)
    seed = sc.seed if seed is None else seed
    engine_name = "reference" if command == "reference" else engine
    out = Path(out or _fresh_out(sc.name, engine_name, seed))
    out.mkdir(parents=True, exist_ok=True)
    if command == "reference":
        rerun = "off"  # the reference engine has no per-follower step to log
    url = _viewer_url(rerun, rerun_url)
    if engine_name == "processes":
        from launch.engines.processes import LaunchOptions, new_run_id, run_processes

        opt = launch_options or LaunchOptions()
        opt.run_id = opt.run_id or new_run_id(sc.name)
        opt.rerun_dir = str(out) if rerun == "save" else None
        opt.rerun_url = url
        code, summary = run_processes(sc, scenario_arg=scenario, seed=seed, duration=duration, out=out, quiet=quiet,
                                      options=opt)
        return code, out, _finish_outputs(out, summary, rerun=rerun, figures=figures)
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
    if command == "reference":
        from launch.engines.reference import run_reference

        rec, counters, wall, error = run_reference(sc, seed=seed, progress=progress)
    else:
        from launch.engines.inprocess import run_inprocess

        rec, counters, wall, error = run_inprocess(sc, seed=seed, progress=progress, logger=logger)
    bar.close()
    if logger is not None:
        from protocol.plumbing.rerun_log import close_recording

        logger.close()
        close_recording(stream)
    summary = rec.summary(wall_s=wall, counters=counters, status="failed" if error else "ok", error=error,
                          extra={"scenario_file": scenario, "run_id": run_id})
    write_outputs(out, summary, rec.timeseries())
    return (1 if error else 0), out, _finish_outputs(out, summary, rerun=rerun, figures=figures)
