"""``corral compare``: section 4's comparative study (Figs. 9-12) as one command.

    corral compare [SCENARIO] --out DIR [--seeds K] [--seed S] [--duration S] [--jobs J]

Runs, on the same scenario and seed(s), with the in-process engine (each follower's own step code):

* ``proposed``: eqs. (2), (7)-(10);
* ``proposed_gamma0``: the same with gamma = 0 (no funnel adaptation, eq. 9): repulsion on a fixed funnel;
* ``prescribed_time``: the baseline [15] as reconstructed in agents/baselines.py, no collision avoidance;
* ``prescribed_time_repulsive``: the same plus eq. (8), funnels fixed.

Writes DIR/compare.json (every run's metrics, and per variant the median and range over the seeds),
DIR/compare.md (the table), DIR/runs/<variant>/ (the first seed's summary.json and timeseries.npz)
and DIR/figures/ (Figs. 5-7 of the proposed scheme and 9, 11 of the baseline through
launch/analysis/figures.py; Figs. 10 and 12 drawn here). A baseline that fails is a result: its time and cause
are recorded and the run goes on (or ends early on an exception, which is recorded too).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import tomllib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.baselines import check_exponent_condition
from launch.analysis.figures import FIGURES, agg_figure, make_figures
from launch.analysis.outputs import clean_json, write_outputs
from protocol.scenario import ScenarioError, load_scenario

__all__ = ["main", "VARIANTS", "run_variant", "compare", "aggregate", "render_markdown", "DEFAULT_SINGULAR_ACCEL"]

DEFAULT_SINGULAR_ACCEL = 1.0e4
"""|u| [m/s^2] at or above which a command counts as singular (about 1000 g: no vehicle produces it)."""


@dataclass(frozen=True)
class Variant:
    name: str
    label: str
    changes: tuple[tuple[str, object], ...]


VARIANTS = (
    Variant("proposed", "proposed (eqs. 2, 7-10)", (("controller.kind", "proposed"),)),
    Variant("proposed_gamma0", "proposed, gamma = 0 (fixed funnel)",
            (("controller.kind", "proposed"), ("physical.gamma", 0.0))),
    Variant("prescribed_time", "[15] reconstructed, no repulsion", (("controller.kind", "prescribed_time"),)),
    Variant("prescribed_time_repulsive", "[15] + eq. (8), fixed funnel",
            (("controller.kind", "prescribed_time_repulsive"),)),
)
_BY_NAME = {v.name: v for v in VARIANTS}


class _Watch:
    """The engine's progress callback: when funnels were breached and commands became singular.

    From the statuses alone (what every engine carries): a baseline breach is a normalised error at
    or past funnel_ratio_max (the baselines do not recover); a proposed-scheme breach is a funnel the
    follower re-opened (the velocity funnel only shrinks otherwise; the distance funnel too when
    gamma = 0). Also keeps, at the record rate, what Figs. 10 and 12 draw.
    """

    def __init__(self, sc, *, singular_accel: float):
        self.ratio_max = sc.numerics.funnel_ratio_max
        self.baseline = sc.controller.kind != "proposed"
        self.distance_only_shrinks = sc.physical.gamma == 0.0
        self.singular_accel = singular_accel
        self.every = sc.run.decimation()
        self.first_breach = None
        self.first_singular = None
        self._prev = None
        self.series = {"t": [], "ratio": [], "coordinate_error": [], "coordinate_funnel": []}

    def __call__(self, k, t, statuses):
        prev = self._prev
        for i, s in enumerate(statuses):
            if self.first_breach is None:
                if self.baseline:
                    hit = s.distance_error >= self.ratio_max * s.distance_funnel
                else:
                    hit = prev is not None and (s.velocity_funnel > prev[i][1] or (
                        self.distance_only_shrinks and s.distance_funnel > prev[i][0]))
                if hit:
                    self.first_breach = (t, i)
            if self.first_singular is None:
                un = float(np.linalg.norm(s.command))
                if not un < self.singular_accel:
                    self.first_singular = (t, i, un)
        self._prev = [(s.distance_funnel, s.velocity_funnel) for s in statuses]
        if k % self.every == 0:
            ser = self.series
            ser["t"].append(t)
            ser["ratio"].append([s.distance_error / s.distance_funnel for s in statuses])
            if self.baseline:  # Fig. 10's coordinates (run_variant reads them for the baselines only)
                ser["coordinate_error"].append([s.coordinate_error for s in statuses])
                ser["coordinate_funnel"].append([s.coordinate_funnel for s in statuses])


def _nearest_gap(ts: dict, t: float, follower: int, two_r: float) -> float | None:
    """Surface gap [m] of ``follower`` to its nearest agent at the recorded sample nearest t."""
    times = ts["t"]
    if not len(times):
        return None
    k = int(np.argmin(np.abs(times - t)))
    p = ts["positions"][k]
    others = np.vstack([np.delete(p, follower, axis=0), ts["leaders"][k]])
    gap = float(np.linalg.norm(others - p[follower], axis=1).min()) - two_r
    return gap if math.isfinite(gap) else None


def _event(ts, when, two_r):
    if when is None:
        return None
    t, i = when
    return {"t_s": float(t), "follower": i + 1, "gap_m": _nearest_gap(ts, t, i, two_r)}


def run_variant(scenario, variant: str, *, seed: int, singular_accel: float = DEFAULT_SINGULAR_ACCEL,
                out: Path | None = None) -> tuple[dict, dict]:
    """Run one variant on one seed; returns (metrics, series for the figures). ``out``: keep the run folder."""
    from launch.engines.inprocess import run_inprocess

    v = _BY_NAME[variant]
    sc = scenario.replace(**dict(v.changes))
    watch = _Watch(sc, singular_accel=singular_accel)
    rec, counters, wall, error = run_inprocess(sc, seed=seed, progress=watch)
    s = rec.summary(wall_s=wall, counters=counters, status="failed" if error else "ok", error=error,
                    extra={"scenario_file": scenario.name, "controller": sc.controller.kind,
                           "gamma": sc.physical.gamma, "variant": variant})
    ts = rec.timeseries()
    if out is not None:
        write_outputs(out, s, ts)
    two_r = 2.0 * sc.team.radius_m
    t = ts["t"]
    md = ts["min_distance"]
    hit = np.flatnonzero(~(md >= two_r))
    tail = t >= 0.5 * s["duration_s"]
    spread = centre_tail = None
    if tail.any():
        P = ts["positions"][tail]
        radius = np.linalg.norm(P - P.mean(axis=1, keepdims=True), axis=2).max(axis=1)
        spread = float(radius.mean()) if np.isfinite(radius).all() else None
        c = ts["max_centre_distance"][tail]
        centre_tail = float(c.max()) if np.isfinite(c).all() else None
    causes = []  # (t, follower or None, cause)
    if watch.first_breach is not None and watch.baseline:
        causes.append((*watch.first_breach, "funnel breach: barrier singular, no recovery"))
    if watch.first_singular is not None:
        causes.append((*watch.first_singular[:2], f"singular command: |u| >= {singular_accel:g} m/s^2"))
    if error:
        causes.append((s["duration_s"], None, f"run ended: {error}"))
    failure = None
    if causes:
        t_f, i_f, cause = min(causes, key=lambda c: c[0])
        failure = {"t_s": float(t_f), "follower": None if i_f is None else i_f + 1,
                   "gap_m": None if i_f is None else _nearest_gap(ts, t_f, i_f, two_r), "cause": cause}
    elif s["nonfinite_commands"]:
        failure = {"t_s": None, "follower": None, "gap_m": None,
                   "cause": f"{s['nonfinite_commands']} non-finite commands (sent as zero)"}
    metrics = {
        "variant": variant, "label": v.label, "seed": seed, "controller": sc.controller.kind,
        "gamma": sc.physical.gamma, "duration_s": s["duration_s"], "failed": failure is not None,
        "failure": failure, "first_breach": _event(ts, watch.first_breach, two_r),
        "min_distance_m": s["min_distance_m"], "collisions": s["collisions"],
        "first_collision_s": float(t[hit[0]]) if len(hit) else None,
        "contained_from_s": s["contained_from_s"], "spread_m": spread, "centre_distance_tail_m": centre_tail,
        "peak_accel_mps2": s["peak_accel_mps2"], "distance_breaches": s["distance_breaches"],
        "velocity_breaches": s["velocity_breaches"], "consensus_breaches": s["consensus_breaches"],
        "contacts": s["contacts"], "nonfinite_commands": s["nonfinite_commands"],
        "worst_distance_ratio": s.get("worst_distance_ratio"), "error": error, "wall_s": wall,
    }
    w = watch.series
    series = {"t": np.asarray(w["t"]), "ratio": np.asarray(w["ratio"], dtype=float),
              "min_distance": md, "accel_norm": ts["accel_norm"], "record_t": t}
    if watch.baseline:
        series["coordinate_error"] = np.asarray(w["coordinate_error"], dtype=float)
        series["coordinate_funnel"] = np.asarray(w["coordinate_funnel"], dtype=float)
    return metrics, series


def _run_job(args):
    scenario, variant, seed, singular_accel, out = args
    return run_variant(scenario, variant, seed=seed, singular_accel=singular_accel, out=out)


# ---- aggregation and table ---------------------------------------------------------------------
_ROWS = (
    ("min distance [m] (2R = {two_r:g})", "min_distance_m"),
    ("samples in collision (< 2R)", "collisions"),
    ("first collision [s]", "first_collision_s"),
    ("contained from [s] (to the end)", "contained_from_s"),
    ("steady-state spread [m]", "spread_m"),
    ("steady-state max distance from the hull centre [m]", "centre_distance_tail_m"),
    ("peak abs(u) [m/s^2]", "peak_accel_mps2"),
    ("distance/funnel breach samples", "distance_breaches"),
    ("velocity funnel breaches", "velocity_breaches"),
    ("consensus funnel breaches", "consensus_breaches"),
    ("contacts (gap below the floor)", "contacts"),
    ("non-finite commands", "nonfinite_commands"),
)
_NUMERIC = tuple(key for _, key in _ROWS)
"""The metrics aggregated over the seeds: the table's rows."""


