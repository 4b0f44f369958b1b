"""Kinematics that never cross walls: robots toward waypoints, targets at random.

Both move along straight segments and stop short of the first blocked cell
(occupied, unknown in the ground truth, or off the map), using the exact
segment traversal of ``world.raycast``.
"""

from __future__ import annotations

import numpy as np

from protocol.grid import GridGeometry
from world.raycast import first_blocked_t

# Stop this far (in units of the segment parameter, scaled to cells) before a wall.
_BACKOFF_CELLS = 1e-6


def clear_fraction(blocked: np.ndarray, geometry: GridGeometry, a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
    """For segments a->b (S, 2) [m]: the largest t in [0, 1] such that a->a+t(b-a) is clear.

    1.0 means the whole segment is clear of blocked cells.
    """
    a_m = np.atleast_2d(np.asarray(a_m, dtype=float))
    b_m = np.atleast_2d(np.asarray(b_m, dtype=float))
    o = np.asarray(geometry.origin_m)
    a_u = (a_m - o) / geometry.resolution_m
    b_u = (b_m - o) / geometry.resolution_m
    t_hit = first_blocked_t(blocked, a_u, b_u)
    length_u = np.linalg.norm(b_u - a_u, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        back = np.where(length_u > 0, _BACKOFF_CELLS / length_u, 0.0)
    return np.where(np.isfinite(t_hit), np.clip(t_hit - back, 0.0, 1.0), 1.0)


def step_towards(
    blocked: np.ndarray,
    geometry: GridGeometry,
    pose_m: np.ndarray,
    waypoint_m: np.ndarray,
    max_step_m: float | np.ndarray,
) -> np.ndarray:
    """New positions (S, 2): move each pose toward its waypoint by at most ``max_step_m``.

    ``max_step_m = v_max * dt``. The move is cut short before any blocked
    cell, so a robot never passes through a wall.
    """
    pose_m = np.atleast_2d(np.asarray(pose_m, dtype=float))
    waypoint_m = np.atleast_2d(np.asarray(waypoint_m, dtype=float))
    delta = waypoint_m - pose_m
    dist = np.linalg.norm(delta, axis=1)
    scale = np.where(dist > max_step_m, np.asarray(max_step_m) / np.maximum(dist, 1e-300), 1.0)
    target = pose_m + delta * scale[:, None]
    t = clear_fraction(blocked, geometry, pose_m, target)
    return pose_m + (target - pose_m) * t[:, None]
