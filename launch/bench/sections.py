"""``corral bench``: numbers, printed (never asserted: machines here are shared and noisy).

Sections (``--only`` picks some):
  inprocess  the in-process engine on paper-tuned at 1 kHz: follower-steps/s and RTF, best of repeats;
  processes  the distributed engine on paper-tuned at 1 kHz (each topology: graph, mesh, router): RTF, per-step
             latency percentiles, CPU per step of each kind of process, and the same run's digest
             check against the in-process engine; the default topology (graph) ``repeats`` times,
             its median run shown with the RTF spread; then each lockstep scheduling (pinned, the
             default; batch; normal, the kernel's), alternated;
  floor      the transport floor: the processes run's messages over its own links (the default security) with no
             control math (launch/bench/floor.py) beside the real run (paper-tuned N = 5 at 1 kHz, generated
             teams of N = 20 and 50 at 100 Hz): the run's fraction of its floor, CPU per step above it, and
             per role the CPU per step of every stage of the tick (CORRAL_STAGE_CPU=1, a run of its own);
             at N = 5 also with synthetic work per step at fractions of what the real run spends above that
             floor: how much CPU per step the control step may cost for RTF 1 on this machine;
  scale      the team engine against the in-process one at N = 5, 20, 100 and 1000 followers (generated
             connected G^f, leaders as in the paper) at 1 kHz: follower-steps/s, RTF, peak RSS, digests equal;
             then N = 20 and N = 50 with processes at 100 Hz: RTF, latency and peak RSS per process (N = 20
             graph ``repeats`` times, as above);
  rerun      RTF with the Rerun recording saved and off, both engines, back to back (target: the
             recording costs at most 25 % of RTF at 1 kHz);
  security   the processes engine on paper-tuned at 1 kHz, graph, secure (mTLS + access rules, the
             default) against --insecure, runs alternated: RTF, step latency and CPU per step (target:
             security costs at most 10 % of RTF; docs/performance.md).
Ratios that matter are measured in one run of this command, side by side.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from launch.analysis.verdict import completed
from launch.engines.inprocess import run_inprocess
from launch.engines.processes import TOPOLOGIES
from protocol.scenario import load_scenario

__all__ = ["run_bench", "SECTIONS"]

SECTIONS = ("inprocess", "processes", "floor", "scale", "rerun", "security")


def _machine() -> str:
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or "?"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"machine: {platform.machine()} {os.cpu_count()} cpu ({model}), python {platform.python_version()}, "
            f"load average {load:.2f} at start")


def _inprocess(duration: float, repeats: int) -> None:
    sc = load_scenario("paper-tuned", duration_s=duration)
    n = sc.team.followers
    best = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, _, _, err = run_inprocess(sc, seed=sc.seed)
        if err:
            print(f"  inprocess run failed: {err}")
            return
        wall = time.perf_counter() - t0
        best = wall if best is None else min(best, wall)
    steps = sc.steps + 1
    print(f"inprocess  paper-tuned N={n} {sc.run.control_rate_hz:g} Hz: {steps * n / best:,.0f} follower-steps/s, "
          f"RTF {duration / best:.2f} (best of {repeats}; target >= 20,000 follower-steps/s, RTF >= 4)")


def _processes_run(scenario_arg: str, *, duration: float, topology: str, seed: int, out: Path,
                   scheduling: str = "pinned", insecure: bool = False, env: dict | None = None) -> dict:
    from launch.engines.processes import LaunchOptions, run_processes

    sc = load_scenario(scenario_arg, duration_s=duration)
    code, summary = run_processes(sc, scenario_arg=scenario_arg, seed=seed, duration=duration, out=out, quiet=True,
                                  options=LaunchOptions(topology=topology, startup_timeout_s=300.0,
                                                        follower_timeout_s=300.0, stall_timeout_s=30.0,
                                                        scheduling=scheduling, insecure=insecure, env=env))
    summary["_code"] = code
    return summary


def _follower_cpu_us(s: dict) -> float:
    """A run summary's mean follower CPU per step [us]: the stepping loop only (after the join), all threads."""
    cpu = s.get("follower_cpu_s") or {}
    return statistics.mean(cpu.values()) / (s["steps"] + 1) * 1e6 if cpu else float("nan")


