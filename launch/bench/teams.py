"""Generated teams for scaling studies: N followers on a random connected G^f, leaders as in the paper.

A generated scenario is written out as TOML (tomli-w) so that every process of a
distributed run loads the very same file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w

from protocol.scenario import Scenario, parse_scenario

__all__ = ["generated_team", "write_scenario"]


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
    data["validation"]["accept"] = sorted({*data["validation"].get("accept", []), "sampled_consensus_gap"})
    if control_rate_hz is not None:
        data["run"]["control_rate_hz"] = float(control_rate_hz)
        data["run"]["record_rate_hz"] = min(float(data["run"]["record_rate_hz"]), float(control_rate_hz))
    return parse_scenario(data)


def write_scenario(sc: Scenario, path: Path) -> Path:
    """``sc`` as a TOML file that load_scenario reads back to an equal scenario."""
    path = Path(path)
    path.write_text(tomli_w.dumps(_drop_none(sc.model_dump(by_alias=True))))
    return path
