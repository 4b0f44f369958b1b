"""scout bench scale: the buildings grown with the fleet, the end of the exploration phase, and a smoke run."""

from __future__ import annotations

import csv

import numpy as np

from deploy import scale
from world.building import builtin_map


def test_the_building_keeps_the_paper_mission_s_free_area_per_robot():
    for robots in (10, 50, 200):
        spec = scale.building_for(robots, seed=0)
        grid = builtin_map(spec, resolution_m=1.0)
        per_robot = float(np.sum(grid.reachable_free())) / robots
        assert 0.7 * scale.FREE_AREA_PER_ROBOT_M2 < per_robot < 1.3 * scale.FREE_AREA_PER_ROBOT_M2, (spec, per_robot)


def test_the_exploration_phase_ends_at_the_threshold_or_on_a_plateau():
    rising = list(np.linspace(0.0, 0.9, 200))
    assert not scale.exploration_over(rising, 0.95)
    assert scale.exploration_over(rising + [0.96], 0.95)
    plateau = rising + [0.9] * scale.PLATEAU_STEPS
    assert not scale.exploration_over(plateau[:-1], 0.95) and scale.exploration_over(plateau, 0.95)
    assert not scale.exploration_over([0.1] * scale.PLATEAU_STEPS, 0.95)  # too early to call a plateau


def test_a_small_scale_run_writes_its_table_and_plot(tmp_path, capsys):
    assert scale.main([4], ["inmemory"], seed=0, explored=0.9, window=3, max_steps=400, out=tmp_path,
                      agents_per_process=1) == 0
    rows = list(csv.DictReader((tmp_path / "scale.csv").read_text().splitlines()))
    assert len(rows) == 1 and rows[0]["engine"] == "inmemory" and int(rows[0]["robots"]) == 4
    assert float(rows[0]["cpu_ms"]) > 0 and float(rows[0]["kb"]) > 0 and float(rows[0]["links"]) >= 1
    assert float(rows[0]["kb:robot_state"]) > 0 and (tmp_path / "scale.png").stat().st_size > 1000
    assert "| inmemory | 4 |" in capsys.readouterr().out


def test_a_spread_fleet_links_by_radio_only_with_radio_discovery():
    """Robots spread over a building start out of one another's range; with link_discovery = "radio"
    every pair within radio range at a step's start is linked in that step, with "start" none ever is."""
    from agents.core import RobotCore
    from agents.router import InMemoryRouter
    from deploy import scenario as scen
    from deploy.inmemory import InMemoryRun
    from deploy.maps import fleet_starts, load_map
    from world.sim import World

    unlinked = {}
    for discovery in ("start", "radio"):
        sc = scen.with_overrides(scen.Scenario(), mission=dict(map="procedural:1:60x60", robots=6, targets=3,
                                                               deployment="spread", duration_s=30.0),
                                 world=dict(radio_range_m=24.0), robot=dict(link_discovery=discovery))
        m = sc.mission
        grid = load_map(m.map, m.resolution_m, m.start_m)
        world = World(grid, fleet_starts(grid, m.robots, m.deployment), sc.world_config(), seed=m.seed)
        cores = {i: RobotCore(i, grid.geometry, sc.robot_config()) for i in world.robots}
        run = InMemoryRun(world, InMemoryRouter(dict(cores)))
        in_range = missing = 0
        for _ in range(30):
            poses = {i: world.poses_m[i].copy() for i in world.robots}
            run.step()
            for i in cores:
                for j in cores:
                    if i != j and np.linalg.norm(poses[i] - poses[j]) <= 24.0:
                        in_range += 1
                        missing += j not in cores[i].cur.links_at_start
        assert in_range > 20, (discovery, in_range)  # the robots do come within range
        unlinked[discovery] = missing
    assert unlinked["radio"] == 0 and unlinked["start"] > 0, unlinked


def test_bad_deployment_discovery_and_horizon_name_their_setting():
    import pytest

    from agents.config import RobotConfig
    from deploy import scenario as scen
    from protocol.errors import ConfigError

    with pytest.raises(ConfigError, match="mission.deployment"):
        scen.with_overrides(scen.Scenario(), mission=dict(deployment="everywhere"))
    with pytest.raises(ConfigError, match="world.start_radio_range_m"):
        scen.with_overrides(scen.Scenario(), world=dict(start_radio_range_m=-1.0))
    with pytest.raises(ConfigError, match="robot.link_discovery"):
        RobotConfig(link_discovery="telepathy")
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(ConfigError, match="robot.cell_horizon_m"):
            RobotConfig(cell_horizon_m=bad)
    assert RobotConfig().fields_shared and not RobotConfig(cell_horizon_m=48.0).fields_shared


def test_a_spread_fleet_linked_widely_at_step_0_shares_the_prior_out_once():
    """Spread robots, most out of radio range of one another: with a step-0 radio range of about twice
    their spacing their first diagram gives each cell to one robot (the prior PHD held once); with the
    link range only, robots that are not linked both take the cells between them."""
    import dataclasses

    from agents.core import RobotCore
    from agents.router import InMemoryRouter
    from deploy.inmemory import InMemoryRun
    from deploy.maps import fleet_starts, load_map
    from protocol.grid import OCCUPIED
    from world.sim import World

    sc = scale._scenario(12, 0, 5)
    m = sc.mission
    grid = load_map(m.map, m.resolution_m, m.start_m)
    assert sc.world_config().start_radio_range_m == scale.SPREAD_START_RADIO_M
    held_sum = {}
    for start_radio_m in (scale.SPREAD_START_RADIO_M, None):
        world = World(grid, fleet_starts(grid, m.robots, m.deployment),
                      dataclasses.replace(sc.world_config(), start_radio_range_m=start_radio_m), seed=m.seed)
        linked0 = {i: len(world.radio_neighbours(i)) for i in world.robots}
        cores = {i: RobotCore(i, grid.geometry, sc.robot_config()) for i in world.robots}
        InMemoryRun(world, InMemoryRouter(dict(cores))).step()
        held = np.array([c.k.filter.held for c in cores.values()])
        not_occupied = ~np.any([c.k.map.states.reshape(-1) == OCCUPIED for c in cores.values()], axis=0)
        # Every cell that can carry mass is held (but for a few known free cells no robot reaches within its
        # horizon: with one, such a cell is nobody's rather than the least Euclidean power's), never a wall.
        assert not any((c.k.filter.held & (c.k.map.states.reshape(-1) == OCCUPIED)).any() for c in cores.values())
        assert held.any(axis=0)[not_occupied].mean() > 0.999
        held_sum[start_radio_m] = held.sum() / not_occupied.sum()
        if start_radio_m:
            assert max(linked0.values()) < m.robots - 1  # not the whole team: the spacing's neighbourhood
            assert all(len(world.radio_neighbours(i)) < linked0[i] for i in world.robots)  # link range after
    assert held_sum[scale.SPREAD_START_RADIO_M] < 1.01 and held_sum[None] > 1.2, held_sum


def test_a_fixed_number_of_processes_spreads_each_size_over_it():
    assert [scale.robots_per_process(n, 10, 20) for n in (20, 50, 100, 200, 1)] == [1, 3, 5, 10, 1]
    assert scale.robots_per_process(200, 10, None) == 10
