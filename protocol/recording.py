"""The Rerun recording contract: entity paths, timelines, part files (the loggers: protocol.plumbing.rerun_log).

One run is one Rerun recording: application id ``"corral"``, recording id = the run id; each
process writes its own part file (:func:`part_path`), merged into one ``.rrd`` at the end.
Timelines: ``sim_time`` (duration, seconds of simulated time) and ``step`` (sequence, the control
step k). Entity paths are in :class:`Paths`; follower ids are 0-based in the API and 1-based in
paths (``/followers/f1`` is follower 0), as the paper prints them.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["APP_ID", "SIM_TIME", "STEP", "Paths", "FOLLOWER_LEAVES", "RERUN_MODES", "part_path", "follower_colour",
           "PALETTE"]

APP_ID = "corral"
SIM_TIME = "sim_time"
STEP = "step"

# matplotlib's tab10, so the recording and the PNG figures colour follower i alike
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
BLACK, GREY, BLUE, RED = (0, 0, 0), (128, 128, 128), (31, 119, 180), (214, 39, 40)


def follower_colour(i: int) -> tuple[int, int, int]:
    return PALETTE[i % len(PALETTE)]


class Paths:
    """Every entity path of a corral recording (the one place they are spelled)."""

    WORLD = "/world"
    LEADERS = "/world/leaders"
    """Points3D (M): leader centres, radius R."""
    HULL = "/world/hull"
    """LineStrips3D: the leaders' convex hull (the tetrahedron's edges)."""
    FOLLOWERS = "/world/followers"
    """Points3D (N): follower centres, radius R, labelled f1..fN."""
    DETECTION_RADIUS = "/world/detection_radius"
    """Ellipsoids3D (N): a sphere of radius d_r around each follower (it detects what is inside)."""
    TRAILS = "/world/trails"
    """LineStrips3D (N): each follower's last few seconds."""
    CENTRE = "/world/centre"
    """Points3D (1): the hull's centre (formation centre)."""
    CENTRE_TRAJECTORY = "/world/centre_trajectory"
    """LineStrips3D (1): the centre's path."""
    EVENTS = "/world/events"
    """TextLog: collisions (centre distance < 2R) and near misses."""
    METRICS = "/metrics"
    MAX_CENTRE_DISTANCE = "/metrics/max_centre_distance"
    """Fig. 5: max_i |p_i - c| [m]."""
    INRADIUS = "/metrics/inradius"
    """Figs. 5, 8: the hull's inradius [m] (below it a point is inside the hull)."""
    MIN_DISTANCE = "/metrics/min_distance"
    """Fig. 7: minimum centre distance over follower-follower and follower-leader pairs [m]."""
    TWO_R = "/metrics/two_r"
    """Fig. 7: 2R [m]."""
    ESTIMATE_DISTANCE = "/metrics/estimate_distance"
    """Fig. 8: |p_i^d - c| for every follower (N series) [m]."""
    FOLLOWERS_ROOT = "/followers"

    @staticmethod
    def follower(i: int, leaf: str = "") -> str:
        """Follower i's (0-based) entity, e.g. follower(0, "distance") == "/followers/f1/distance".

        Leaves: estimate (Points3D p^d), funnel (Ellipsoids3D: the sphere of radius rho^d around p^d,
        inside which p_i must stay: e^d < rho^d), detections (Points3D (K)), distance (Scalars [e^d, rho^d]),
        velocity (Scalars [e^v, rho^v]), command (Scalars u, 3 axes), repulsion (Scalars v_col,
        3 axes), consensus_ratio (Scalars), events (TextLog: funnel breaches and recoveries);
        per G^f edge, ``consensus/f<j>`` (Scalars [|e_ij,x|, |e_ij,y|, |e_ij,z|, rho_ij,x, rho_ij,y,
        rho_ij,z]: the consensus errors p_i^d - p_j^d inside their element-wise funnels, eq. 2).
        """
        base = f"/followers/f{i + 1}"
        return f"{base}/{leaf}" if leaf else base


FOLLOWER_LEAVES = ("estimate", "funnel", "detections", "distance", "velocity", "command", "repulsion",
                   "consensus_ratio", "events")


# ---- streams and files ------------------------------------------------------------------
def part_path(out: Path, role: str) -> Path:
    """Where process ``role`` (``world``, ``follower3``, ``inprocess`` ...) saves its part of run ``out``."""
    return Path(out) / "rerun" / f"{role}.rrd"


RERUN_MODES = ("off", "save", "spawn", "connect")
"""``--rerun``: off; save each process's part and merge them into OUT/recording.rrd (default);
spawn a viewer and stream to it; connect to a viewer or aggregator at a URL."""
