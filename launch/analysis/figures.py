"""The paper's Figs. 4-8 (and the velocity funnels) from a run folder's files.

``make_figures(OUT)`` reads OUT/timeseries.npz and OUT/summary.json and writes
OUT/figures/*.png. It is a pure function of those files (and of the scenario the
summary names, for 2R): any engine, any length, NaN columns (an engine that does
not record a signal) and failed runs (fewer samples) all give every figure,
with a note where a signal is missing. docs/figures.md compares them with the paper.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["make_figures", "run_constants", "load_run", "agg_figure", "FIGURES", "RunFilesError"]

FIGURES = {
    "fig4": "fig4_snapshots.png",
    "fig5": "fig5_hull_distance.png",
    "fig6": "fig6_distance_funnels.png",
    "fig7": "fig7_min_distance.png",
    "fig8": "fig8_estimates.png",
    "velocity": "velocity_funnels.png",
}
SNAPSHOT_FRACTIONS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)
"""Fig. 4's six instants, as fractions of the recorded span (the paper does not print its instants)."""
DPI = 110


class RunFilesError(ValueError):
    """A run folder's file is missing or unreadable; the message names the file."""


def load_run(out: Path) -> tuple[dict, dict]:
    """(time series arrays, summary) of run folder ``out``; RunFilesError names a bad file.

    The series come from timeseries.npz (a finished run) or else from timeseries.arrows (a run
    still going, or one whose process was killed: launch/analysis/outputs.py).
    """
    out = Path(out)
    if not out.is_dir():
        raise RunFilesError(f"{out}: no such run folder")
    sp, tp = out / "summary.json", out / "timeseries.npz"
    try:
        summary = json.loads(sp.read_text())
    except FileNotFoundError:
        raise RunFilesError(f"{sp}: missing (not a run folder?)") from None
    except (OSError, ValueError) as err:
        raise RunFilesError(f"{sp}: not valid JSON: {err}") from None
    if not isinstance(summary, dict):
        raise RunFilesError(f"{sp}: expected a JSON object")
    try:
        with np.load(tp) as z:
            ts = {k: z[k] for k in z.files}
    except FileNotFoundError:
        from launch.analysis.outputs import STREAM, read_series_stream

        sp = out / STREAM
        if not sp.exists():
            raise RunFilesError(f"{tp}: missing (and no {STREAM})") from None
        try:
            ts, tp = read_series_stream(sp), sp
        except Exception as err:  # noqa: BLE001 - arrow and OS errors alike mean "unreadable"
            raise RunFilesError(f"{sp}: unreadable: {type(err).__name__}: {err}") from None
    except Exception as err:  # noqa: BLE001 - zip, pickle and format errors all mean "unreadable"
        raise RunFilesError(f"{tp}: unreadable: {type(err).__name__}: {err}") from None
    if "t" not in ts:
        raise RunFilesError(f"{tp}: has no 't' array")
    return ts, summary


def run_constants(summary: dict, *, radius_m: float | None = None, inradius_m: float | None = None) -> dict:
    """R, 2R and the hull's inradius for a run: the arguments, else the summary, else the scenario
    it names (``scenario_file``, then ``scenario``); NaN where none of them says."""
    sc = None
    if radius_m is None or inradius_m is None:
        from protocol.scenario import ScenarioError, load_scenario

        for key in ("scenario_file", "scenario"):
            name = summary.get(key)
            if not name:
                continue
            try:
                sc = load_scenario(name)
                break
            except (ScenarioError, OSError):
                continue
    if radius_m is None:
        radius_m = sc.team.radius_m if sc is not None else math.nan
    if inradius_m is None:
        inradius_m = summary.get("hull_inradius_m")
        if inradius_m is None:
            inradius_m = sc.hull_inradius_m if sc is not None else math.nan
    return {"radius_m": float(radius_m), "two_r_m": 2.0 * float(radius_m), "inradius_m": float(inradius_m)}


def make_figures(out: Path, *, radius_m: float | None = None, inradius_m: float | None = None,
                 snapshot_times: list[float] | None = None, dpi: int = DPI) -> list[Path]:
    """Write OUT/figures/*.png (see FIGURES); returns their paths.

    ``radius_m`` / ``inradius_m`` override what the summary and its scenario say;
    ``snapshot_times`` [s] override Fig. 4's instants; ``dpi`` sets the resolution.
    """
    out = Path(out)
    ts, summary = load_run(out)
    consts = run_constants(summary, radius_m=radius_m, inradius_m=inradius_m)
    consts["contained_from_s"] = summary.get("contained_from_s")
    d = _normalised(ts)
    title = " · ".join(str(summary[k]) for k in ("scenario", "engine") if summary.get(k)) + (
        f" · seed {summary['seed']}" if summary.get("seed") is not None else "")
    if summary.get("status") not in (None, "ok"):
        title += f" · {summary['status'].upper()}"
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, (heading, paint) in _PAINTERS.items():
        big = key in ("fig4", "fig6", "velocity")
        fig = agg_figure((10, 6.5) if big else (7.5, 4.2), dpi=dpi, layout=None if key == "fig4" else "constrained")
        fig.suptitle(f"{heading}\n{title}", fontsize=10)
        paint(fig, d, consts, snapshot_times)
        path = figdir / FIGURES[key]
        fig.savefig(path, dpi=dpi)
        paths.append(path)
    return paths


