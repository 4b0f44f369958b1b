"""Robots and targets never pass through walls; speeds are respected."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocol.errors import ConfigError
from protocol.grid import GridGeometry
from world.motion import clear_fraction, step_towards
from world.targets import TargetModel, Targets


def _walled(n=20):
    g = GridGeometry(1.0, (0.0, 0.0), (n, n))
    blocked = np.zeros(g.shape, bool)
    blocked[[0, -1], :] = blocked[:, [0, -1]] = True
    blocked[:, 10] = True
    blocked[9:11, 10] = False  # a 2 m door at y in [9, 11)
    return g, blocked


def test_robot_moves_at_most_max_speed_and_reaches_near_goals():
    g, blocked = _walled()
    p = step_towards(blocked, g, np.array([[3.0, 3.0]]), np.array([[8.0, 3.0]]), 2.0)
    np.testing.assert_allclose(p, [[5.0, 3.0]])
    p = step_towards(blocked, g, np.array([[3.0, 3.0]]), np.array([[3.5, 3.2]]), 2.0)
    np.testing.assert_allclose(p, [[3.5, 3.2]])


def test_robot_stops_before_wall_and_passes_door():
    g, blocked = _walled()
    p = step_towards(blocked, g, np.array([[8.5, 4.0]]), np.array([[12.0, 4.0]]), 5.0)
    assert 9.99 < p[0, 0] < 10.0  # stopped just short of the wall at x = 10
    p = step_towards(blocked, g, np.array([[8.5, 10.0]]), np.array([[12.0, 10.0]]), 5.0)
    np.testing.assert_allclose(p, [[12.0, 10.0]])  # through the door


def test_clear_fraction_on_random_segments_never_ends_inside_blocked():
    g, blocked = _walled()
    rng = np.random.default_rng(0)
    a = rng.uniform(1, 19, size=(500, 2))
    a = a[~blocked[a[:, 1].astype(int), a[:, 0].astype(int)]]
    b = rng.uniform(-2, 22, size=a.shape)
    t = clear_fraction(blocked, g, a, b)
    ends = a + (b - a) * t[:, None]
    # Sample each travelled piece densely: no sample may lie in a blocked cell.
    for s in np.linspace(0, 1, 200):
        pts = a + (ends - a) * s
        ix, iy = np.floor(pts).astype(int).T
        assert not blocked[iy, ix].any()


def test_targets_stay_in_free_space_and_below_max_speed():
    g, blocked = _walled()
    rng = np.random.default_rng(3)
    free = np.flatnonzero(~blocked.ravel())
    model = TargetModel(count=30, max_speed_mps=1.5, turn_rate_per_s=0.3)
    t = Targets.spawn(rng, model, g, blocked, free)
    crossed = 0
    for _ in range(300):
        before = t.positions_m.copy()
        t.step(rng, 1.0)
        step = np.linalg.norm(t.positions_m - before, axis=1)
        assert np.all(step < 1.5 + 1e-9)
        ix, iy = np.floor(t.positions_m).astype(int).T
        assert not blocked[iy, ix].any()
        crossed += np.sum((before[:, 0] < 10) != (t.positions_m[:, 0] < 10))
    assert crossed > 0  # targets do find the door


def test_static_targets_birth_and_death():
    g, blocked = _walled()
    free = np.flatnonzero(~blocked.ravel())
    rng = np.random.default_rng(4)
    t = Targets.spawn(rng, TargetModel(count=5, static=True), g, blocked, free)
    p0 = t.positions_m.copy()
    for _ in range(10):
        t.step(rng, 1.0)
    np.testing.assert_array_equal(t.positions_m, p0)
    t = Targets.spawn(rng, TargetModel(count=10, birth_rate_per_s=0.5, death_prob_per_s=0.05), g, blocked, free)
    counts = []
    for _ in range(400):
        t.step(rng, 1.0)
        counts.append(len(t.ids))
        assert len(set(t.ids.tolist())) == len(t.ids)
    # Equilibrium count is birth / death = 10.
    assert 6 < np.mean(counts[100:]) < 14
    assert t.next_id > 100


@pytest.mark.parametrize("kw", [dict(count=-1), dict(max_speed_mps=-1.0), dict(death_prob_per_s=2.0)])
def test_target_model_rejects_impossible_values(kw):
    with pytest.raises(ConfigError):
        TargetModel(**kw)


def test_moves_one_robot_at_a_time_equal_the_batch():
    g, blocked = _walled()
    rng = np.random.default_rng(5)
    poses = rng.uniform(1.2, 18.8, (40, 2))
    goals = poses + rng.normal(0, 4, (40, 2))
    batch = step_towards(blocked, g, poses, goals, 2.0)
    one = np.array([step_towards(blocked, g, p[None], q[None], 2.0)[0] for p, q in zip(poses, goals)])
    np.testing.assert_array_equal(batch, one)


def test_world_prepare_only_saves_time():
    """Moves and views worked out early (some for a waypoint that then changes) give the same run."""
    from deploy.maps import fleet_starts, load_map
    from world.sim import World, WorldConfig

    grid = load_map("procedural:2")
    early, late = (World(grid, fleet_starts(grid, 5), WorldConfig(targets=TargetModel(count=4)), seed=3)
                   for _ in range(2))
    rng = np.random.default_rng(0)
    for step in range(25):
        wps = {i: early.poses_m[i] + rng.normal(0, 3, 2) for i in early.robots}
        for i in early.robots:
            if rng.random() < 0.3:
                early.prepare(i, wps[i] + 1.0)  # a waypoint that is not the one finally sent
            if rng.random() < 0.7:
                early.prepare(i, wps[i])
        early.prepare(99, np.zeros(2))  # no such robot: ignored
        early.advance(wps)
        late.advance(wps)
        for i in late.robots:
            a, b = early.reading(i), late.reading(i)
            np.testing.assert_array_equal(a.pose_m, b.pose_m)
            np.testing.assert_array_equal(a.seen_cells, b.seen_cells)
            np.testing.assert_array_equal(a.detections_m, b.detections_m)


def test_a_robot_retired_after_its_command_leaves_the_world_a_death_in_the_next_step_leaves():
    """Robot 2 dies after its command of step 6 (``retire(after_step=True)``), or in step 7 before its command
    (``retire`` then ``redo_step``): from step 7 on, the two worlds are the same, truth and readings."""
    from deploy.maps import fleet_starts, load_map
    from helpers import messages_equal
    from world.sim import World, WorldConfig

    def first_try(msg):
        return dataclasses.replace(msg, attempt=0)

    grid = load_map("procedural:2")
    after, before, still = (World(grid, fleet_starts(grid, 4), WorldConfig(targets=TargetModel(count=6)), seed=3)
                            for _ in range(3))
    rng = np.random.default_rng(1)
    for step in range(12):
        if step == 7:  # step 7's first try began with robot 2
            assert 2 in before.robots
            before.retire(2)
            before.redo_step()
        if step >= 7:
            assert after.robots == before.robots == [0, 1, 3] and after.retired == before.retired == [2]
            assert messages_equal(after.truth(), first_try(before.truth()))  # (its step 7: the second try)
            assert not messages_equal(after.truth(), still.truth())  # (robot 2 is in that one's truth)
            for i in after.robots:
                assert messages_equal(after.reading(i), first_try(before.reading(i))), (step, i)
        else:
            assert messages_equal(after.truth(), still.truth())
        wps = {i: still.poses_m[i] + rng.normal(0, 3, 2) for i in still.robots}
        if step == 6:
            after.retire(2, after_step=True)
            assert 2 in after.robots  # the step stands with it
        after.advance(wps)
        before.advance(wps)
        still.advance(wps)


def test_a_robot_retired_after_its_command_of_a_step_tried_again_is_retired_at_once():
    """Its command was of the try given up: it neither moves nor senses in the step's next try."""
    from deploy.maps import fleet_starts, load_map
    from world.sim import World, WorldConfig

    grid = load_map("procedural:2")
    w = World(grid, fleet_starts(grid, 3), WorldConfig(targets=TargetModel(count=2)), seed=0)
    w.retire(1, after_step=True)
    w.retire(0)  # robot 0 died before its command: the step again, without 0 and without 1
    w.redo_step()
    assert w.robots == [2] and w.retired == [0, 1]
    w.advance({2: w.poses_m[2]})
    assert w.robots == [2] and w.retired == [0, 1]
