"""Unknown cells of a map (a SLAM map's grey) in the simulated world: walls, seen and reported as occupied."""

from __future__ import annotations

import numpy as np

from deploy.maps import fleet_starts, load_map
from protocol import codec
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from world.grid import OccupancyGrid
from world.sim import World


def _grid():
    # 20 x 20 cells of 1 m: a free room, an unknown strip across it at x = 10, free again beyond.
    cells = np.full((20, 20), FREE, np.int8)
    cells[:, 10] = UNKNOWN
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = OCCUPIED
    return OccupancyGrid(GridGeometry(1.0, (0.0, 0.0), cells.shape), cells, start_m=(5.5, 10.5))


def test_unknown_cells_block_the_view_and_motion_and_are_reported_as_occupied():
    grid = _grid()
    world = World(grid, np.array([[8.5, 10.5]]), seed=0)
    r = world.reading(0)
    seen = dict(zip(r.seen_cells.tolist(), r.seen_states.tolist()))
    g = grid.geometry
    assert set(seen.values()) <= {FREE, OCCUPIED}
    strip = g.flat(np.array([10, 10]))
    assert seen[int(strip)] == OCCUPIED  # the unknown cell itself is seen, as a wall
    beyond = g.flat(np.array([12, 10]))
    assert int(beyond) not in seen  # nothing is seen through it
    codec.encode(r)  # a reading with unknown cells used to fail validation here
    world.advance({0: np.array([15.5, 10.5])})
    assert world.poses_m[0][0] < 10.0  # it does not drive into or through the unknown strip
    assert not world.reachable[:, 10:].any()  # and the far side is not free space to explore


def test_a_reading_on_the_intel_slam_map_encodes():
    grid = load_map("tests/data/intel/intel.yaml")
    assert (grid.cells == UNKNOWN).any()
    world = World(grid, fleet_starts(grid, 2), seed=0)
    for i in world.robots:
        r = world.reading(i)
        assert set(np.unique(r.seen_states).tolist()) <= {FREE, OCCUPIED}
        codec.encode(r)