def _stat(values: list) -> dict:
    vals = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    out = {"n": len(vals), "of": len(values)}
    if vals:
        out.update(median=statistics.median(vals), min=min(vals), max=max(vals))
    return out


def aggregate(runs: list[dict]) -> dict:
    """Per variant: median and range of every metric over the seeds, and how many runs failed/collided."""
    out = {}
    for v in VARIANTS:
        rs = [r for r in runs if r["variant"] == v.name]
        if not rs:
            continue
        agg = {k: _stat([r[k] for r in rs]) for k in _NUMERIC}
        agg["runs"] = len(rs)
        agg["failed_runs"] = sum(r["failed"] for r in rs)
        agg["collided_runs"] = sum(r["collisions"] > 0 for r in rs)
        agg["breached_runs"] = sum(r["first_breach"] is not None for r in rs)
        agg["failure_t_s"] = _stat([r["failure"]["t_s"] for r in rs if r["failure"]])
        agg["causes"] = sorted({r["failure"]["cause"] for r in rs if r["failure"]})
        out[v.name] = agg
    return out


def _fmt(x, digits=3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "-"
        if x.is_integer() and abs(x) < 1e9:
            return str(int(x))
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.3g}"
    return str(x)


def _cell(st: dict, digits=3) -> str:
    if not st.get("n"):
        return "-" if st.get("of", 0) <= 1 else f"- (0/{st['of']})"
    if st["of"] == 1:
        return _fmt(st["median"], digits)
    missing = "" if st["n"] == st["of"] else f" ({st['n']}/{st['of']})"
    return f"{_fmt(st['median'], digits)} [{_fmt(st['min'], digits)}, {_fmt(st['max'], digits)}]{missing}"


