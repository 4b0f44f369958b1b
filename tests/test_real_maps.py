"""Real mapping output end to end: unknown space, islands, fine resolution, where the team enters.

The pure rules (``world.resolution``, ``deploy.maps``) are tested on small
maps whose answer is known by construction; the Intel SLAM map
(``tests/data/intel``) runs as a short mission through ``scout run``, and
the Málaga campus laser map (``tests/data/malaga``) in memory.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from deploy import scenario as scen
from deploy.maps import fleet_starts, load_mission_map
from protocol.errors import ConfigError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from helpers import assert_nothing_left, pids_of_role, save_ros_map, stop_all, wait_for_steps
from world.grid import OccupancyGrid
from world.resolution import building, check_start, coarsen, coarsest_keeping, cut_off
from world.sim import World, WorldConfig
from world.targets import TargetModel

INTEL = "tests/data/intel/intel.yaml"
MALAGA = "tests/data/malaga/malaga_campus.yaml"


def _fine_building() -> OccupancyGrid:
    """A 0.1 m map, 8 m x 4 m, like a SLAM map: unknown all around the walls, two rooms joined by a
    0.4 m door, an unknown blob (never seen) in the left room, and a walled free island in the right one."""
    c = np.full((60, 100), UNKNOWN, np.int8)  # 6 m x 10 m, mostly outside
    c[10:50, 10:90] = OCCUPIED
    c[11:49, 11:89] = FREE
    c[11:49, 50] = OCCUPIED  # a one-pixel wall between the rooms
    c[28:32, 50] = FREE  # with a 0.4 m door
    c[20:25, 20:25] = UNKNOWN  # the mapper never saw this
    c[35:45, 70:80] = OCCUPIED  # a closed box...
    c[36:44, 71:79] = FREE  # ...with free space inside: an island
    return OccupancyGrid(GridGeometry(0.1, (0.0, 0.0), c.shape), c, name="two rooms")


def test_coarsening_keeps_every_wall_and_frees_a_block_whose_free_cells_are_not_outnumbered_by_unknown():
    cells = _fine_building().cells.copy()
    cells[40, 15] = cells[42, 17] = UNKNOWN  # specks between a laser's ray fans
    fine = OccupancyGrid(GridGeometry(0.1, (0.0, 0.0), cells.shape), cells, name="two rooms, specks")
    coarse = coarsen(fine, 0.5)
    assert coarse.resolution_m == 0.5 and coarse.cells.shape == (12, 20)
    blocks = fine.cells.reshape(12, 5, 20, 5)
    any_occ = (blocks == OCCUPIED).any(axis=(1, 3))
    more_unknown = (blocks == UNKNOWN).sum(axis=(1, 3)) > (blocks == FREE).sum(axis=(1, 3))
    assert np.array_equal(coarse.cells == OCCUPIED, any_occ)  # the one-pixel wall survives
    assert np.array_equal(coarse.cells == UNKNOWN, more_unknown & ~any_occ)
    assert np.array_equal(coarse.cells == FREE, ~more_unknown & ~any_occ)
    assert coarse.cells[8, 3] == FREE  # the block with two specks is free space
    assert (coarse.cells[4:5, 4:5] == UNKNOWN).all()  # the blob the mapper never saw stays unknown
    assert (coarse.cells[0, :] == UNKNOWN).all() and (coarse.cells[:, 0] == UNKNOWN).all()  # the outside too
    # A map whose size is not a multiple: padded with unknown, never with free.
    odd = OccupancyGrid(GridGeometry(0.1, (0.0, 0.0), (7, 7)), np.zeros((7, 7), np.int8))
    assert np.array_equal(coarsen(odd, 0.5).cells, [[FREE, UNKNOWN], [UNKNOWN, UNKNOWN]])


def test_a_resolution_that_closes_a_door_says_how_much_it_cuts_off_and_which_resolution_keeps_it():
    fine = _fine_building()
    coarse = coarsen(fine, 0.5)  # the 0.4 m door closes at 0.5 m: the right room is cut off
    c = cut_off(fine, coarse)
    assert not c.keeps_building
    coarse_free = (coarse.cells == FREE).repeat(5, 0).repeat(5, 1)
    right_room_kept_m2 = float((building(fine) & coarse_free)[:, 51:].sum()) * 0.01
    assert right_room_kept_m2 > 5.0 and c.cut_off_m2 == pytest.approx(right_room_kept_m2)
    best, kept = coarsest_keeping(fine)
    assert kept.keeps_building and best.resolution_m == pytest.approx(0.4)  # the door's own width, aligned
    assert cut_off(fine, coarsen(fine, 0.4)).cut_off_m2 == 0.0


def test_a_resolution_that_is_not_a_multiple_of_the_maps_is_refused_by_name():
    with pytest.raises(ConfigError, match="mission.resolution_m.*whole multiple"):
        coarsen(_fine_building(), 0.25)


def test_a_start_on_a_wall_in_unknown_space_outside_or_in_an_island_is_refused_naming_it():
    grid = coarsen(_fine_building(), 0.4)
    for where, what in (((5.05, 1.5), "on a wall"), ((0.5, 0.5), "unknown space"), ((2.2, 2.2), "unknown space"),
                        ((7.5, 4.0), "island"), ((50.0, 1.0), "outside the map")):
        with pytest.raises(ConfigError, match=f"mission.start_m: .*{what}"):
            check_start(grid, where)
    assert check_start(grid, (3.0, 3.0)) == (3.0, 3.0)


def test_a_ros_map_with_unknown_space_and_an_island_runs_only_in_its_building(tmp_path):
    fine = _fine_building()
    save_ros_map(fine, tmp_path / "rooms.yaml")
    mm = load_mission_map(str(tmp_path / "rooms.yaml"))
    grid = mm.grid
    assert grid.resolution_m == pytest.approx(0.4) and mm.cut.keeps_building
    main = building(grid)
    ix, iy = grid.geometry.world_to_cell(np.array(grid.start_m))
    assert main[iy, ix]  # the default start is in the building
    world = World(grid, fleet_starts(grid, 3), WorldConfig(targets=TargetModel(count=30)), seed=0)
    assert np.array_equal(world.reachable, main)  # not the island, not the unknown blob
    cells = grid.geometry.world_to_cell(world.targets.positions_m)
    assert main[cells[:, 1], cells[:, 0]].all()  # targets only where the team can go
    for _ in range(20):
        world.advance({i: np.array([7.0, 3.0]) for i in world.robots})
        cells = grid.geometry.world_to_cell(world.targets.positions_m)
        assert main[cells[:, 1], cells[:, 0]].all()
        for i in world.robots:
            assert set(np.unique(world.reading(i).seen_states).tolist()) <= {FREE, OCCUPIED}
    assert 0.0 < world.explored_fraction() <= 1.0


def test_the_intel_map_defaults_to_the_coarsest_resolution_that_keeps_its_building():
    mm = load_mission_map(INTEL)
    assert mm.grid.resolution_m == pytest.approx(0.25) and mm.cut.keeps_building
    coarse = load_mission_map(INTEL, resolution_m=0.5)
    assert not coarse.cut.keeps_building and coarse.keeping_resolution_m == pytest.approx(0.25)
    assert "0.25 m keeps it" in coarse.warning() and "cuts off" in coarse.warning()
    with pytest.raises(ConfigError, match=r"mission.start_m: \(0.1, 0.1\) m is in unknown space"):
        scen.resolve_map(scen.with_overrides(scen.Scenario(), mission=dict(map=INTEL, start_m="0.1,0.1")))


def test_the_malaga_laser_map_keeps_its_building_at_0_8_m_and_its_team_keeps_exploring():
    """A 151 m x 219 m laser map, speckled with cells its ray fans never saw. Under "unknown if any"
    the specks were one-cell walls: no resolution coarser than the map's 0.08 m kept the building,
    and at 0.64 m six robots stopped at 19.5 % explored from 45 s on, parked by free pockets no one
    could see. With the majority rule the default is 0.8 m and the team goes on exploring."""
    from deploy.inmemory import InMemoryRun

    sc, mm = scen.resolve_map(scen.with_overrides(scen.Scenario(), mission=dict(map=MALAGA, robots=6, targets=6)))
    assert mm.grid.resolution_m == pytest.approx(0.8) and mm.cut.keeps_building
    world = World(mm.grid, fleet_starts(mm.grid, 6), sc.world_config(), seed=0)
    run = InMemoryRun.create(world, sc.robot_config())
    explored = [run.step().explored for _ in range(80)]
    assert explored[40] > 0.2 and explored[79] > explored[40] + 0.1, explored[::10]


@pytest.mark.process
def test_a_short_mission_on_the_intel_slam_map_explores(tmp_path):
    out = tmp_path / "intel"
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--map", INTEL, "--robots", "4",
                          "--targets", "4", "--duration", "25", "--seed", "0", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] is None and summary["world_exit_code"] == 0
    assert summary["map"]["resolution_m"] == pytest.approx(0.25) and summary["map"]["keeps_building"]
    assert summary["final_explored_fraction"] > 0.15  # 4 robots, 25 s, in a 29 m x 29 m lab
    assert "results:" in res.stdout


@pytest.mark.process
def test_the_supervisor_reports_a_world_that_dies(tmp_path):
    out = tmp_path / "run"
    args = [sys.executable, "-m", "deploy.cli", "run", "--map", "procedural:3", "--robots", "3", "--targets", "2",
            "--duration", "5000", "--seed", "1", "--out", str(out)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        wait_for_steps(out, proc, 3)
        (world,) = pids_of_role(out, "world")
        subprocess.run(["kill", "-9", str(world)], check=True)
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 1
        assert "the world process died: exited with code -9" in stderr
        assert "results:" not in stdout
        summary = json.loads((out / "summary.json").read_text())
        assert summary["failed"]["world"].startswith("exited with code -9")
        assert len((out / "metrics.csv").read_text().splitlines()) > 3  # what was computed is kept
        assert_nothing_left(out)
    finally:
        stop_all(proc, out)


def test_the_last_error_line_of_a_log_is_the_exception_not_what_came_after(tmp_path):
    from deploy.run import _last_line

    log = tmp_path / "world.log"
    log.write_text("INFO scout.world: step 0\nTraceback (most recent call last):\n  File \"x\", line 1\n"
                   "protocol.errors.ProtocolError: seen_states: values must be >= 0\n"
                   "2026-12-15 INFO zenoh: session closed\n")
    assert _last_line(log) == "protocol.errors.ProtocolError: seen_states: values must be >= 0"
