"""Distributed equals centralised: the robots' PHDs under the in-memory router vs a centralised filter.

- Fixed robots that know the whole map, with scripted measurements on
  cell borders (their likelihood spans several robots' cells): the union of
  what the robots hold equals the centralised filter (predict over the known
  space, then the iterated corrector over all sensors in id order).
- Moving robots on real links, knowing the whole map, 200 steps: the same.
- Moving robots that learn their own partial maps, 200 steps: each robot
  predicts with its own map's motion kernel, so the reference is the
  centralised filter given those maps, cell by cell.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents import phd as phdlib
from agents.config import RobotConfig
from deploy.inmemory import InMemoryRun
from deploy.maps import fleet_starts, load_map
from helpers import measurement_support, record_deliveries
from protocol.grid import FREE, UNKNOWN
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
    sent = record_deliveries(run.router)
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
                support = measurement_support(model, fov, zz)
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
    kinds = [d.kind for d in sent]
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


def _per_map_reference_step(model, W, before, after, sensors, kernels):
    """One step of the centralised filter given each robot's own map, cell by cell.

    ``W`` is the team's PHD (flat, every held cell, known or not) before the
    step; ``before[i] = (held, weights)`` says which part of it robot ``i``
    holds (a cell held by two robots is split in their proportion);
    ``after[i] = (map, owner, held)`` is robot ``i``'s map and diagram of the
    step and what it holds after its hand-offs. Eq. (1) then predicts each
    robot's part with the motion kernel of its own map (mass on its unknown
    cells stays, mass on its occupied cells is gone), hands every cell to the
    owner in that robot's diagram, drops what the receiver knows is occupied,
    and adds b(x) once on every held cell that a holder knows is free and
    owns. Eq. (2) then applies every sensor in id order to the mass each
    holder has on cells it knows are free (the clutter's area is the sensor's
    own free view).
    """
    n = W.size
    total = sum(np.where(h, w, 0.0) for h, w in before.values())
    share = {i: np.divide(np.where(h, w, 0.0), total, out=np.zeros(n), where=total > 0) for i, (h, w) in before.items()}
    received = {i: np.zeros(n) for i in after}
    for i, (m, owner, _) in after.items():
        part = W * share[i]
        free = m == FREE
        key = np.packbits(free).tobytes()
        if key not in kernels:
            kernels[key] = phdlib.motion_kernel(model, free.reshape(model.geometry.shape))
        kernel = kernels[key]
        pushed = np.zeros(n)
        pushed[kernel.free_cells] = model.survival_prob * (kernel.matrix @ part[kernel.free_cells])
        predicted = pushed + np.where(m == UNKNOWN, part, 0.0)
        to = np.where(owner >= 0, owner, i)
        for j in after:
            received[j] += np.where(to == j, predicted, 0.0)
    # What each receiver knows is free takes part in the update; what it holds on cells it does not
    # know (or knows occupied: dropped) stays as it is.
    visible, hidden = np.zeros(n), np.zeros(n)
    known_free = np.zeros(n, bool)
    born = np.zeros(n, bool)
    for j, (m, owner, held) in after.items():
        visible += np.where(m == FREE, received[j], 0.0)
        hidden += np.where(m == UNKNOWN, received[j], 0.0)
        known_free |= held & (m == FREE)
        born |= held & (m == FREE) & (owner == j)
    visible[born] += model.birth_per_step  # b(x) of Eq. (1), once per cell
    shape = model.geometry.shape
    for _, fov, Z in sorted(sensors, key=lambda s: s[0]):
        mask = known_free.copy()
        mask[fov] = True  # the sensor's whole free view is the clutter's support (unheld cells carry 0)
        visible = phdlib.update_grid(model, mask.reshape(shape), visible.reshape(shape), fov, Z).reshape(-1)
    W = visible + hidden
    return W


def test_robots_with_their_own_partial_maps_equal_the_centralised_filter_given_those_maps():
    """8 robots that start knowing nothing and learn the map from their own and their links' readings,
    moving by Algorithm 1 on real links, 200 steps of the paper map with the world's targets and
    clutter. Each robot predicts the mass it holds with the motion kernel of its own map (Eq. 1), so
    the reference is the centralised filter given those maps, cell by cell (``_per_map_reference_step``).
    After every step the team's PHD, on every cell it holds, equals that reference to 1e-9; against a
    reference that predicts over the one true map the gap is real (the bound by design)."""
    grid = load_map("paper")
    world = World(grid, fleet_starts(grid, 8), WorldConfig(targets=TargetModel(count=10)), seed=4)
    run = InMemoryRun.create(world, RobotConfig())
    cores = run.router.cores
    model = cores[0].model
    n = grid.geometry.size
    kernels = {}
    maps_differ = moved = 0
    true_free = grid.cells == FREE
    true_kernel = phdlib.motion_kernel(model, true_free)
    gap_to_one_map = []
    for k in range(200):
        readings = {i: world.reading(i) for i in cores}
        sensors = [(i, np.sort(r.seen_cells[r.seen_states == 0]).astype(np.int64), r.detections_m)
                   for i, r in readings.items()]
        before = {i: (c.held.copy(), c.weights.copy()) for i, c in cores.items()}
        results = run.router.run_step(readings)
        team = sum(np.where(c.held, c.weights, 0.0) for c in cores.values())
        if k == 0:  # the uniform prior, on the cells each robot owns in its first diagram (Algorithm 1's start)
            before = {i: (c.owner.reshape(-1) == i, np.full(n, model.prior_per_cell)) for i, c in cores.items()}
            W = sum(np.where(h, w, 0.0) for h, w in before.values())
        after = {i: (c.states.reshape(-1).copy(), c.owner.reshape(-1).copy(), c.held.copy()) for i, c in cores.items()}
        one_map = phdlib.centralised_step(model, true_free, np.where(true_free.reshape(-1), W, 0.0)
                                          .reshape(grid.cells.shape), sensors, kernel=true_kernel).reshape(-1)
        W = _per_map_reference_step(model, W, before, after, sensors, kernels)
        np.testing.assert_allclose(team, W, rtol=0, atol=1e-9, err_msg=f"step {k}")
        gap_to_one_map.append(np.abs(np.where(true_free.reshape(-1), W, 0.0) - one_map).sum())
        maps = [m for m, _, _ in after.values()]
        maps_differ += any((m != maps[0]).any() for m in maps[1:])
        moved += sum(int((before[i][0] != c.held).sum()) for i, c in cores.items())
        world.advance({i: r.command.waypoint_m for i, r in results.items()})
    assert maps_differ > 100 and moved > 1000, (maps_differ, moved)
    assert max(gap_to_one_map) > 1e-3  # partial maps matter: the one-map filter is not the reference
