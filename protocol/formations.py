"""Leader formations: the rigid vertex sets the leaders keep about their centre, and their hull (pure).

The leaders translate rigidly (sim_server/world.py), so the hull's faces keep their normals and the
depth of a point inside it (its distance to the nearest face) is a property of the formation alone.
"Inradius" here is the depth of the formation's centre (the vertex centroid, which the leaders'
spline carries): for the regular solids it is their inradius.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["FORMATIONS", "tetrahedron_offsets", "unit_offsets", "halfspaces", "depth", "edge_per_inradius",
           "PACKING_DENSITY", "cluster_radius"]

FORMATIONS = ("regular_tetrahedron", "cube", "octahedron", "random", "explicit")
"""``leaders.formation``."""

_EDGE_PER_INRADIUS = {"regular_tetrahedron": 2.0 * math.sqrt(6.0), "cube": 2.0, "octahedron": math.sqrt(6.0)}
_RANDOM_ATTEMPTS = 1000

PACKING_DENSITY = 0.3
"""phi of the packing rule (:func:`cluster_radius`): the fraction of the ball round p^d that the
followers' eq. (8) spheres (diameter d_r) fill once gathered. Calibrated on paper-tuned (5 followers
reach 0.46 m from p^d, the rule says 0.466 m; docs/discretization.md, 'Beyond the paper's graph'),
below random close packing (0.64): the cluster is loose and p^d is not at its centre."""


def tetrahedron_offsets(edge: float) -> np.ndarray:
    """Vertices of a regular tetrahedron of edge `edge` [m] about its centroid, (4, 3) [m; world].

    Fixed orientation: leader 0 is the apex straight up (+z), leaders 1..3 the
    horizontal base, leader 1 on +x. Circumradius edge*sqrt(6)/4.
    """
    r = edge * math.sqrt(6.0) / 4.0
    rho = edge / math.sqrt(3.0)  # base circumradius
    ang = np.array([0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0])
    base = np.column_stack([rho * np.cos(ang), rho * np.sin(ang), np.full(3, -r / 3.0)])
    off = np.vstack([[0.0, 0.0, r], base])
    # Remove the ~1e-16 rounding residue so the centroid is the centre exactly.
    return off - off.mean(axis=0)


def edge_per_inradius(kind: str) -> float:
    """Edge / inradius of a regular solid: 2 sqrt 6 (tetrahedron), 2 (cube), sqrt 6 (octahedron)."""
    return _EDGE_PER_INRADIUS[kind]


def unit_offsets(kind: str, *, count: int = 0, seed: int = 0, roundness: float = 0.3) -> np.ndarray:
    """The formation at inradius 1 about its centroid, (M, 3).

    random: ``count`` points uniform on a sphere (all extreme, so the hull has every one as a vertex),
    redrawn until the centroid's depth is at least ``roundness`` times the largest vertex distance
    (the regular tetrahedron has 1/3, cube and octahedron 1/sqrt 3), then scaled to depth 1.
    """
    if kind in _EDGE_PER_INRADIUS:
        edge = _EDGE_PER_INRADIUS[kind]
        if kind == "regular_tetrahedron":
            return tetrahedron_offsets(edge)
        if kind == "cube":
            return np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)]) * edge / 2.0
        a = edge / math.sqrt(2.0)
        return np.vstack([np.eye(3), -np.eye(3)]) * a
    if kind != "random":
        raise ValueError(f"leaders.formation: {kind!r} has no unit shape")
    rng = np.random.default_rng(seed)
    for _ in range(_RANDOM_ATTEMPTS):
        pts = rng.normal(size=(count, 3))
        pts /= np.linalg.norm(pts, axis=1, keepdims=True)
        pts -= pts.mean(axis=0)
        d = depth(np.zeros(3), halfspaces(pts))
        if d >= roundness * np.linalg.norm(pts, axis=1).max():
            return pts / d
    raise ValueError(f"leaders.roundness: no {count} random points in {_RANDOM_ATTEMPTS} draws reach a centre depth "
                     f"of {roundness:g} x their circumradius (lower it or add leaders)")


def halfspaces(vertices: np.ndarray) -> np.ndarray:
    """The hull's faces as rows (n, c), |n| = 1, with n . x + c < 0 strictly inside, (F, 4).

    Raises ValueError for a flat hull (no interior)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if v.shape[0] < 4:
        raise ValueError(f"a hull in 3D needs 4 vertices, got {v.shape[0]}")
    if v.shape[0] == 4:
        return _tetrahedron_faces(v)
    from scipy.spatial import ConvexHull, QhullError  # qhull for M > 4 only: a follower process loads no scipy

    try:
        return ConvexHull(v).equations
    except QhullError:
        raise ValueError("the leaders are coplanar: their hull has no interior") from None


def _tetrahedron_faces(v: np.ndarray) -> np.ndarray:
    """:func:`halfspaces` of four vertices: each face's unit outward normal from the other three (found on
    the vertices scaled to unit size about their mean, so no size overflows or underflows the cross product)."""
    centre = v.mean(axis=0)
    scale = float(np.abs(v - centre).max())
    if not (math.isfinite(scale) and scale > 0.0):
        raise ValueError("the leaders' coordinates are coincident or out of float range")
    u = (v - centre) / scale
    rows = []
    for m in range(4):
        a, b, c = (u[k] for k in range(4) if k != m)
        n = np.cross(b - a, c - a)
        size = float(np.linalg.norm(n))
        if size <= 1e-12:
            raise ValueError("the leaders are coplanar: their hull has no interior")
        n = n / size
        if float(n @ (u[m] - a)) > 0.0:
            n = -n
        if abs(float(n @ (u[m] - a))) <= 1e-12:
            raise ValueError("the leaders are coplanar: their hull has no interior")
        va = v[[k for k in range(4) if k != m][0]]
        rows.append((*n, -float(n @ va)))
    return np.array(rows)


def depth(point: np.ndarray, faces: np.ndarray) -> float:
    """Distance from ``point`` to the nearest face of the hull ``faces`` (negative outside) [m]."""
    return float(-(faces[:, :3] @ np.asarray(point, dtype=np.float64) + faces[:, 3]).max())


def cluster_radius(followers: int, detection_radius_m: float) -> float:
    """The packing rule: how far from p^d the followers reach once gathered [m].

    Eq. (8) holds them about d_r apart round the common p^d (Theorem 1), so N spheres of diameter
    d_r fill a fraction PACKING_DENSITY of a ball of radius r + d_r / 2 round it:
    r = (d_r / 2) ((N / phi)^(1/3) - 1); 0 for one follower."""
    if followers <= 1:
        return 0.0
    return detection_radius_m / 2.0 * ((followers / PACKING_DENSITY) ** (1.0 / 3.0) - 1.0)
