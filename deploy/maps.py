"""Turn a map argument (``paper``, ``procedural:SEED`` or a ROS ``FILE.yaml``) into the mission's grid.

A ROS map is simulated at the mission resolution by the rule of
``world.resolution`` (free space only shrinks); by default at the coarsest
multiple of its resolution that keeps its building (cuts off at most
``BUILDING_TOLERANCE`` of its free area), at most ``DEFAULT_RESOLUTION_M``.
The team enters at ``start_m`` when given (refused on a wall, in unknown
space or in an island), else at the map's own start, else at the most open
free cell of the largest free region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from world.building import builtin_map, spread_poses, start_poses
from world.grid import OccupancyGrid, with_default_start
from world.resolution import CutOff, check_start, coarsen, coarsest_keeping, cut_off
from world.rosmap import load_ros_map

DEFAULT_RESOLUTION_M = 1.0  # grid cell size of built-in maps, and the coarsest default for a ROS map [m]


@dataclass(frozen=True)
class MissionMap:
    grid: OccupancyGrid  # at the mission resolution, with the start
    cut: CutOff | None = None  # a ROS map: what the mission resolution does to its building
    keeping_resolution_m: float | None = None  # a ROS map: its resolution if it keeps the building, else the coarsest that does

    def report(self) -> dict:
        """For the run's summary: the resolution, the start, and what the resolution cut off."""
        g = self.grid
        out = {"resolution_m": g.resolution_m, "shape": list(g.geometry.shape), "start_m": list(g.start_m),
               "reachable_free_m2": float(g.reachable_free().sum()) * g.resolution_m ** 2}
        if self.cut is not None:
            c = self.cut
            out.update(map_resolution_m=c.map_resolution_m, building_m2=c.building_m2, kept_m2=c.kept_m2,
                       cut_off_m2=c.cut_off_m2, cut_off_fraction=c.cut_off_fraction,
                       keeps_building=c.keeps_building, keeping_resolution_m=self.keeping_resolution_m)
        return out

    def warning(self) -> str:
        """What the user must hear about the resolution, or ''."""
        c = self.cut
        if c is None or c.keeps_building:
            return ""
        return (f"map {self.grid.name} at {c.resolution_m:g} m cuts off {c.cut_off_m2:.1f} m^2 "
                f"({100 * c.cut_off_fraction:.1f} %) of the building's {c.building_m2:.1f} m^2 of free space "
                f"(a narrow passage closed); {self.keeping_resolution_m:g} m keeps it")


def load_mission_map(spec: str, resolution_m: float | None = None,
                     start_m: tuple[float, float] | None = None) -> MissionMap:
    """The ground-truth grid named by ``spec`` at the mission resolution, always with a start point."""
    if spec.endswith((".yaml", ".yml")):
        fine = load_ros_map(spec)
        if resolution_m is None:
            grid, cut = coarsest_keeping(fine, DEFAULT_RESOLUTION_M)
            keeping = grid.resolution_m
        else:
            grid = coarsen(fine, resolution_m)
            cut = cut_off(fine, grid)
            # The resolution to name in the warning (only searched for when this one cuts the building).
            keeping = grid.resolution_m if cut.keeps_building else \
                coarsest_keeping(fine, DEFAULT_RESOLUTION_M)[0].resolution_m
    else:
        grid = builtin_map(spec, resolution_m=resolution_m or DEFAULT_RESOLUTION_M)
        cut = keeping = None
    if start_m is not None:
        start = check_start(grid, start_m)
        grid = OccupancyGrid(grid.geometry, grid.cells, start_m=start, name=grid.name)
    return MissionMap(with_default_start(grid), cut, keeping)


def load_map(spec: str, resolution_m: float | None = None,
             start_m: tuple[float, float] | None = None) -> OccupancyGrid:
    """The grid of :func:`load_mission_map`."""
    return load_mission_map(spec, resolution_m, start_m).grid


def fleet_starts(grid: OccupancyGrid, n: int, deployment: str = "entrance") -> np.ndarray:
    """Start poses (n, 2) [m] of robots 0..n-1: packed around the map's start (``"entrance"``), or spread
    over the building's free space by farthest-point sampling (``"spread"``, ``world.building.spread_poses``)."""
    return spread_poses(grid, n) if deployment == "spread" else start_poses(grid, n)