def _describe(label: str, s: dict) -> str:
    if not completed(s):
        return f"{label}: FAILED ({s.get('error')})"
    lat = s.get("step_latency_us") or {}
    steps = s["steps"] + 1
    f_cpu = _follower_cpu_us(s)
    srv = (s.get("server_loop_cpu_s") or float("nan")) / steps * 1e6
    rss = s.get("peak_rss_mib") or {}
    f_rss = [v for k, v in rss.items() if k.startswith("f")]
    rss_txt = (f", peak RSS server {rss.get('server', float('nan')):.0f} MiB, followers mean "
               f"{statistics.mean(f_rss):.0f} / max {max(f_rss):.0f} MiB, team total "
               f"{sum(rss.values()):,.0f} MiB") if f_rss else ""
    return (f"{label}: RTF {s['rtf']:.2f}, step latency p50 {lat.get('p50', 0):.0f} / p90 {lat.get('p90', 0):.0f} / "
            f"p99 {lat.get('p99', 0):.0f} us, CPU per step server {srv:.0f} us, follower {f_cpu:.0f} us{rss_txt}; "
            f"launcher wall {s.get('launcher_wall_s', 0):.1f} s")


def _runs(label: str, scenario_arg: str, *, duration: float, topology: str, seed: int, out: Path,
          repeats: int, ref: str | None = None) -> None:
    """``repeats`` runs back to back; the median run described, with the spread of RTF.

    One run of 6 to 51 processes on a shared 2-core machine is one sample of a wide distribution
    (N = 20 at 100 Hz: 0.77 to 1.41 over a day), so the default topology gets several.
    """
    runs = [_processes_run(scenario_arg, duration=duration, topology=topology, seed=seed, out=out / f"run{r}")
            for r in range(repeats)]
    ok = sorted((s for s in runs if completed(s)), key=lambda s: s["rtf"])
    s = ok[len(ok) // 2] if ok else runs[0]
    text = _describe(label, s)
    if len(runs) > 1:
        text += (f"; median of {len(ok)} ok runs of {len(runs)}, RTF {ok[0]['rtf']:.2f}-{ok[-1]['rtf']:.2f}"
                 if ok else f"; all {len(runs)} runs failed")
    if ref is not None:
        same = all(r.get("trajectory_digest") == ref for r in ok) and len(ok) == len(runs)
        text += "; digest = inprocess" if same else "; DIGEST DIFFERS from inprocess (or a run failed)"
    print(text)


def _processes(duration: float, repeats: int, root: Path) -> None:
    sc = load_scenario("paper-tuned", duration_s=duration)
    ref = run_inprocess(sc, seed=sc.seed)[0].digest
    for topology in TOPOLOGIES:
        _runs(f"processes  paper-tuned N=5 1 kHz {topology:6s}", "paper-tuned", duration=duration, topology=topology,
              seed=sc.seed, out=root / f"processes-{topology}", repeats=repeats if topology == "graph" else 1,
              ref=ref)
    _scheduling(duration, repeats, root, seed=sc.seed)
    print("  target: processes RTF >= 1.0 at N = 5, 1 kHz")


def _scheduling(duration: float, repeats: int, root: Path, *, seed: int) -> None:
    """Each lockstep scheduling (protocol.plumbing.scheduling.SCHEDULING: the default first), runs alternated:
    their RTF, and its ratio to the kernel's defaults (normal)."""
    from protocol.plumbing.scheduling import SCHEDULING

    rtf: dict[str, list[float]] = {m: [] for m in SCHEDULING}
    cpu: dict[str, list[float]] = {m: [] for m in SCHEDULING}
    for r in range(repeats):
        for mode in SCHEDULING:
            s = _processes_run("paper-tuned", duration=duration, topology="graph", seed=seed,
                               out=root / f"scheduling-{mode}-{r}", scheduling=mode)
            if not completed(s):
                print(f"processes  scheduling {mode}: run failed ({s.get('error')})")
                return
            rtf[mode].append(s["rtf"])
            cpu[mode].append(_follower_cpu_us(s))
    normal = statistics.median(rtf["normal"])
    parts = [f"{m} {statistics.median(rtf[m]):.2f} (x{statistics.median(rtf[m]) / normal:.2f}, follower CPU "
             f"{statistics.median(cpu[m]):.0f} us/step)" for m in SCHEDULING]
    print(f"processes  paper-tuned N=5 1 kHz graph by scheduling (alternated, median of {repeats} each): RTF "
          + ", ".join(parts))


def _stage_cpu(s: dict) -> str:
    """Per role, the CPU per step [us] of every stage of its tick (the server's and the followers' from the summary,
    the followers' as their mean, when they have them), each role's stages summed."""
    parts = []
    srv = s.get("stage_cpu_us")
    if srv:
        parts.append("server " + ", ".join(f"{k} {v:.0f}" for k, v in srv.items()) + f" (sum {sum(srv.values()):.0f})")
    stages = list(s.get("follower_stage_cpu_us", {}).values())
    if stages and all(stages):
        mean = {k: statistics.mean(st.get(k, 0.0) for st in stages) for k in stages[0]}
        parts.append("follower (mean) " + ", ".join(f"{k} {v:.0f}" for k, v in mean.items())
                     + f" (sum {sum(mean.values()):.0f})")
    else:
        parts.append(f"follower total {_follower_cpu_us(s):.0f} (no per-stage report)")
    return "; ".join(parts)


_FLOOR_JOIN_S = 300.0
"""How long a floor's processes may take to join (as the real runs' startup timeout here) [s]."""


def _floor_case(label: str, scenario_arg: str, sc, duration: float, out: Path) -> tuple[dict, dict] | None:
    """A real run (graph, the default security), the same run with the stage clocks on, and their floor
    (the same processes, links and messages, no control math); printed: the run's fraction of its floor and
    the CPU per step above it, then every stage. Returns (real summary, floor) or None if the run failed."""
    from launch.bench.floor import run_floor

    steps = sc.steps + 1
    real = _processes_run(scenario_arg, duration=duration, topology="graph", seed=sc.seed, out=out / "real")
    # the stage clocks (~0.3 us a mark) in a run of their own: the real run's RTF is the clocks' free
    staged = _processes_run(scenario_arg, duration=duration, topology="graph", seed=sc.seed, out=out / "staged",
                            env=dict(os.environ, CORRAL_STAGE_CPU="1"))
    if not completed(real):
        print(f"floor      {label}: the real run failed ({real.get('error')})")
        return None
    try:  # the joins of 21 or 51 processes over TLS take a while on a loaded machine
        base = run_floor(sc, scenario_arg=scenario_arg, steps=steps, timeout_s=_FLOOR_JOIN_S)
    except (RuntimeError, OSError, subprocess.SubprocessError) as err:
        print(f"floor      {label}: the floor FAILED ({err})")
        return None
    real_srv = real["server_loop_cpu_s"] / steps * 1e6
    real_fol = _follower_cpu_us(real)
    print(f"floor      {label} graph, {real.get('security')}: floor (no control math, the same links) RTF "
          f"{base['rtf']:.2f} ({base['us_per_step']:.0f} us/step), CPU per step server {base['server_cpu_us']:.0f} us, "
          f"follower {base['follower_cpu_us']:.0f} us; the real run RTF {real['rtf']:.2f} = "
          f"{real['rtf'] / base['rtf']:.2f} of its floor, CPU per step server {real_srv:.0f} us, follower "
          f"{real_fol:.0f} us: above the floor server {real_srv - base['server_cpu_us']:.0f} us, follower "
          f"{real_fol - base['follower_cpu_us']:.0f} us")
    if completed(staged):
        print(f"floor      {label} stages (main thread CPU per step, us; a run of its own with CORRAL_STAGE_CPU=1, "
              f"RTF {staged['rtf']:.2f}): {_stage_cpu(staged)}")
    return real, base


def _floor(duration: float, root: Path) -> None:
    from launch.bench.floor import run_floor
    from launch.bench.teams import generated_team, write_scenario

    sc = load_scenario("paper-tuned", duration_s=duration)
    steps = sc.steps + 1
    case = _floor_case(f"paper-tuned N={sc.team.followers} 1 kHz", "paper-tuned", sc, duration, root / "floor-n5")
    if case is not None:
        real, base = case
        above_srv = real["server_loop_cpu_s"] / steps * 1e6 - base["server_cpu_us"]
        above_fol = _follower_cpu_us(real) - base["follower_cpu_us"]
        wire_only = run_floor(sc, scenario_arg="paper-tuned", steps=steps, codecs=True, timeout_s=_FLOOR_JOIN_S)
        print(f"floor      + every message encoded and decoded (wire, pymavlink), no control law, no world: RTF "
              f"{wire_only['rtf']:.2f} ({wire_only['us_per_step']:.0f} us/step), CPU per step server "
              f"{wire_only['server_cpu_us']:.0f} us, follower {wire_only['follower_cpu_us']:.0f} us")
        for frac in (0.25, 0.5, 0.75, 1.0):
            r = run_floor(sc, scenario_arg="paper-tuned", steps=steps, server_work_us=frac * above_srv,
                          follower_work_us=frac * above_fol, timeout_s=_FLOOR_JOIN_S)
            print(f"floor      + synthetic work {frac:4.0%} of the real run's above the floor (server "
                  f"{frac * above_srv:.0f} us, follower {frac * above_fol:.0f} us per step): RTF {r['rtf']:.2f} "
                  f"({r['us_per_step']:.0f} us/step)")
    base_sc = load_scenario("paper-tuned")
    for n in (20, 50):
        team = generated_team(base_sc, followers=n, seed=n, control_rate_hz=100.0)
        path = write_scenario(team, root / f"floor-team-n{n}.toml")
        _floor_case(f"N={n} 100 Hz", str(path), load_scenario(str(path), duration_s=duration), duration,
                    root / f"floor-n{n}")
    print("  targets: every run >= 0.9 of its floor's RTF; at N = 5, 1 kHz the server <= 100 us and a follower "
          "<= 60 us of CPU per step above the floor")


def _engines_at_scale(duration: float) -> None:
    """Team against in-process engine on generated teams at 1 kHz, each run in a fresh process (its peak RSS)."""
    from launch.bench.teams import engine_rate

    for n, d in ((5, duration), (20, duration), (100, duration), (1000, min(duration, 0.2))):
        r = {e: engine_rate(n, e, d) for e in ("team", "inprocess")}
        failed = [f"{e} FAILED ({v['error']})" for e, v in r.items() if v.get("error")]
        if failed:
            print(f"scale      N={n} 1 kHz: " + ", ".join(failed))
            continue
        t, i = r["team"], r["inprocess"]
        same = "digest = inprocess" if t["digest"] == i["digest"] else "DIGEST DIFFERS from inprocess"
        print(f"scale      N={n} 1 kHz {d:g} s: " + ", ".join(
            f"{e} {v['rate']:,.0f} follower-steps/s ({v['cpu_rate']:,.0f} per CPU second), RTF {v['rtf']:.2f}, "
            f"peak RSS {v['peak_rss_mib']:.0f} MiB" for e, v in r.items())
              + f"; team x{t['rate'] / i['rate']:.1f}, {same}")
    print("  targets: team >= 200,000 follower-steps/s at N = 100; peak RSS <= 500 MiB at N = 1000")


def _scale(duration: float, repeats: int, root: Path) -> None:
    from launch.bench.teams import generated_team, write_scenario
    from launch.engines.team import run_team

    _engines_at_scale(duration)
    base = load_scenario("paper-tuned")
    for n in (20, 50, 100, 200):
        sc = generated_team(base, followers=n, seed=n, control_rate_hz=100.0)
        path = write_scenario(sc, root / f"team-n{n}.toml")
        # 100+ followers over G^f only, and short: Table 1's gains at 100 Hz breach these teams' funnels, and a
        # follower's command passes the wire's plausible acceleration (the server refuses it; the run stops,
        # naming it) at step 249 of N = 100 and step 74 of N = 200
        d = {100: min(duration, 2.0), 200: min(duration, 0.7)}.get(n, duration)
        # the digest each processes run must reproduce, from the team engine (equal to the in-process one)
        ref = run_team(load_scenario(str(path), duration_s=d), seed=sc.seed)[0].digest
        for topology in (TOPOLOGIES if n <= 50 else ("graph",)):
            _runs(f"scale      N={n} 100 Hz {d:g} s {topology:6s}", str(path), duration=d, topology=topology,
                  seed=sc.seed, out=root / f"scale-n{n}-{topology}",
                  repeats=repeats if (topology == "graph" and n == 20) else 1, ref=ref)
    print("  targets: N = 20 at 100 Hz RTF >= 1; N = 50 completes; N = 100 RTF >= 1 with followers <= 80 MiB peak "
          "RSS; N = 200 reported")


def _rerun(duration: float, repeats: int, root: Path) -> None:
    from launch.run import execute

    for engine in ("inprocess", "processes"):
        rtf = {"off": [], "save": []}
        for r in range(repeats if engine == "inprocess" else 1):
            for mode in ("off", "save"):
                _, _, s = execute(command="run", scenario="paper-tuned", engine=engine, duration=duration,
                                     out=root / f"rerun-{engine}-{mode}-{r}", quiet=True, rerun=mode)
                if not completed(s):
                    print(f"rerun      {engine}: run failed ({s.get('error')})")
                    return
                rtf[mode].append(s["rtf"])
        off, on = max(rtf["off"]), max(rtf["save"])
        print(f"rerun      paper-tuned 1 kHz {engine:9s}: RTF off {off:.2f}, save {on:.2f}: "
              f"logging costs {100 * (1 - on / off):.0f} % of RTF (target <= 25 %)")


def _security(duration: float, repeats: int, root: Path) -> None:
    """Secure (the default) and --insecure, alternated ``repeats`` times: medians and their ratio."""
    sc = load_scenario("paper-tuned", duration_s=duration)
    runs: dict[str, list[dict]] = {"secure": [], "insecure": []}
    for r in range(repeats):
        for mode in runs:
            s = _processes_run("paper-tuned", duration=duration, topology="graph", seed=sc.seed,
                               out=root / f"security-{mode}-{r}", insecure=mode == "insecure")
            if not completed(s):  # a 2 s run is degraded by the verdict (its tail is too short): it still ran
                print(f"security   {mode}: run failed ({s.get('error')})")
                return
            runs[mode].append(s)
    med = {m: statistics.median(s["rtf"] for s in v) for m, v in runs.items()}
    for mode, v in runs.items():
        lat = statistics.median(s["step_latency_us"]["p50"] for s in v)
        print(f"security   paper-tuned N=5 1 kHz graph {mode:8s}: RTF {med[mode]:.2f} "
              f"({min(s['rtf'] for s in v):.2f}-{max(s['rtf'] for s in v):.2f}), step latency p50 {lat:.0f} us, "
              f"follower CPU {statistics.median(_follower_cpu_us(s) for s in v):.0f} us/step "
              f"({v[0].get('security')})")
    print(f"security   alternated, median of {repeats} each: secure costs {100 * (1 - med['secure'] / med['insecure']):.0f} % "
          f"of RTF (target <= 10 %)")


def run_bench(*, duration: float = 2.0, repeats: int = 3, only: list[str] | None = None,
              scale_duration: float = 5.0, keep: Path | None = None) -> int:
    sections = only or list(SECTIONS)
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        print(f"corral bench: unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
        return 2
    print(_machine())
    with tempfile.TemporaryDirectory(prefix="corral-bench-") as tmp:
        root = Path(keep) if keep else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        if "inprocess" in sections:
            _inprocess(duration, repeats)
        if "processes" in sections:
            _processes(duration, repeats, root)
        if "floor" in sections:
            try:
                _floor(duration, root)
            except (RuntimeError, OSError, ValueError, subprocess.SubprocessError) as err:  # the other sections still run
                print(f"floor      FAILED ({err})")
        if "scale" in sections:
            _scale(scale_duration, repeats, root)
        if "rerun" in sections:
            _rerun(duration, repeats, root)
        if "security" in sections:
            _security(duration, repeats, root)
    return 0