def render_markdown(result: dict) -> str:
    """compare.md: the table (median [min, max] over the seeds when there are several)."""
    meta = result["meta"]
    agg = result["aggregate"]
    names = [v.name for v in VARIANTS if v.name in agg]
    labels = [_BY_NAME[n].label for n in names]
    seeds = meta["seeds"]
    lines = [
        f"# Comparison: proposed scheme vs the prescribed-time baseline [15] ({meta['scenario']})", "",
        f"Regenerate: `{meta['command']}`", "",
        f"Scenario `{meta['scenario']}`, {len(seeds)} seed(s) {seeds[0]}..{seeds[-1]}, {meta['duration_s']:g} s each, "
        f"in-process engine at {meta['control_rate_hz']:g} Hz. "
        + ("Cells: median [min, max] over the seeds; (n/K) where only n of K runs have the value. " if len(seeds) > 1
           else "")
        + f"A command with abs(u) >= {meta['singular_accel_mps2']:g} m/s^2 counts as singular. Baseline: "
        f"agents/baselines.py, docs/comparison.md (what is reconstructed).", "",
        "| | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(names),
    ]
    for title, key in _ROWS:
        lines.append(f"| {title.format(two_r=meta['two_r_m'])} | " + " | ".join(_cell(agg[n][key]) for n in names) + " |")
    lines.append("| runs that collided | " + " | ".join(f"{agg[n]['collided_runs']}/{agg[n]['runs']}" for n in names) + " |")
    lines.append("| runs with a funnel breach | " + " | ".join(f"{agg[n]['breached_runs']}/{agg[n]['runs']}" for n in names) + " |")
    lines.append("| runs singular or failed | " + " | ".join(f"{agg[n]['failed_runs']}/{agg[n]['runs']}" for n in names) + " |")
    lines.append("| failed at [s] | " + " | ".join(_cell(agg[n]["failure_t_s"]) for n in names) + " |")
    lines += ["", "Failures and first breaches, per run (gap: the follower's surface gap to its nearest agent "
              "at that instant):", ""]
    for r in result["runs"]:
        bits = []
        if r["failure"]:
            f = r["failure"]
            where = f" (follower {f['follower']}, gap {_fmt(f['gap_m'])} m)" if f.get("follower") else ""
            bits.append(f"failed at {_fmt(f['t_s'], 4)} s: {f['cause']}{where}")
        if r["first_breach"] and not (r["failure"] and r["failure"]["cause"].startswith("funnel breach")):
            b = r["first_breach"]
            bits.append(f"first funnel breach (recovered) at {_fmt(b['t_s'], 4)} s, follower {b['follower']}, "
                        f"gap {_fmt(b['gap_m'])} m")
        if bits:
            lines.append(f"- `{r['variant']}` seed {r['seed']}: " + "; ".join(bits))
    lines += ["", "Steady-state spread: the followers' largest distance from their own centroid, averaged over "
              "the second half of the run; max distance from the hull centre: its largest value over the second "
              "half (Figs. 5 and 9; the hull's inradius is "
              f"{meta['inradius_m']:.3g} m). Contained from: the time since when every follower is inside the "
              "leaders' hull, if they are at the end.", ""]
    ex = meta.get("exponents")
    if ex:
        lines += [f"Exponent condition of the baseline on this graph (agents/baselines.py): modes sigma = "
                  f"{', '.join(f'{x:.3f}' for x in ex['sigma'])}; needs c2 > {ex['c2_min']:.3g} "
                  f"(has {meta['controller']['c2']:g}); smallest Re r = {ex['min_real_exponent']:.3g} > 2 at the "
                  f"steady funnel (u ~ (T - t)^(r - 2) as t -> T without the cap phi_max = "
                  f"{meta['controller']['phi_max']:g} 1/s).", ""]
    return "\n".join(lines)


