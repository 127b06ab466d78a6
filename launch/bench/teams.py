"""Generated teams for scaling studies: N followers on a random connected G^f, leaders as in the paper.

A generated scenario is written out as TOML (tomli-w) so that every process of a
distributed run loads the very same file. ``python -m launch.bench.teams N ENGINE DURATION`` runs one
in-process engine on the generated team of N followers in a fresh process and prints its rate and peak
RSS as one JSON line (corral bench's scale section: the process holds nothing but that run).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import tomli_w

from protocol.scenario import Scenario, parse_scenario

__all__ = ["generated_team", "write_scenario", "engine_rate"]


def _drop_none(x):
    if isinstance(x, dict):
        return {k: _drop_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, (list, tuple)):
        return [_drop_none(v) for v in x]
    return x


def generated_team(base: Scenario, *, followers: int, seed: int, control_rate_hz: float | None = None,
                   chords: int = 1) -> Scenario:
    """``base`` with ``followers`` followers: a ring plus ``chords`` random chords per follower
    (connected by construction, Assumption 1) and 1-2 observed leaders each (Assumption 2)."""
    rng = np.random.default_rng(seed)
    n, m = followers, base.team.leaders
    nb: list[set[int]] = [set() for _ in range(n)]
    for i in range(n):
        j = (i + 1) % n
        if j != i:
            nb[i].add(j)
            nb[j].add(i)
        for _ in range(chords):
            j = int(rng.integers(n))
            if j != i:
                nb[i].add(j)
                nb[j].add(i)
    leaders = [sorted(int(x) + 1 for x in rng.choice(m, size=int(rng.integers(1, 3)), replace=False))
               for _ in range(n)]
    data = _drop_none(base.model_dump(by_alias=True))
    data["name"] = f"{base.name}-n{n}"
    data["seed"] = seed
    data["team"]["followers"] = n
    data["graphs"] = {"follower_neighbors": [sorted(j + 1 for j in row) for row in nb], "observed_leaders": leaders}
    data["followers"].pop("initial_positions_m", None)
    # a throughput workload, kept as it was: paper-tuned's consensus floor breaches on these graphs (the
    # validator says so; docs/discretization.md 'Beyond the paper's graph')
    data.setdefault("validation", {})
    data["validation"]["accept"] = sorted({*data["validation"].get("accept", []), "sampled_consensus_gap"})
    if control_rate_hz is not None:  # a transport benchmark: the rate is the study's, held funnels or not
        data["run"]["control_rate_hz"] = float(control_rate_hz)
        accept = data.setdefault("validation", {}).setdefault("accept", [])
        accept += [] if "control_rate_below_minimum" in accept else ["control_rate_below_minimum"]
        data["run"]["record_rate_hz"] = min(float(data["run"]["record_rate_hz"]), float(control_rate_hz))
    return parse_scenario(data)


def write_scenario(sc: Scenario, path: Path) -> Path:
    """``sc`` as a TOML file that load_scenario reads back to an equal scenario."""
    path = Path(path)
    path.write_text(tomli_w.dumps(_drop_none(sc.model_dump(by_alias=True))))
    return path


def _measure(followers: int, engine: str, duration: float) -> dict:
    """One run of ``engine`` (inprocess | team) on the generated team of ``followers`` at 1 kHz, in this process."""
    from launch.engines.inprocess import run_inprocess
    from launch.engines.team import run_team
    from protocol.plumbing.resources import peak_rss_mib
    from protocol.scenario import load_scenario

    run = run_team if engine == "team" else run_inprocess
    sc = generated_team(load_scenario("paper-tuned"), followers=followers, seed=followers)
    run(sc.replace(**{"run.duration_s": 0.002}), seed=sc.seed)  # kernels loaded (or compiled) before the clock
    sc = sc.replace(**{"run.duration_s": duration})
    cpu0 = time.process_time()
    rec, _, wall, error = run(sc, seed=sc.seed)
    cpu = time.process_time() - cpu0
    steps = (sc.steps + 1) * followers
    return {"engine": engine, "followers": followers, "error": error, "rate": steps / wall, "cpu_rate": steps / cpu,
            "rtf": duration / wall, "peak_rss_mib": peak_rss_mib(), "digest": rec.digest}


def engine_rate(followers: int, engine: str, duration: float, timeout_s: float = 3600.0) -> dict:
    """:func:`_measure` in a fresh Python process (its peak RSS is that run's): follower-steps/s over wall and
    over CPU time (``rate``, ``cpu_rate``), RTF, peak RSS [MiB], the trajectory digest; ``error`` if it failed."""
    r = subprocess.run([sys.executable, "-m", "launch.bench.teams", str(followers), engine, repr(duration)],
                       capture_output=True, text=True, timeout=timeout_s)
    lines = r.stdout.strip().splitlines()
    if r.returncode or not lines:
        return {"engine": engine, "followers": followers, "error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(lines[-1])


if __name__ == "__main__":
    print(json.dumps(_measure(int(sys.argv[1]), sys.argv[2], float(sys.argv[3]))))
