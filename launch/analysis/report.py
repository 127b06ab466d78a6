"""``corral report OUT``: rebuild a run folder's figures and print its summary on one screen.

    corral report OUT [--no-figures] [--rrd]

Reads a finished run (timeseries.npz) and a partial one alike (timeseries.arrows: a run still
going, or killed; its summary.json is the last checkpoint). Exit codes: 0 printed (whatever the
run's own status), 2 the folder or one of its files is missing or unreadable (the message names
the file).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from launch.analysis.figures import RunFilesError, load_run, make_figures, run_constants

__all__ = ["main", "format_summary", "write_recording", "scenario_of", "run_scenario"]


def _num(v, fmt: str = ".4g", unit: str = "") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:{fmt}}{unit}"


def _verdict(ok: bool | None, yes: str, no: str) -> str:
    return "n/a" if ok is None else (yes if ok else no)


def format_summary(out: Path, summary: dict, consts: dict, figures: list[Path] | None) -> list[str]:
    """The report's lines (no trailing newlines)."""
    s = summary
    g = s.get
    two_r = consts["two_r_m"]
    mind = g("min_distance_m")
    clear = None if mind is None or not math.isfinite(two_r) else mind > two_r
    err, bound = g("estimate_error_tail_m"), g("theorem1_bound_m")
    within = None if err is None or bound is None else err <= bound
    steps, dt = g("steps"), g("dt_s")
    lines = [
        f"run          {out}",
        f"status       {g('status', 'n/a')}" + (f"  ({g('error')})" if g("error") else ""),
        f"scenario     {g('scenario', 'n/a')}   engine {g('engine', 'n/a')}   seed {g('seed', 'n/a')}",
        f"duration     {_num(g('duration_s'), '.6g', ' s')} simulated ({_num(steps, 'd')} steps of "
        f"{_num(None if dt is None else dt * 1e3, '.6g', ' ms')}) in {_num(g('wall_s'), '.3g', ' s')} wall,"
        f" RTF {_num(g('rtf'), '.3g')}",
        f"min distance {_num(mind, '.4g', ' m')} vs 2R = {_num(two_r, '.4g', ' m')}: "
        + _verdict(clear, f"clear by {_num(None if mind is None else mind - two_r, '.3g', ' m')}", "CONTACT"),
        f"collisions   {_num(g('collisions'), 'd')} samples below 2R, {_num(g('contacts', 0), 'd')} contacts seen by followers",
        "contained    " + (f"every follower inside the hull from t = {_num(g('contained_from_s'), '.4g', ' s')} to the end"
                           if g("contained_from_s") is not None else "NOT inside the hull at the end"),
        f"estimates    error {_num(err, '.4g', ' m')} (second half) vs Theorem 1 bound {_num(bound, '.4g', ' m')}: "
        + _verdict(within, "within", "ABOVE"),
        f"breaches     consensus {_num(g('consensus_breaches'), 'd')}, distance {_num(g('distance_breaches'), 'd')}, "
        f"velocity {_num(g('velocity_breaches'), 'd')}",
        f"peak accel   {_num(g('peak_accel_mps2'), '.4g', ' m/s^2')}",
        f"finite       {_verdict(g('finite'), 'yes', 'NO')}",
        f"digest       {g('trajectory_digest', 'n/a')}",
    ]
    if g("verdict"):
        from launch.analysis.verdict import verdict_lines

        lines += verdict_lines(s)
    elif g("checkpoint_pid") is not None:
        lines.append(f"verdict      none: the run did not finish (last checkpoint at t = {_num(g('duration_s'), '.6g', ' s')})")
    if figures is None:
        lines.append("figures      not rebuilt (--no-figures)")
    else:
        folder = figures[0].parent if figures else Path(out) / "figures"
        lines.append(f"figures      {folder}/: " + ", ".join(p.name for p in figures))
    return lines


def scenario_of(out: Path, summary: dict):
    """The scenario a run folder's summary names (``scenario_file``, then ``scenario``), at the run's duration."""
    from protocol.scenario import ScenarioError, load_scenario

    for key in ("scenario_file", "scenario"):
        try:
            if summary.get(key):
                return load_scenario(summary[key], duration_s=summary.get("duration_s"))
        except ScenarioError:
            continue
    raise RunFilesError(f"{out / 'summary.json'}: names no loadable scenario (the recording needs R and the rates)")


def run_scenario(out: Path):
    """:func:`scenario_of` a run folder, read from its summary.json."""
    return scenario_of(out, load_run(out)[1])


def write_recording(out: Path, ts: dict, summary: dict) -> Path:
    """OUT/recording.rrd from the run's time series (any engine): ``rerun OUT/recording.rrd``."""
    from protocol.plumbing.rerun_log import close_recording, log_timeseries, merge_recordings, open_recording

    sc = scenario_of(out, summary)
    run_id = f"{summary.get('scenario', 'run')}-{summary.get('engine', 'x')}-s{summary.get('seed', 0)}-{Path(out).name}"
    part = Path(out) / "rerun" / "timeseries.rrd"
    rec = open_recording(run_id, "timeseries", part)
    log_timeseries(rec, sc, ts)
    close_recording(rec)
    return merge_recordings([part], Path(out) / "recording.rrd")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="corral report", description="Rebuild a run's figures and summarise it.")
    ap.add_argument("out", type=Path, help="a run folder (holds summary.json and timeseries.npz)")
    ap.add_argument("--no-figures", action="store_true", help="only print the summary")
    ap.add_argument("--rrd", action="store_true", help="also write OUT/recording.rrd from the time series")
    args = ap.parse_args(argv)
    out = args.out
    try:
        ts, summary = load_run(out)
        figures = None if args.no_figures else make_figures(out)
        rrd = write_recording(out, ts, summary) if args.rrd else None
    except RunFilesError as err:
        print(f"corral report: {err}", file=sys.stderr)
        return 2
    for line in format_summary(out, summary, run_constants(summary), figures):
        print(line)
    t = ts["t"]
    source = "timeseries.npz" if (out / "timeseries.npz").exists() else "timeseries.arrows, partial"
    print(f"series       {len(t)} samples" + (f", t = {t[0]:.6g} .. {t[-1]:.6g} s" if len(t) else "") + f" ({source})")
    if rrd is not None:
        print(f"recording    {rrd}  (open with: rerun {rrd})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
