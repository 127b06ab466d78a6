"""G^f and G^l from generators: the graphs of a scenario as data (0-based, pure, seeded).

Every generator returns adjacency rows ``rows[i]`` = sorted neighbours of follower i (G^f) or the
sorted leaders follower i observes (G^l). The scenario (protocol/scenario.py) turns them into its
1-based lists and validates them as it validates explicit lists (Assumptions 1 and 2).
"""

from __future__ import annotations

from collections import deque

import math

import numpy as np

__all__ = ["FOLLOWER_GRAPHS", "LEADER_GRAPHS", "follower_graph", "leader_graph", "graph_diameter", "max_degree"]

FOLLOWER_GRAPHS = ("path", "ring", "star", "complete", "random_connected")
"""``graphs.follower_graph.kind``; explicit G^f is ``graphs.follower_neighbors``."""
_DRAWS = 16
"""random_connected: uniform draws of an open pair before listing them all."""
LEADER_GRAPHS = ("all", "round_robin", "random")
"""``graphs.leader_graph.kind``; explicit G^l is ``graphs.observed_leaders``."""


def follower_graph(kind: str, n: int, *, degree: int | None = None, seed: int = 0) -> list[list[int]]:
    """G^f on n followers, undirected and connected (Assumption 1):

    - path 0-1-...-(n-1) (Diam n - 1), ring (Diam floor(n/2)), star about follower 0 (Diam 2),
      complete (Diam 1);
    - random_connected: a random spanning tree of maximum degree ``degree`` (each follower joins a
      uniformly drawn earlier one that still has room), then random extra edges between followers
      still below ``degree`` until no such pair is left unjoined. Connected by construction, max
      degree ``degree``, and fewer than ``degree`` + 1 followers end below it (they are pairwise
      adjacent, or another edge would have been drawn). Seeded by ``seed``.
    """
    nb: list[set[int]] = [set() for _ in range(n)]

    def join(a: int, b: int) -> None:
        nb[a].add(b)
        nb[b].add(a)

    if kind in ("path", "ring"):
        for i in range(n - 1):
            join(i, i + 1)
        if kind == "ring" and n > 2:
            join(n - 1, 0)
    elif kind == "star":
        for i in range(1, n):
            join(0, i)
    elif kind == "complete":
        for i in range(n):
            for j in range(i + 1, n):
                join(i, j)
    elif kind == "random_connected":
        if degree is None or degree < 2:
            raise ValueError("degree: random_connected needs a degree >= 2 (a tree of degree 1 has 2 nodes)")
        rng = np.random.default_rng(seed)
        order = rng.permutation(n).tolist()
        for k in range(1, n):
            room = [a for a in order[:k] if len(nb[a]) < degree]
            join(order[k], room[int(rng.integers(len(room)))])
        while True:
            open_ = [a for a in range(n) if len(nb[a]) < degree]
            # a few uniform draws first: listing every open pair costs O(n^2) per edge
            draws = rng.integers(len(open_), size=(_DRAWS, 2)) if len(open_) > 1 else np.zeros((0, 2), int)
            pair = next(((open_[x], open_[y]) for x, y in draws.tolist()
                         if x != y and open_[y] not in nb[open_[x]]), None)
            if pair is None:
                pairs = [(a, b) for x, a in enumerate(open_) for b in open_[x + 1:] if b not in nb[a]]
                if not pairs:
                    break
                pair = pairs[int(rng.integers(len(pairs)))]
            join(*pair)
    else:
        raise ValueError(f"kind: {kind!r} is not one of {', '.join(FOLLOWER_GRAPHS)}")
    return [sorted(row) for row in nb]


def leader_graph(kind: str, n: int, m: int, *, count: int | None = None, seed: int = 0) -> list[list[int]]:
    """G^l: the leaders each of n followers observes, every follower at least one (Assumption 2):

    - all: every follower observes all m leaders (the consensus point is the leaders' centroid);
    - round_robin: follower i observes leaders i, i + 1, ..., i + count - 1 (mod m), so every leader
      is observed as evenly as n allows;
    - random: ``count`` distinct leaders per follower, drawn uniformly, seeded by ``seed``.
    """
    if kind == "all":
        return [list(range(m)) for _ in range(n)]
    if count is None or not 1 <= count <= m:
        raise ValueError(f"count: {kind} needs 1 <= count <= {m} (the formation's leaders), got {count}")
    if kind == "round_robin":
        return [sorted((i + k) % m for k in range(count)) for i in range(n)]
    if kind == "random":
        rng = np.random.default_rng(seed)
        return [sorted(int(j) for j in rng.choice(m, size=count, replace=False)) for _ in range(n)]
    raise ValueError(f"kind: {kind!r} is not one of {', '.join(LEADER_GRAPHS)}")