def agg_figure(size, *, dpi: int = DPI, layout: str | None = "constrained"):
    """A matplotlib Figure on its own Agg canvas: no pyplot, no global backend switch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


# ---- data -----------------------------------------------------------------------------------
def _normalised(ts: dict) -> dict:
    """Every series the figures read, with NaN where the file lacks it, shapes agreeing on T."""
    t = np.asarray(ts["t"], dtype=np.float64).reshape(-1)
    T = len(t)
    pos = ts.get("positions")
    n = pos.shape[1] if pos is not None and pos.ndim == 3 else next(
        (ts[k].shape[1] for k in ("distance_error", "estimates") if k in ts and ts[k].ndim >= 2), 0)
    lead = ts.get("leaders")
    m = lead.shape[1] if lead is not None and lead.ndim == 3 else 0
    shapes = {"t": (T,), "positions": (T, n, 3), "leaders": (T, m, 3), "centre": (T, 3), "estimates": (T, n, 3),
              "distance_error": (T, n), "distance_funnel": (T, n), "velocity_error": (T, n),
              "velocity_funnel": (T, n), "min_distance": (T,), "max_centre_distance": (T,)}
    d = {"n": n, "m": m, "T": T}
    for key, shape in shapes.items():
        a = ts.get(key)
        a = np.full(shape, np.nan) if a is None else np.asarray(a, dtype=np.float64)
        if a.shape[:1] != (T,):  # a partial file: cut or pad to the time axis
            fixed = np.full(shape, np.nan)
            k = min(T, a.shape[0]) if a.ndim else 0
            if k and a.shape[1:] == shape[1:]:
                fixed[:k] = a[:k]
            a = fixed
        d[key] = a
    if "centre" not in ts and m:
        d["centre"] = d["leaders"].mean(axis=1)
    return d


def _has(a: np.ndarray) -> bool:
    return bool(np.isfinite(a).any())


def _note(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=9, color="0.35",
            bbox={"facecolor": "white", "edgecolor": "0.7"})


def _colour(i: int):
    from matplotlib import colormaps

    return colormaps["tab10"](i % 10)


def _plot_t(ax, t, y, **kw):
    """A line, with markers when there are too few samples to draw one."""
    if len(t) < 3:
        kw.setdefault("marker", "o")
    return ax.plot(t, y, **kw)


def _hline(ax, y: float, label: str) -> None:
    if math.isfinite(y):
        ax.axhline(y, color="k", ls="--", lw=1.2, label=label)


def _finish(ax, ylabel: str, *, legend: bool = True) -> None:
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="upper right")


# ---- the figures -----------------------------------------------------------------------------
def _snapshot_indices(t: np.ndarray, times) -> list[int]:
    if not len(t):
        return []
    if times is None:
        times = [t[0] + f * (t[-1] - t[0]) for f in SNAPSHOT_FRACTIONS]
    return [int(np.argmin(np.abs(t - x))) for x in times]


def _fig4(fig, d, consts, snapshot_times) -> None:
    """Six instants: leaders (black squares) and their hull (black edges), followers (coloured
    circles, with their last second), the hull's centre (blue dot) on its path (blue)."""
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    t, P, L, C = d["t"], d["positions"], d["leaders"], d["centre"]
    idx = _snapshot_indices(t, snapshot_times)
    pts = np.concatenate([P.reshape(-1, 3), L.reshape(-1, 3)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.full(3, -1.0), np.full(3, 1.0))
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.5)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    tail = max(1, int(round(1.0 / dt))) if dt > 0 else 1
    for slot in range(6):
        ax = fig.add_subplot(2, 3, slot + 1, projection="3d")
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.tick_params(labelsize=6, pad=0)
        for axis in "xyz":
            getattr(ax, f"set_{axis}label")(f"{axis} [m]", fontsize=7, labelpad=-4)
        if slot >= len(idx):
            ax.set_title("no sample", fontsize=8)
            continue
        j = idx[slot]
        ax.set_title(f"t = {t[j]:.2f} s", fontsize=9)
        ax.plot(C[:, 0], C[:, 1], C[:, 2], color="tab:blue", lw=0.7, alpha=0.6)
        ax.scatter(*C[j], color="tab:blue", s=12)
        lj = L[j]
        for a in range(d["m"]):
            for b in range(a + 1, d["m"]):
                ax.plot(*np.stack([lj[a], lj[b]]).T, color="k", lw=1.0)
        if d["m"]:
            ax.scatter(lj[:, 0], lj[:, 1], lj[:, 2], marker="s", color="k", s=18, depthshade=False)
        for i in range(d["n"]):
            seg = P[max(0, j - tail):j + 1, i]
            ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=_colour(i), lw=0.8, alpha=0.7)
            ax.scatter(*P[j, i], color=_colour(i), s=20, depthshade=False)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", ls="", color=_colour(i), label=f"f{i + 1}") for i in range(d["n"])]
    handles += [Line2D([], [], marker="s", ls="-", color="k", label="leaders, hull"),
                Line2D([], [], marker="o", ls="-", color="tab:blue", label="hull centre, its path")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.06, top=0.88, wspace=0.05, hspace=0.15)


