"""Distributed equals centralised: the robots' PHDs under the in-memory router vs one grid PHD.

Every robot knows the whole map and stays put, so the partition is fixed
(Voronoi) or changes only through the NUSC radii (power); the measurements
are scripted, many of them on or near cell borders so that their
likelihood spans the cells of several robots. After each step the union of
what the robots hold must equal the centralised filter (predict over the
known space, then the iterated corrector over all sensors in id order).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents import phd as phdlib
from agents.config import RobotConfig
from deploy.inmemory import InMemoryRun
from deploy.maps import fleet_starts, load_map
from protocol.grid import FREE
from world.sensing import SensorModel
from world.sim import World, WorldConfig
from world.targets import TargetModel


def _border_measurements(run, reading, rng, k):
    """Up to k points in the robot's view on a border between two robots' cells."""
    g = run.world.geometry
    owner = run.router.cores[0].owner.reshape(-1)
    seen_free = reading.seen_cells[reading.seen_states == 0].astype(np.int64)
    ix, iy = g.unflat(seen_free).T
    border = []
    for c, x, y in zip(seen_free, ix, iy):
        for dx, dy in ((1, 0), (0, 1)):
            if x + dx < g.nx and y + dy < g.ny:
                nb = (y + dy) * g.nx + x + dx
                if nb in set(seen_free.tolist()) and owner[nb] != owner[c] and owner[nb] >= 0 and owner[c] >= 0:
                    border.append(g.cell_to_world(np.array([x, y])) + 0.5 * g.resolution_m * np.array([dx, dy]))
    if not border:
        return np.zeros((0, 2))
    pts = np.array(border)[rng.integers(0, len(border), k)]
    return pts + rng.normal(0, 0.05, pts.shape)


@pytest.mark.parametrize("partition", ["voronoi", "power"])
def test_union_of_robot_phds_equals_the_centralised_filter(partition):
    grid = load_map("procedural:5")
    starts = fleet_starts(grid, 4)
    # Spread the robots out over the free space so that they have real cells.
    free = np.argwhere(grid.reachable_free())
    rng = np.random.default_rng(0)
    starts = grid.geometry.cell_to_world(free[rng.choice(len(free), 4, replace=False)][:, ::-1])
    # Radio range over the whole map: every robot is linked at start, so the initial cells partition it.
    world = World(grid, starts, WorldConfig(sensor=SensorModel(range_m=7.0), targets=TargetModel(count=0),
                                            radio_range_m=200.0), seed=3)
    cfg = RobotConfig(partition=partition, birth_per_m2=1e-3, clutter_rate=0.3)
    run = InMemoryRun.create(world, cfg)
    for c in run.router.cores.values():
        c.states[:] = grid.cells
    model = run.router.cores[0].model
    free_mask = grid.cells == FREE
    central = np.where(free_mask, model.prior_per_cell, 0.0)
    spans = 0
    for k in range(8):
        readings = {}
        for i in run.router.cores:
            r = world.reading(i)
            z = _border_measurements(run, r, rng, 3) if k else np.zeros((0, 2))
            readings[i] = dataclasses.replace(r, detections_m=z)
        sensors = [(i, np.sort(r.seen_cells[r.seen_states == 0]).astype(np.int64), r.detections_m)
                   for i, r in readings.items()]
        for i, fov, z in sensors:
            for zz in z:
                support = phdlib.measurement_support(model, fov, zz)
                owners = {int(run.router.cores[0].owner.reshape(-1)[c]) for c in support}
                spans += len(owners) > 1
        results = run.router.run_step(readings)
        central = phdlib.centralised_step(model, free_mask, central, sensors)
        union = sum(c.phd_grid() for c in run.router.cores.values())
        np.testing.assert_allclose(union, central, rtol=0, atol=1e-9)
        world.advance({})  # robots stay put: only the NUSC radii can move the borders
        assert results
    assert spans >= 5, "too few measurements spanned several robots' cells"
    # Each link with a share sent a partial normaliser; the total went back only to those holding
    # cells of the sensor's field of view, and still the union equals the centralised filter.
    kinds = [d.kind for d in run.router.deliveries]
    assert 0 < kinds.count("total_normaliser") < kinds.count("partial_normaliser")


def test_moving_robots_on_real_links_equal_the_centralised_filter_over_200_steps():
    """8 robots that move (by their own Algorithm 1), linked by the real radio range and their cells,
    sensing the world's targets with its clutter, over 200 steps in which cells change hands: after
    every step the union of their PHDs equals the centralised filter given the same measurements.
    Every robot knows the map from the start (so the centralised filter has the one map)."""
    grid = load_map("paper")
    world = World(grid, fleet_starts(grid, 8), WorldConfig(targets=TargetModel(count=10)), seed=4)
    run = InMemoryRun.create(world, RobotConfig())
    cores = run.router.cores
    for c in cores.values():
        c.states[:] = grid.cells
    model = cores[0].model
    free_mask = grid.cells == FREE
    kernel = phdlib.motion_kernel(model, free_mask)
    central = phdlib.prior_grid(model, free_mask)
    moved = detections = 0
    partial_links = False
    for k in range(200):
        readings = {i: world.reading(i) for i in cores}
        sensors = [(i, np.sort(r.seen_cells[r.seen_states == 0]).astype(np.int64), r.detections_m)
                   for i, r in readings.items()]
        detections += sum(len(z) for _, _, z in sensors)
        before = {i: c.held.copy() for i, c in cores.items()}
        results = run.router.run_step(readings)
        central = phdlib.centralised_step(model, free_mask, central, sensors, kernel=kernel)
        union = sum(c.phd_grid() for c in cores.values())
        np.testing.assert_allclose(union, central, rtol=0, atol=1e-9, err_msg=f"step {k}")
        moved += sum(int((before[i] != c.held).sum()) for i, c in cores.items()) if k else 0
        partial_links |= any(len(r.links) < len(cores) - 1 for r in results.values())
        world.advance({i: r.command.waypoint_m for i, r in results.items()})
    assert moved > 1000 and partial_links and detections > 500, (moved, partial_links, detections)
