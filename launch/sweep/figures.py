"""A sweep's views, from its table's rows: ``OUT/sweep.md`` (the cells grouped by the heatmap's axes)
and the figures (matplotlib's Agg canvas, as launch/analysis/figures.py):

- ``distributions.png``: containment time, min distance and peak |u| over the cells that ran;
- ``breaches.png``: per (row value, column value) of two swept fields, the share of the cells that
  breached: a collision (a centre distance at or below 2R) or any funnel breach (consensus, distance,
  velocity), each square annotated k/n; refused cells are counted apart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from launch.analysis.figures import agg_figure

__all__ = ["sweep_figures", "sweep_markdown", "heatmap_axes", "breached"]

_RAN = ("ok", "degraded", "failed")


def breached(r: dict) -> bool:
    """A collision or any funnel breach in this cell's run."""
    keys = ("collisions", "consensus_breaches", "distance_breaches", "velocity_breaches")
    return any((r.get(k) or 0) > 0 for k in keys)


def _values(rows: list[dict], key: str) -> np.ndarray:
    v = np.array([r.get(key) for r in rows if r.get(key) is not None], dtype=float)
    return v[np.isfinite(v)]


def _hist(ax, v: np.ndarray, *, log: bool = False) -> None:
    if not v.size:
        ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
        return
    if log and v.min() > 0 and v.max() > 10 * v.min():
        bins = np.geomspace(v.min(), v.max(), 21)
        ax.set_xscale("log")
    else:
        bins = 20
    from matplotlib.ticker import MaxNLocator

    ax.hist(v, bins=bins, color="tab:blue", alpha=0.8)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("cells")
    ax.grid(alpha=0.3)


def _distributions(path: Path, rows: list[dict], title: str, two_r: float | None) -> None:
    ran = [r for r in rows if r["status"] in _RAN]
    fig = agg_figure((7.5, 7.5))
    fig.suptitle(f"{title}: {len(ran)} cells run", fontsize=10)
    axes = [fig.add_subplot(3, 1, k + 1) for k in range(3)]
    never = sum(r.get("contained_from_s") is None for r in ran)
    _hist(axes[0], _values(ran, "contained_from_s"))
    axes[0].set_xlabel(f"contained from [s] ({never} of {len(ran)} never contained)")
    _hist(axes[1], _values(ran, "min_distance_m"))
    if two_r is not None:
        axes[1].axvline(two_r, color="tab:red", ls="--", lw=1.0, label=f"2R = {two_r:g} m")
        axes[1].legend(fontsize=8)
    axes[1].set_xlabel("min centre distance [m]")
    _hist(axes[2], _values(ran, "peak_accel_mps2"), log=True)
    axes[2].set_xlabel(r"peak $|u|$ [m/s$^2$]")
    fig.savefig(path)


def _label(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _breaches(path: Path, rows: list[dict], title: str, y: str, x: str) -> None:
    ys = list(dict.fromkeys(r.get(y) for r in rows))
    xs = list(dict.fromkeys(r.get(x) for r in rows))
    share = np.full((len(ys), len(xs)), np.nan)
    fig = agg_figure((max(6.0, 2.0 + 0.9 * len(xs)), max(3.0, 1.2 + 0.5 * len(ys))))
    ax = fig.add_subplot(1, 1, 1)
    for i, yv in enumerate(ys):
        for j, xv in enumerate(xs):
            group = [r for r in rows if r.get(y) == yv and r.get(x) == xv]
            ran = [r for r in group if r["status"] in _RAN]
            hit = sum(breached(r) for r in ran)
            refused = sum(r["status"] == "refused" for r in group)
            if ran:
                share[i, j] = hit / len(ran)
            text = f"{hit}/{len(ran)}" if ran else "-"
            if refused:
                text += f"\n{refused} refused"
            dark = ran and share[i, j] > 0.5
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color="white" if dark else "black")
    im = ax.imshow(share, cmap="Reds", vmin=0.0, vmax=1.0, aspect="auto")
    fig.colorbar(im, ax=ax, label="share of cells breached")
    ax.set_xticks(range(len(xs)), [_label(v) for v in xs], fontsize=8)
    ax.set_yticks(range(len(ys)), [_label(v) for v in ys], fontsize=8)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(f"{title}\ncells with a collision or a funnel breach", fontsize=9)
    fig.savefig(path)


def heatmap_axes(spec) -> list[str]:
    """The SPEC's ``heatmap`` axes, else its first two swept fields, else its one field and the seed."""
    return [spec.heatmap.rows, spec.heatmap.columns] if spec.heatmap else (spec.fields + ["seed"])[:2]


def _fmt(v, spec: str = ".3g") -> str:
    return "-" if v is None else f"{v:{spec}}"


def sweep_markdown(rows: list[dict], spec, base, *, command: str) -> str:
    """OUT/sweep.md: per value of the heatmap's axes (or per swept point), what the cells' runs
    measured and which claims failed; worst values over the seeds."""
    axes = [a for a in heatmap_axes(spec) if a != "seed"] or ["scenario"]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(a) for a in axes), []).append(r)
    head = (axes + ["cells", "ok / degraded / failed / refused", "breached", "contained from [s] (max)",
                    "never contained", "min distance [m]", "peak abs(u) [m/s^2]", "error / Thm 1 bound (max)",
                    "claims failed (cells)"])
    lines = [f"# Sweep of {base.name} ({spec.engine})", "", f"Regenerate: `{command}`", "",
             f"{len(rows)} cells, seeds {spec.seed_list[0]}..{spec.seed_list[-1]}; worst values over the "
             "seeds and the other fields; breached: a collision or a funnel breach.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, group in groups.items():
        ran = [r for r in group if r["status"] in _RAN]
        count = {s: sum(r["status"] == s for r in group) for s in ("ok", "degraded", "failed", "refused")}
        since = [r["contained_from_s"] for r in ran if r.get("contained_from_s") is not None]
        ratio = [r["estimate_error_tail_m"] / r["theorem1_bound_m"] for r in ran
                 if r.get("estimate_error_tail_m") is not None and r.get("theorem1_bound_m")]
        failing: dict[str, int] = {}
        for r in ran:
            for k, v in r.items():
                if k.startswith("verdict.") and v is not True:
                    failing[k[8:]] = failing.get(k[8:], 0) + 1
        cells = [_label(v) for v in key] + [
            str(len(group)), " / ".join(str(count[s]) for s in count), f"{sum(map(breached, ran))}/{len(ran)}",
            _fmt(max(since, default=None)), str(len(ran) - len(since)),
            _fmt(min((r["min_distance_m"] for r in ran if r.get("min_distance_m") is not None), default=None)),
            _fmt(max((r["peak_accel_mps2"] for r in ran if r.get("peak_accel_mps2") is not None), default=None)),
            _fmt(max(ratio, default=None)), ", ".join(f"{k} ({n})" for k, n in failing.items()) or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def sweep_figures(out: Path, rows: list[dict], spec, base) -> list[Path]:
    """Write OUT/figures/distributions.png and (with a swept field) breaches.png; returns their paths.

    The heatmap's axes: the SPEC's ``heatmap``, else its first two swept fields, else its one field by seed."""
    figdir = Path(out) / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    title = f"sweep of {base.name} ({spec.engine})"
    two_r = None if "team.radius_m" in spec.fields else 2.0 * base.team.radius_m
    paths = [figdir / "distributions.png"]
    _distributions(paths[0], rows, title, two_r)
    axes = heatmap_axes(spec)
    if len(axes) == 2:
        paths.append(figdir / "breaches.png")
        _breaches(paths[1], rows, title, *axes)
    return paths