# ---- figures ----------------------------------------------------------------------------------
def _fig10(path: Path, series: dict, title: str) -> None:
    """Fig. 10: the baseline's x-coordinate containment errors (blue) inside +-rho (red), per follower."""
    t, e, r = series["t"], series["coordinate_error"][:, :, 0], series["coordinate_funnel"][:, :, 0]
    n = e.shape[1]
    fig = agg_figure((10, 6.5))
    fig.suptitle(f"Fig. 10: x-coordinate errors $e^x_i$ (blue) inside $\\pm\\rho^x_i$ (red)\n{title}", fontsize=10)
    for i in range(n):
        ax = fig.add_subplot(math.ceil(n / 2), 2, i + 1)
        ax.plot(t, r[:, i], color="tab:red", lw=1.1)
        ax.plot(t, -r[:, i], color="tab:red", lw=1.1)
        ax.plot(t, e[:, i], color="tab:blue", lw=1.0)
        ax.set_yscale("symlog", linthresh=0.01)
        ax.set_title(f"f{i + 1}", fontsize=9, loc="left")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    fig.savefig(path)


def _fig12(path: Path, results: dict, consts: dict, title: str) -> None:
    """Fig. 12: repulsion on a fixed funnel: min distance, worst e/rho, |u|; failures marked."""
    fig = agg_figure((8, 8))
    fig.suptitle(f"Fig. 12: repulsion on a fixed funnel\n{title}", fontsize=10)
    axes = [fig.add_subplot(3, 1, k + 1) for k in range(3)]
    colours = {"prescribed_time_repulsive": "tab:red", "proposed_gamma0": "tab:orange", "proposed": "tab:green"}
    for name, colour in colours.items():
        if name not in results:
            continue
        m, s = results[name]
        lab = _BY_NAME[name].label
        axes[0].plot(s["record_t"], s["min_distance"], color=colour, lw=1.1, label=lab)
        axes[1].plot(s["t"], np.nanmax(s["ratio"], axis=1), color=colour, lw=1.0, label=lab)
        axes[2].plot(s["record_t"], np.nanmax(s["accel_norm"], axis=1), color=colour, lw=1.0, label=lab)
        for ev in (m["failure"], m["first_breach"]):
            if ev and ev.get("t_s") is not None:
                for ax in axes:
                    ax.axvline(ev["t_s"], color=colour, ls=":", lw=1.0)
    axes[0].axhline(consts["two_r_m"], color="k", ls="--", lw=1.0, label="2R")
    axes[0].axhline(consts["detection_radius_m"], color="0.5", ls="--", lw=1.0, label="d_r")
    axes[0].set_ylabel("min distance [m]")
    axes[0].set_ylim(bottom=0.0)
    axes[1].axhline(1.0, color="k", ls="--", lw=1.0, label="the funnel")
    axes[1].set_ylabel(r"max$_i$ $e_i/\rho_i$")
    axes[1].set_yscale("log")
    axes[2].set_ylabel(r"max$_i$ $|u_i|$ [m/s$^2$]")
    axes[2].set_yscale("log")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=7, loc="upper right")
    fig.savefig(path)


