"""A run's outcome: the paper's claims checked on its numbers, and the exit code that says it.

:func:`judge` is the one place a run's ``status`` is decided (docs/outcomes.md):

- ``failed``: the run did not complete (an error, a lost process, a signal, fewer steps than planned)
  or went non-finite;
- ``degraded``: it completed but a claim failed (the verdict names which);
- ``ok``: it completed and every claim passed.

Each claim is the paper's theorem as docs/discretization.md states it for the sampled loop, judged
on summary.json's numbers; a number with no samples behind it is null, and its claim does not pass.
Asymptotic claims (containment, Theorem 1's bound) are judged over the tail, t >= T/2 of the
planned run, where the estimate error is measured.
"""

from __future__ import annotations

import math

__all__ = ["judge", "apply_verdict", "verdict_lines", "EXIT_CODES", "exit_code", "completed", "refusal_count",
           "input_bound_mps2"]

EXIT_CODES = {"ok": 0, "refused": 2, "failed": 3, "degraded": 4}
"""``corral run`` / ``corral reference``: 0 ok, 2 an input was refused (nothing ran), 3 failed, 4 degraded."""


def exit_code(status: str) -> int:
    return EXIT_CODES.get(status, EXIT_CODES["failed"])


def completed(summary: dict) -> bool:
    """The run got to its end (its claims may still have failed)."""
    return summary.get("status") in ("ok", "degraded")


def _num(v, unit: str = "", fmt: str = ".4g") -> str:
    return "null" if v is None else f"{v:{fmt}}{unit}"


def refusal_count(summary: dict) -> tuple[int, str]:
    """(messages refused, where the count comes from): ``refused`` (per process, kind and reason) when
    the summary has it, else the sim server's ``rejected_setpoints`` and the followers'
    ``rejected_observations``."""
    def total(node) -> int:
        if isinstance(node, dict):
            return sum(total(v) for v in node.values())
        return int(node) if isinstance(node, (int, float)) and not isinstance(node, bool) else 0

    if isinstance(summary.get("refused"), dict):
        return total(summary["refused"]), "refused"
    keys = [k for k in ("rejected_setpoints", "rejected_observations") if summary.get(k) is not None]
    return sum(total(summary[k]) for k in keys), " + ".join(keys) or "nothing counted"


def _collision_free(s: dict, sc) -> dict:
    two_r, mind, hits = 2.0 * sc.team.radius_m, s.get("min_distance_m"), s.get("collisions")
    ok = None if mind is None else bool(mind > two_r and hits == 0)
    why = ("no samples" if ok is None else
           f"min distance {_num(mind, ' m')} {'>' if ok else '<='} 2R = {two_r:g} m, {hits} samples below 2R")
    return {"pass": ok, "claim": "Theorem 2: every centre distance > 2R at all times",
            "min_distance_m": mind, "two_r_m": two_r, "collisions": hits, "why": why}


def _contained(s: dict, sc) -> dict:
    since, tail = s.get("contained_from_s"), s.get("tail_from_s")
    ok = since is not None and tail is not None and since <= tail
    if not s.get("samples"):
        ok, why = None, "no samples"
    elif since is None:
        why = "not every follower inside the hull at the end"
    else:
        why = (f"every follower inside from t = {since:.4g} s to the end, "
               f"{'through' if ok else 'not through'} the tail (t >= {_num(tail, ' s')})")
    return {"pass": ok, "claim": "Theorems 1-2: every follower inside the leaders' hull over the tail",
            "contained_from_s": since, "tail_from_s": tail, "why": why}


def _estimate_error(s: dict, sc) -> dict:
    err, bound = s.get("estimate_error_tail_m"), s.get("theorem1_bound_m")
    ok = None if err is None or bound is None else bool(err <= bound)
    why = (s.get("why_null", {}).get("estimate_error_tail_m", "no samples") if err is None else
           f"{_num(err, ' m')} over the tail {'<=' if ok else '>'} sqrt(3)/2 rho_inf Diam(G^f) = {_num(bound, ' m')}")
    return {"pass": ok, "claim": "Theorem 1: ||p_i^d - mean of the leader averages|| <= sqrt(3)/2 rho_inf Diam(G^f)",
            "estimate_error_tail_m": err, "theorem1_bound_m": bound, "tail_from_s": s.get("tail_from_s"),
            "why": why}


