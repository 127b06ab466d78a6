"""The simulated world (plant, leaders, sensors) and its server."""

from sim_server.world import (
    Disturbance,
    LeaderTrajectory,
    World,
    hull_centre,
    hull_inradius,
    initial_follower_positions,
    inside_hull,
    pairwise_min_distance,
    tetrahedron_offsets,
)

__all__ = [
    "Disturbance",
    "LeaderTrajectory",
    "World",
    "hull_centre",
    "hull_inradius",
    "initial_follower_positions",
    "inside_hull",
    "pairwise_min_distance",
    "tetrahedron_offsets",
]