def _figures(out: Path, results: dict, consts: dict, title: str) -> list[str]:
    """Figs. 5-7 (proposed) and 9, 11 (baseline) via launch/analysis/figures.py, Figs. 10 and 12 here."""
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    made = []
    copies = {"proposed": {"fig5": "fig05", "fig6": "fig06", "fig7": "fig07"},
              "prescribed_time": {"fig5": "fig09", "fig7": "fig11"}}
    for name, wanted in copies.items():
        run_dir = out / "runs" / name
        if not run_dir.is_dir():
            continue
        make_figures(run_dir, radius_m=consts["radius_m"], inradius_m=consts["inradius_m"])
        for key, number in wanted.items():
            src = run_dir / "figures" / FIGURES[key]
            dst = figdir / f"{number}_{name}_{FIGURES[key].split('_', 1)[1]}"
            shutil.copyfile(src, dst)
            made.append(dst.name)
    if "prescribed_time" in results:
        _fig10(figdir / "fig10_prescribed_time_x_errors.png", results["prescribed_time"][1], title)
        made.append("fig10_prescribed_time_x_errors.png")
    _fig12(figdir / "fig12_fixed_funnel_repulsion.png", results, consts, title)
    made.append("fig12_fixed_funnel_repulsion.png")
    return sorted(made)