def _funnels(s: dict, sc) -> dict:
    counts = {k: s.get(f"{k}_breaches") for k in ("consensus", "distance", "velocity")}
    ok = None if None in counts.values() or not s.get("samples") else not any(counts.values())
    why = ("no counters" if ok is None else
           "breaches: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    out = {"pass": ok, "claim": "Theorems 1-2: every error inside its funnel (rho_ij, rho_d, rho_v) at all times",
           **{f"{k}_breaches": v for k, v in counts.items()}, "funnel_ratio_max": sc.numerics.funnel_ratio_max}
    out.update({k: s[k] for k in ("worst_consensus_ratio", "worst_distance_ratio", "worst_velocity_ratio") if k in s})
    out["why"] = why
    return out


def input_bound_mps2(sc) -> float | None:
    """k_v ln(1/(1 - funnel_ratio_max)): the largest |u| eq. (10) commands while its velocity error
    stays below the breach ratio; None for the baselines (their laws give no bound)."""
    if sc.controller.kind != "proposed":
        return None
    return sc.physical.k_v * math.log(1.0 / (1.0 - sc.numerics.funnel_ratio_max))


def _inputs(s: dict, sc) -> dict:
    peak, finite, limit = s.get("peak_accel_mps2"), s.get("finite"), input_bound_mps2(sc)
    if finite is not True:
        ok, why = False, f"non-finite commands ({s.get('nonfinite_commands', 'some')})"
    elif peak is None:
        ok, why = None, "no commands recorded"
    elif limit is None:
        ok, why = True, f"finite, peak |u| {peak:.4g} m/s^2 (the {sc.controller.kind} law has no bound)"
    else:
        ok = bool(peak <= limit)
        why = f"peak |u| {peak:.4g} m/s^2 {'<=' if ok else '>'} k_v ln(1/(1 - funnel_ratio_max)) = {limit:.4g} m/s^2"
    return {"pass": ok, "claim": "eq. (10): finite commands, |u| within what it gives inside its funnel",
            "peak_accel_mps2": peak, "limit_mps2": limit, "finite": finite, "why": why}


def _no_refusals(s: dict, sc) -> dict:
    from launch.analysis.tampering import tampering

    n, source = refusal_count(s)
    named = tampering(s)
    why = f"{n} refused ({source})" + (f": {named['cause']}" if named else "")
    return {"pass": n == 0, "claim": "every message from a run's process accepted", "refused": n,
            "source": source, "senders": named["followers"] if named else [], "why": why}


_CLAIMS = {"collision_free": _collision_free, "contained": _contained, "estimate_error": _estimate_error,
           "funnels": _funnels, "inputs": _inputs, "no_refusals": _no_refusals}


def judge(summary: dict, scenario) -> tuple[str, dict, str | None]:
    """(status, verdict, cause) of a run from its summary's numbers and its scenario.

    ``verdict``: one entry per claim, {"pass": True | False | None, "claim", "why", its numbers};
    ``cause``: why the run failed (its error, non-finite, or incomplete), else None.
    """
    verdict = {name: check(summary, scenario) for name, check in _CLAIMS.items()}
    steps, planned = summary.get("steps"), scenario.steps
    cause = summary.get("error")
    if cause is None and summary.get("duplicate_run_id"):
        cause = "another run holds this run id"
    if cause is None and summary.get("finite") is not True:
        cause = "non-finite positions or commands: the closed loop went unstable"
    if cause is None and steps != planned:
        cause = f"the run stopped at step {steps} of {planned}"
    if cause is not None:
        return "failed", verdict, cause
    return ("ok" if all(c["pass"] is True for c in verdict.values()) else "degraded"), verdict, None


def apply_verdict(summary: dict, scenario) -> dict:
    """Set ``status``, ``verdict`` and ``error`` of ``summary`` (in place) by :func:`judge`; returns it."""
    status, verdict, cause = judge(summary, scenario)
    summary.update(status=status, verdict=verdict, error=cause)
    return summary


def verdict_lines(summary: dict) -> list[str]:
    """The end-of-run screen's verdict: the status, then one line per claim."""
    status = summary.get("status", "n/a")
    verdict = summary.get("verdict") or {}
    failing = [k for k, c in verdict.items() if c.get("pass") is not True]
    head = f"verdict   {status} (exit {exit_code(status)})"
    if status == "degraded":
        head += ": claims not met: " + ", ".join(failing)
    elif status == "failed" and summary.get("error"):
        head += f": {summary['error']}"
    mark = {True: "pass", False: "FAIL", None: "n/a "}
    return [head] + [f"  {mark[c.get('pass')]}  {k:15s} {c.get('why', '')}" for k, c in verdict.items()]