def graph_diameter(neighbors: list[list[int]]) -> int | None:
    """Longest shortest path (in edges) of an undirected graph; None if disconnected."""
    n = len(neighbors)
    best = 0
    for s in range(n):
        dist = [-1] * n
        dist[s] = 0
        q = deque([s])
        while q:
            a = q.popleft()
            for b in neighbors[a]:
                if dist[b] < 0:
                    dist[b] = dist[a] + 1
                    q.append(b)
        if min(dist) < 0:
            return None
        best = max(best, max(dist))
    return best


def max_degree(neighbors: list[list[int]]) -> int:
    """max_i |N_i^f| (0 for an empty graph)."""
    return max((len(row) for row in neighbors), default=0)


def sampled_consensus_speeds(neighbors: list[list[int]], z: np.ndarray, *, h: float, k: float, hk_r: float,
                             rho_inf: float, lam: float, gain: float, offset: float, steps: int) -> np.ndarray:
    """|p_i^d(t_k + h) - p_i^d(t_k)| / h of the sampled eq. (2) from p_i^d(0) = z_i, (steps, N) [m/s].

    The linearised edge of :func:`sampled_consensus` (F = w c, w = s / (1 + 2 m s)), with the edge funnel's
    own decay: s(t) = h k / rho_ij(t)^2 per (edge, axis), rho_ij(0) = gain |z_a - z_b| + offset, rho_ij(t) =
    (rho_ij(0) - rho_inf) exp(-lam t) + rho_inf (Table 1's edge funnel). The targets z_i are held fixed:
    the transient of the estimates alone, which eq. (7) feeds forward as p_dot^d.
    """
    z = np.asarray(z, dtype=np.float64)
    deg = [len(r) for r in neighbors]
    edges = [(a, b) for a, row in enumerate(neighbors) for b in row if a < b]
    if not edges:
        return np.zeros((steps, len(neighbors)))
    ea = np.array([a for a, _ in edges])
    eb = np.array([b for _, b in edges])
    m = np.array([max(deg[a], deg[b]) for a, b in edges], dtype=np.float64)[:, None]
    rho0 = gain * np.abs(z[ea] - z[eb]) + offset
    p = z.copy()
    out = np.empty((steps, len(neighbors)))
    for step in range(steps):
        rho = (rho0 - rho_inf) * math.exp(-lam * step * h) + rho_inf
        s = h * k / rho ** 2
        q = p + hk_r * (z - p)
        flow = s / (1.0 + 2.0 * m * s) * (q[ea] - q[eb])
        nxt = q.copy()
        np.subtract.at(nxt, ea, flow)
        np.add.at(nxt, eb, flow)
        out[step] = np.linalg.norm(nxt - p, axis=1) / h
        p = nxt
    return out


def sampled_consensus(neighbors: list[list[int]], z: np.ndarray, hk_r: float, stiffness: float) -> np.ndarray:
    """Where the sampled eq. (2) holds the estimates when the targets z_i are fixed relative to each
    other (a rigid formation), relative to their mean: p_i^d - mean(z), (N, 3) [m].

    agents/consensus.py solves each edge implicitly, rho xi + 2 m h k / rho J_T T(xi) = c, for the
    predicted gap c = (p_a - p_b) + (D_a - D_b) (m = max(deg a, deg b), node drifts D_i = h k_r (z_i - p_i)
    plus a common zdot h), and moves F = h k / rho J_T T(xi) from a to b. Linearised (J_T T ~ xi), with
    ``stiffness`` s = h k / rho_inf^2: F = w c, w = s / (1 + 2 m s); stiff (s >> 1) that is c / (2 m).
    The barrier only pulls harder than the linear map, so the gaps below are an upper bound of the
    sampled law's at the funnel floor. A steady state moves every node alike:
    h k_r (z - p) - L_W ((1 - h k_r) p + h k_r z) = 0 with L_W the Laplacian of the weights w, and
    mean(p) = mean(z) (the sum is exact): p solves (h k_r I + (1 - h k_r) L_W) p = h k_r (I - L_W) z. docs/discretization.md, 'Beyond the paper's graph'.
    """
    n = len(neighbors)
    deg = [len(r) for r in neighbors]
    lw = np.zeros((n, n))
    for a, row in enumerate(neighbors):
        for b in row:
            lw[a, b] = -stiffness / (1.0 + 2.0 * max(deg[a], deg[b]) * stiffness)
    lw[np.diag_indices(n)] = -lw.sum(axis=1)
    zc = np.asarray(z, dtype=np.float64) - np.mean(z, axis=0)
    return np.linalg.solve(hk_r * np.eye(n) + (1.0 - hk_r) * lw, hk_r * (zc - lw @ zc))
