"""Tests of the built-in maps (world/building.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.spatial.distance import pdist

from protocol.errors import ConfigError, MapError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from world.building import (
    builtin_map,
    paper_map,
    procedural_building,
    start_poses,
    wall_thickness_cells,
)
from world.grid import OccupancyGrid

ROOM_CENTRES_M = [(x, y) for x in (22.5, 77.5) for y in (17.0, 50.0, 83.0)]


def thin_wall_cells(cells: np.ndarray) -> int:
    """Occupied cells with free space on two opposite sides, plus diagonal gaps
    (2x2 checkerboards) that a ray could slip through."""
    occ, free = cells == OCCUPIED, cells == FREE
    across_x = occ[:, 1:-1] & free[:, :-2] & free[:, 2:]
    across_y = occ[1:-1, :] & free[:-2, :] & free[2:, :]
    checker = (occ[:-1, :-1] & occ[1:, 1:] & free[:-1, 1:] & free[1:, :-1]) | (
        free[:-1, :-1] & free[1:, 1:] & occ[:-1, 1:] & occ[1:, :-1]
    )
    return int(across_x.sum() + across_y.sum() + checker.sum())


def cell_of(grid: OccupancyGrid, xy_m: tuple[float, float]) -> tuple[int, int]:
    ix, iy = grid.geometry.world_to_cell(np.asarray(xy_m))
    return int(iy), int(ix)


# -- the paper map ------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper() -> OccupancyGrid:
    return paper_map()


def test_paper_map_geometry(paper):
    assert paper.name == "paper"
    assert paper.geometry == GridGeometry(0.5, (0.0, 0.0), (200, 200))
    assert paper.geometry.extent_m == (0.0, 100.0, 0.0, 100.0)
    assert not (paper.cells == UNKNOWN).any()
    assert paper.start_m == (50.0, 3.0)
    assert paper.is_free(np.array(paper.start_m))


def test_paper_outer_wall_is_closed(paper):
    t = wall_thickness_cells(0.5)
    for band in (paper.cells[:t], paper.cells[-t:], paper.cells[:, :t], paper.cells[:, -t:]):
        assert (band == OCCUPIED).all()


def test_paper_corridor_runs_full_height(paper):
    ys = np.arange(2.0, 98.0 + 1e-9, 0.25)
    for x in (46.0, 50.0, 54.0):
        points = np.stack([np.full_like(ys, x), ys], axis=-1)
        assert paper.is_free(points).all()
    # ... and is between walls at about x = 44 m and x = 56 m (away from the doors).
    iy, ix = cell_of(paper, (50.0, 25.0))
    row = paper.cells[iy]
    left = ix - np.argmax(row[ix::-1] != FREE) + 1  # first free cell of the run through x = 50 m
    right = ix + np.argmax(row[ix:] != FREE)  # one past its last
    assert (left * 0.5, right * 0.5) == (45.0, 55.0)
    assert (row[left - 2 : left] == OCCUPIED).all() and (row[right : right + 2] == OCCUPIED).all()


def test_paper_room_centres_are_free(paper):
    assert paper.is_free(np.array(ROOM_CENTRES_M)).all()


def test_paper_walls_between_rooms(paper):
    # Between the bottom and middle rooms, and middle and top, on each side.
    for x in (10.0, 22.5, 40.0, 60.0, 77.5, 95.0):
        for y0, y1 in ((17.0, 50.0), (50.0, 83.0)):
            ys = np.arange(y0, y1, 0.1)
            states = paper.state_at(np.stack([np.full_like(ys, x), ys], axis=-1))
            assert (states == OCCUPIED).any(), (x, y0, y1)
    # Between each room and the corridor, away from the door.
    for y in (5.0, 28.0, 40.0, 60.0, 72.0, 95.0):
        for x0, x1 in ((22.5, 50.0), (50.0, 77.5)):
            xs = np.arange(x0, x1, 0.1)
            states = paper.state_at(np.stack([xs, np.full_like(xs, y)], axis=-1))
            assert (states == OCCUPIED).any(), (y, x0, x1)


def test_paper_each_room_has_exactly_one_door_onto_the_corridor(paper):
    free = paper.free
    corridor = np.zeros_like(free)
    lo, hi = cell_of(paper, (45.0, 0.0))[1], cell_of(paper, (55.0, 0.0))[1]
    corridor[:, lo:hi] = free[:, lo:hi]
    assert free[2:-2, lo:hi].all()
    rooms, n_rooms = ndimage.label(free & ~corridor)
    assert n_rooms == 6
    centre_labels = {rooms[cell_of(paper, c)] for c in ROOM_CENTRES_M}
    assert centre_labels == set(range(1, 7))
    touching_corridor = ndimage.binary_dilation(corridor) & ~corridor
    for label in range(1, 7):
        doorway = touching_corridor & (rooms == label)
        parts, n_doors = ndimage.label(doorway)
        assert n_doors == 1, label
        assert doorway.sum() * paper.resolution_m == pytest.approx(3.0)


def test_paper_door_is_at_the_room_middle(paper):
    for (x, y) in ROOM_CENTRES_M:
        wall_x = 44.5 if x < 50 else 55.5
        assert paper.is_free(np.array([wall_x, y])), (x, y)
        assert not paper.is_free(np.array([wall_x, y + 3.0])), (x, y)
        assert not paper.is_free(np.array([wall_x, y - 3.0])), (x, y)


@pytest.mark.parametrize("resolution_m", [0.1, 0.25, 0.3, 0.5, 0.7, 1.0, 2.0])
def test_paper_all_free_reachable_and_walls_thick(resolution_m):
    grid = paper_map(resolution_m)
    assert grid.geometry.shape == (round(100 / resolution_m),) * 2
    np.testing.assert_array_equal(grid.reachable_free(), grid.free)
    assert thin_wall_cells(grid.cells) == 0
    assert grid.is_free(np.array([[50.0, 2.0 + resolution_m * 2], [50.0, 98.0 - resolution_m * 2]])).all()
    assert grid.is_free(np.array(ROOM_CENTRES_M)).all()


def test_paper_wall_thickness_in_cells():
    assert wall_thickness_cells(0.5) == 2
    assert wall_thickness_cells(0.25) == 4
    assert wall_thickness_cells(1.0) == 2
    assert wall_thickness_cells(0.3) == 4
    assert wall_thickness_cells(0.05) == 20
    grid = paper_map(0.25)
    row = grid.cells[cell_of(grid, (0.0, 25.0))[0]]
    assert (row[170:180] == OCCUPIED).sum() == 4  # the wall at x = 44 m, 1 m thick


@pytest.mark.parametrize("resolution_m", [0.0, -0.5, float("nan"), float("inf"), 5.0, "fine"])
def test_bad_resolution(resolution_m):
    with pytest.raises(ConfigError, match="resolution_m"):
        paper_map(resolution_m)
    with pytest.raises(ConfigError, match="resolution_m"):
        procedural_building(0, resolution_m=resolution_m)


# -- start poses --------------------------------------------------------------------


def check_poses(grid: OccupancyGrid, poses: np.ndarray, n: int, spacing_m: float) -> None:
    assert poses.shape == (n, 2)
    assert np.isfinite(poses).all()
    reachable = grid.reachable_free()
    ixy = grid.geometry.world_to_cell(poses)
    assert grid.geometry.inside(ixy).all()
    assert reachable[ixy[:, 1], ixy[:, 0]].all()
    if n > 1:
        assert pdist(poses).min() >= spacing_m / 2


def test_start_poses_for_twenty_robots_on_the_paper_map(paper):
    poses = start_poses(paper, 20)
    check_poses(paper, poses, 20, 1.0)
    assert pdist(poses).min() == pytest.approx(1.0)
    np.testing.assert_array_equal(poses[0], paper.start_m)
    assert np.hypot(*(poses - paper.start_m).T).max() <= 4.0
    # Kept off the walls: the bottom wall ends at y = 1 m, the corridor walls at 45 m and 55 m.
    assert poses[:, 1].min() >= 1.5 and 45.5 <= poses[:, 0].min() and poses[:, 0].max() <= 54.5
    np.testing.assert_array_equal(start_poses(paper, 20), poses)


def test_start_poses_are_a_prefix_of_each_other(paper):
    np.testing.assert_array_equal(start_poses(paper, 5), start_poses(paper, 20)[:5])


def test_start_poses_with_rng_are_jittered_reproducibly(paper):
    plain = start_poses(paper, 20)
    a = start_poses(paper, 20, rng=np.random.default_rng(3))
    b = start_poses(paper, 20, rng=3)
    check_poses(paper, a, 20, 1.0)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, plain)
    assert np.abs(a - plain).max() < 0.25
    assert not np.array_equal(a, start_poses(paper, 20, rng=4))


@given(
    n=st.integers(0, 40),
    spacing_m=st.sampled_from([0.3, 0.5, 1.0, 1.7, 3.0]),
    seed=st.none() | st.integers(0, 2**32 - 1),
)
@settings(max_examples=25, deadline=None)
def test_start_poses_property(paper, n, spacing_m, seed):
    poses = start_poses(paper, n, spacing_m=spacing_m, rng=seed)
    check_poses(paper, poses, n, spacing_m)


def test_start_poses_on_procedural_maps():
    for seed in range(5):
        grid = procedural_building(seed)
        poses = start_poses(grid, 20, rng=seed)
        check_poses(grid, poses, 20, 1.0)
        assert np.hypot(*(poses - grid.start_m).T).max() <= 10.0


def test_start_poses_fall_back_near_walls_and_fail_when_full():
    cells = np.full((6, 6), OCCUPIED, dtype=np.int8)
    cells[2:4, 1:5] = FREE  # a 2 x 4 cell (1 m x 2 m) pocket
    grid = OccupancyGrid(GridGeometry(0.5, (0.0, 0.0), cells.shape), cells, start_m=(1.25, 1.25))
    poses = start_poses(grid, 8, spacing_m=0.5)
    check_poses(grid, poses, 8, 0.5)
    with pytest.raises(ConfigError, match="only 8 start points"):
        start_poses(grid, 9, spacing_m=0.5)


def test_start_poses_bad_arguments(paper):
    with pytest.raises(ConfigError, match="n"):
        start_poses(paper, -1)
    with pytest.raises(ConfigError, match="n"):
        start_poses(paper, 2.5)
    with pytest.raises(ConfigError, match="spacing_m"):
        start_poses(paper, 3, spacing_m=0.0)
    no_start = OccupancyGrid(paper.geometry, paper.cells)
    with pytest.raises(MapError, match="no start"):
        start_poses(no_start, 3)


# -- procedural buildings ------------------------------------------------------------


@pytest.mark.parametrize("seed", range(20))
def test_procedural_building_is_connected_and_closed(seed):
    grid = procedural_building(seed)
    assert grid.name == f"procedural-{seed}"
    assert grid.geometry == GridGeometry(0.5, (0.0, 0.0), (120, 120))
    assert not (grid.cells == UNKNOWN).any()
    assert grid.is_free(np.array(grid.start_m))
    np.testing.assert_array_equal(grid.reachable_free(), grid.free)
    t = wall_thickness_cells(0.5)
    for band in (grid.cells[:t], grid.cells[-t:], grid.cells[:, :t], grid.cells[:, -t:]):
        assert (band == OCCUPIED).all()
    assert thin_wall_cells(grid.cells) == 0
    # It has inner walls (several rooms), but is mostly free.
    inner = grid.cells[t:-t, t:-t]
    assert 0.05 < (inner == OCCUPIED).mean() < 0.4
    # Start near the bottom middle.
    assert abs(grid.start_m[0] - 30.0) < 10.0 and grid.start_m[1] < 10.0


def test_procedural_building_has_rooms():
    # Free space minus the doorways splits into several rooms: erode away the doors
    # (at most 3 m = 6 cells wide) and count what is left.
    for seed in range(5):
        grid = procedural_building(seed)
        cores, n = ndimage.label(ndimage.binary_erosion(grid.free, iterations=4))
        assert n >= 4, seed


def test_procedural_building_is_deterministic_and_varies():
    grids = [procedural_building(seed) for seed in range(10)]
    for seed, grid in enumerate(grids):
        np.testing.assert_array_equal(procedural_building(seed).cells, grid.cells)
        assert procedural_building(seed).start_m == grid.start_m
    distinct = {grid.cells.tobytes() for grid in grids}
    assert len(distinct) == 10


def test_procedural_building_uses_only_its_own_rng():
    np.random.seed(1234)
    expected = np.random.random(3)
    np.random.seed(1234)
    procedural_building(5)
    np.testing.assert_array_equal(np.random.random(3), expected)


@given(
    seed=st.integers(0, 2**32 - 1),
    width_m=st.floats(20.0, 90.0),
    height_m=st.floats(20.0, 90.0),
    resolution_m=st.sampled_from([0.25, 0.5, 1.0]),
    corridor=st.booleans(),
)
@settings(max_examples=30, deadline=None)
def test_procedural_building_property(seed, width_m, height_m, resolution_m, corridor):
    grid = procedural_building(seed, (width_m, height_m), resolution_m, corridor=corridor)
    assert grid.geometry.shape == (round(height_m / resolution_m), round(width_m / resolution_m))
    assert not (grid.cells == UNKNOWN).any()
    np.testing.assert_array_equal(grid.reachable_free(), grid.free)
    assert thin_wall_cells(grid.cells) == 0


def test_procedural_building_options():
    small = procedural_building(1, size_m=(12.0, 12.0))
    np.testing.assert_array_equal(small.reachable_free(), small.free)
    open_plan = procedural_building(2, min_room_m=40.0, corridor=False)
    assert (open_plan.cells[2:-2, 2:-2] == FREE).all()  # one room: nothing to split
    with pytest.raises(ConfigError, match="size_m"):
        procedural_building(0, size_m=(5.0, 60.0))
    with pytest.raises(ConfigError, match="door_width_m"):
        procedural_building(0, door_width_m=(3.0, 2.0))
    for seed in (-1, 1.5, "3", True):
        with pytest.raises(ConfigError, match="seed"):
            procedural_building(seed)  # type: ignore[arg-type]


# -- by name -------------------------------------------------------------------------


def test_builtin_map_by_name():
    paper = builtin_map("paper")
    assert paper.name == "paper"
    np.testing.assert_array_equal(paper.cells, paper_map().cells)
    assert builtin_map("paper", resolution_m=1.0).geometry.shape == (100, 100)
    proc = builtin_map("procedural:7")
    assert proc.name == "procedural-7"
    np.testing.assert_array_equal(proc.cells, procedural_building(7).cells)
    assert builtin_map("procedural:7", resolution_m=0.25).resolution_m == 0.25


@pytest.mark.parametrize("name", ["", "office", "Paper", "procedural", "procedural:", "procedural:x", "procedural:-1"])
def test_builtin_map_unknown_names(name):
    with pytest.raises(MapError) as info:
        builtin_map(name)
    assert repr(name) in str(info.value)


def test_builtin_map_name_must_be_a_string():
    with pytest.raises(MapError, match="string"):
        builtin_map(3)  # type: ignore[arg-type]


def test_start_poses_on_a_fine_ros_map():
    from pathlib import Path

    from world.rosmap import load_ros_map

    intel = load_ros_map(Path(__file__).parent / "data" / "intel" / "intel.yaml")
    clearance = ndimage.distance_transform_edt(intel.free)
    iy, ix = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    start = tuple(float(v) for v in intel.geometry.cell_to_world(np.array([ix, iy])))
    grid = OccupancyGrid(intel.geometry, intel.cells, start_m=start)
    poses = start_poses(grid, 20)
    check_poses(grid, poses, 20, 1.0)
    assert np.hypot(*(poses - start).T).max() <= 8.0  # narrow corridors: the fleet strings out


def test_spread_poses_cover_the_building_far_apart_and_deterministically():
    from world.building import spread_poses

    grid = builtin_map("procedural:0:107x107", resolution_m=1.0)
    poses = spread_poses(grid, 20)
    check_poses(grid, poses, 20, 1.0)
    np.testing.assert_array_equal(poses, spread_poses(grid, 20))
    np.testing.assert_array_equal(poses[:5], spread_poses(grid, 5))  # farthest-point order: prefixes
    assert np.hypot(*(poses[0] - grid.start_m)) < 1.5  # the roomy cell nearest the start
    # Spread, not packed: 20 robots over ~8500 m^2 sit about sqrt(8500 / 20) ~ 21 m apart; a packed
    # start (start_poses) keeps them within a few metres.
    nearest = np.sort(np.hypot(*(poses[:, None] - poses[None]).transpose(2, 0, 1)), axis=1)[:, 1]
    assert nearest.min() > 10.0, nearest.min()
    assert pdist(start_poses(grid, 20)).max() < 10.0
    with pytest.raises(ConfigError, match="spread"):
        spread_poses(grid, 10**6)