def _fig5(fig, d, consts, _) -> None:
    ax = fig.add_subplot()
    y = d["max_centre_distance"]
    if not _has(y) and d["m"] and d["n"]:
        y = np.linalg.norm(d["positions"] - d["centre"][:, None, :], axis=-1).max(axis=1)
    if _has(y):
        _plot_t(ax, d["t"], y, color="k", lw=1.4, label=r"$\max_i \|p_i - c\|$")
    else:
        _note(ax, "positions not recorded")
    _hline(ax, consts["inradius_m"], "hull inradius (inside below)")
    tc = consts.get("contained_from_s")
    if tc is not None:
        ax.axvline(tc, color="0.5", ls=":", lw=1.0, label=f"all inside the hull from t = {tc:.2f} s")
    _finish(ax, "distance [m]")


def _funnel_grid(fig, d, err_key: str, fun_key: str, sym: str, unit: str, *, log: bool) -> None:
    """One panel per follower: error in blue, funnel in red (the paper's colours)."""
    n = max(d["n"], 1)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    t = d["t"]
    for i in range(n):
        ax = fig.add_subplot(rows, cols, i + 1)
        e = d[err_key][:, i] if d["n"] else np.full(len(t), np.nan)
        r = d[fun_key][:, i] if d["n"] else np.full(len(t), np.nan)
        if _has(e) or _has(r):
            if log:
                e, r = np.where(e > 0, e, np.nan), np.where(r > 0, r, np.nan)
                ax.set_yscale("log")
            _plot_t(ax, t, r, color="tab:red", lw=1.2, label=rf"$\rho^{sym}_i$")
            _plot_t(ax, t, e, color="tab:blue", lw=1.0, label=rf"$e^{sym}_i$")
        else:
            _note(ax, "not recorded by this engine")
        ax.set_title(f"f{i + 1}", fontsize=9, loc="left")
        _finish(ax, f"[{unit}]", legend=i == 0)
        ax.tick_params(labelsize=7)


def _fig6(fig, d, consts, _) -> None:
    _funnel_grid(fig, d, "distance_error", "distance_funnel", "d", "m", log=False)


def _velocity(fig, d, consts, _) -> None:
    _funnel_grid(fig, d, "velocity_error", "velocity_funnel", "v", "m/s", log=True)


def _fig7(fig, d, consts, _) -> None:
    ax = fig.add_subplot()
    y = d["min_distance"]
    if not _has(y) and d["n"]:  # derive it from the positions, as launch.analysis.metrics does
        A = np.concatenate([d["positions"], d["leaders"]], axis=1)
        D = np.linalg.norm(d["positions"][:, :, None, :] - A[:, None, :, :], axis=-1)
        pairs = np.triu(np.ones(D.shape[1:], bool), k=1)
        y = D[:, pairs].min(axis=1) if pairs.any() else y
    if _has(y):
        _plot_t(ax, d["t"], y, color="k", lw=1.4, label="min centre distance (followers, leaders)")
    else:
        _note(ax, "minimum distance not recorded")
    _hline(ax, consts["two_r_m"], "2R (contact)")
    if not math.isfinite(consts["two_r_m"]):
        ax.text(0.01, 0.02, "2R unknown: scenario not loadable (pass radius_m)", transform=ax.transAxes, fontsize=8)
    ax.set_ylim(bottom=0.0)
    _finish(ax, "distance [m]")


def _fig8(fig, d, consts, _) -> None:
    ax = fig.add_subplot()
    dist = np.linalg.norm(d["estimates"] - d["centre"][:, None, :], axis=-1) if d["n"] else np.zeros((d["T"], 0))
    if _has(dist):
        for i in range(d["n"]):
            _plot_t(ax, d["t"], dist[:, i], color=_colour(i), lw=1.1, label=f"f{i + 1}")
    else:
        _note(ax, "estimates not recorded by this engine")
    _hline(ax, consts["inradius_m"], "hull inradius (inside below)")
    _finish(ax, r"$\|p^d_i - c\|$ [m]")


_PAINTERS = {
    "fig4": ("Fig. 4: the team at six instants", _fig4),
    "fig5": ("Fig. 5: maximum distance of the followers from the hull's centre", _fig5),
    "fig6": (r"Fig. 6: distance errors $e^d_i$ (blue) inside their funnels $\rho^d_i$ (red)", _fig6),
    "fig7": ("Fig. 7: minimum inter-agent distance", _fig7),
    "fig8": (r"Fig. 8: distance of each estimate $p^d_i$ from the hull's centre", _fig8),
    "velocity": (r"Velocity errors $e^v_i$ (blue) inside their funnels $\rho^v_i$ (red)", _velocity),
}