# ---- driver -----------------------------------------------------------------------------------
def compare(scenario, *, seeds: list[int], out: Path, variants: list[str] | None = None,
            singular_accel: float = DEFAULT_SINGULAR_ACCEL, jobs: int = 1, figures: bool = True,
            command: str = "corral compare") -> dict:
    """Run every variant on every seed; write compare.json, compare.md, runs/ and figures/. Returns the result."""
    exponents = check_exponent_condition(scenario)  # refuse a baseline the graph cannot bound before any run
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = variants or [v.name for v in VARIANTS]
    jobs_args = [(scenario, name, seed, singular_accel, out / "runs" / name if seed == seeds[0] else None)
                 for seed in seeds for name in names]
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            done = list(pool.map(_run_job, jobs_args))
    else:
        done = [_run_job(a) for a in jobs_args]
    runs = [m for m, _ in done]
    first = {m["variant"]: (m, s) for m, s in done if m["seed"] == seeds[0]}
    consts = {"radius_m": scenario.team.radius_m, "two_r_m": 2.0 * scenario.team.radius_m,
              "detection_radius_m": scenario.sensing.detection_radius_m,
              "inradius_m": scenario.hull_inradius_m}
    result = {
        "meta": {"command": command, "scenario": scenario.name, "seeds": list(seeds),
                 "duration_s": scenario.run.duration_s, "control_rate_hz": scenario.run.control_rate_hz,
                 "singular_accel_mps2": singular_accel, "two_r_m": consts["two_r_m"],
                 "inradius_m": consts["inradius_m"], "controller": scenario.controller.model_dump(by_alias=True),
                 "exponents": exponents},
        "runs": runs,
        "aggregate": aggregate(runs),
    }
    if figures:
        result["figures"] = _figures(out, first, consts, f"{scenario.name} · seed {seeds[0]}")
    (out / "compare.json").write_text(json.dumps(clean_json(result), indent=2) + "\n")
    (out / "compare.md").write_text(render_markdown(result))
    return result


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="corral compare", description=__doc__.split("\n")[0])
    ap.add_argument("scenario", nargs="?", default="paper-tuned", help="a TOML path or a bundled name")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--seeds", type=int, default=1, help="K seeds: S, S+1, ..., S+K-1 (median and range)")
    ap.add_argument("--seed", type=int, default=None, help="first seed S (default: the scenario's)")
    ap.add_argument("--duration", type=float, default=None, help="overrides run.duration_s [s]")
    ap.add_argument("--variants", nargs="+", choices=[v.name for v in VARIANTS], default=None)
    ap.add_argument("--singular-accel", type=float, default=DEFAULT_SINGULAR_ACCEL,
                    help="abs(u) [m/s^2] from which a command counts as singular")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a scenario change for every variant, e.g. controller.phi_max=inf (TOML value)")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    ap.add_argument("--no-figures", action="store_true")
    return ap


def _setting(text: str) -> tuple[str, object]:
    """"a.b=VALUE" -> ("a.b", VALUE as TOML reads it, else the text)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ScenarioError(f"--set {text!r}: expected FIELD=VALUE")
    try:
        return key.strip(), tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    if args.seeds < 1 or args.jobs < 1:
        print("corral compare: --seeds and --jobs must be at least 1", file=sys.stderr)
        return 2
    try:
        sc = load_scenario(args.scenario)
        changes = dict(_setting(x) for x in args.set)
        if args.duration is not None:
            changes["run.duration_s"] = args.duration
        if changes:
            sc = sc.replace(**changes)
        first = sc.seed if args.seed is None else args.seed
        result = compare(sc, seeds=list(range(first, first + args.seeds)), out=args.out, variants=args.variants,
                         singular_accel=args.singular_accel, jobs=args.jobs, figures=not args.no_figures,
                         command="corral compare " + " ".join(argv))
    except ScenarioError as err:  # a field or --set refused, or a baseline the graph refuses (the exponent condition)
        print(f"corral compare: scenario refused: {err}", file=sys.stderr)
        return 2
    print((args.out / "compare.md").read_text())
    print(f"outputs: {args.out}/compare.json, compare.md, runs/, figures/ ({len(result.get('figures', []))} figures)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
