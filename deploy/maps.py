"""Turn a map argument (``paper``, ``procedural:SEED`` or a ROS ``FILE.yaml``) into a grid."""

from __future__ import annotations

import numpy as np

from world.building import builtin_map, start_poses
from world.grid import OccupancyGrid, with_default_start
from world.rosmap import load_ros_map

DEFAULT_RESOLUTION_M = 1.0  # grid cell size of built-in maps [m]


def load_map(spec: str, resolution_m: float = DEFAULT_RESOLUTION_M) -> OccupancyGrid:
    """The ground-truth grid named by ``spec``, always with a start point."""
    if spec.endswith((".yaml", ".yml")):
        return with_default_start(load_ros_map(spec))
    return with_default_start(builtin_map(spec, resolution_m=resolution_m))


def fleet_starts(grid: OccupancyGrid, n: int) -> np.ndarray:
    """Start poses (n, 2) [m] of robots 0..n-1, packed around the map's start."""
    return start_poses(grid, n)
