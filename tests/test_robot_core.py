"""The robot core under the in-memory router: neighbour-only traffic, robustness, the mission."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import RobotConfig
from agents.core import RobotCore
from agents.holdings import GridPhd
from agents.planner import STRATEGY_COVER, STRATEGY_EXPLORE, STRATEGY_TRACK
from deploy.inmemory import InMemoryRun
from deploy.maps import fleet_starts, load_map
from helpers import record_deliveries
from protocol import codec
from protocol.errors import ConfigError
from protocol.grid import UNKNOWN
from protocol.messages import RobotState
from world.sim import World, WorldConfig
from world.targets import TargetModel


def _run(map_name="procedural:2", robots=4, targets=6, seed=1, config=None, share_graphs=True):
    grid = load_map(map_name)
    world = World(grid, fleet_starts(grid, robots), WorldConfig(targets=TargetModel(count=targets)), seed=seed)
    return InMemoryRun.create(world, config, share_graphs)


def _total_mass(run):
    return sum(float(c.weights[c.held].sum()) for c in run.router.cores.values())


def test_neighbour_only_traffic_and_information_flow():
    """Every message goes to a link; links are symmetric and justified; knowledge flows only along links."""
    run = _run(map_name="paper", robots=8)
    n = len(run.router.cores)
    links_hist, reach = [], {i: {i} for i in run.router.cores}
    seen_by = {i: set() for i in run.router.cores}
    checkpoints = []
    last_justified: dict = {}  # (i, j) -> the last step that justified their link
    sent = record_deliveries(run.router)
    for k in range(60):
        readings = {i: run.world.reading(i) for i in run.router.cores}
        for i, r in readings.items():
            seen_by[i] |= set(r.seen_cells.tolist())
        start = len(sent)
        results = run.router.run_step(readings)
        links = {i: set(res.links) for i, res in results.items()}
        nbrs = {i: set(res.neighbours) for i, res in results.items()}
        # A checkpoint (the mass a robot begins the next step with) goes to its links of the next step.
        assert all(d.step == k for d in checkpoints)
        if k:
            assert {(d.sender, d.to) for d in checkpoints} == {(i, j) for i in links for j in links[i]}
        checkpoints = [d for d in sent[start:] if d.kind == "checkpoint"]
        for d in sent[start:]:
            if d.kind != "checkpoint":
                assert d.step == k and d.to in links[d.sender], f"step {k}: {d.sender}->{d.to} {d.kind} not a link"
        for i in links:
            for j in links[i]:
                assert i in links[j], f"step {k}: link {i}-{j} is not symmetric"
                if k == 0:
                    assert j in set(readings[i].radio_neighbours.tolist())
                else:
                    # Kept: linked last step and justified within the hold (cells touching, within link
                    # range, or introduced by a common link); or introduced now.
                    prev_l, _ = links_hist[-1]
                    hold = run.router.cores[i].config.link_hold_steps
                    kept = j in prev_l[i] and last_justified.get((min(i, j), max(i, j)), -999) >= k - 1 - hold
                    introduced = any(i in prev_l[m] and j in prev_l[m] for m in prev_l)
                    assert kept or introduced, f"step {k}: link {i}-{j} has no justification"
            assert nbrs[i] <= links[i]
        range_m = run.router.cores[0].config.link_range_m
        for i in links:
            for j in links[i]:
                common = any(i in links[m] and j in links[m] for m in links)
                near = np.linalg.norm(readings[i].pose_m - readings[j].pose_m) <= range_m
                if j in nbrs[i] or i in nbrs[j] or near or common:
                    last_justified[(min(i, j), max(i, j))] = k
        # Information flow: what a robot knows can only come from robots it is causally linked to.
        reach = {i: reach[i] | set().union(*(reach[j] for j in links[i])) for i in links} if k else \
            {i: {i} | links[i] for i in links}
        for i, core in run.router.cores.items():
            known = set(np.flatnonzero(core.states.reshape(-1) != UNKNOWN).tolist())
            possible = set().union(*(seen_by[r] for r in reach[i]))
            assert known <= possible, f"robot {i} knows cells it could not have learned"
            assert set(core.peers) <= links[i] | set(core.links)
        links_hist.append((links, nbrs))
        run.world.advance({i: res.command.waypoint_m for i, res in results.items()})
    assert any(len(links[i]) < n - 1 for i in links), "links never pruned: the test proves nothing"


def test_bad_messages_are_rejected_and_the_robot_keeps_working():
    run = _run(robots=3)
    run.step()
    core = run.router.cores[0]
    step = core.result.step + 1
    readings = {i: run.world.reading(i) for i in run.router.cores}
    assert readings[0].step == step
    good = RobotState(step=step, sender=1, pose_m=np.zeros(2), nusc_U=0.0, beta_m=1.0, strategy=1,
                      sensor_range_m=12.0, neighbour_ids=np.zeros(0, np.int32),
                      neighbour_poses_m=np.zeros((0, 2)), neighbour_U=np.zeros(0),
                      map_cells=np.zeros(0, np.int32), map_states=np.zeros(0, np.int8),
                      fov_cells=np.zeros(0, np.int32), measurements_m=np.zeros((0, 2)),
                      map_digest=0, field_node=-1, field_tree=np.zeros(0, np.uint8),
                      field_m=np.zeros(0))
    # Start the step for robot 0 only, then feed it faults before the real traffic flows.
    outs = {i: run.router.cores[i].start_step(readings[i]) for i in sorted(run.router.cores)}
    before = len(core.rejected)
    run.router.inject(0, b"\x00\x01 not msgpack")  # malformed
    run.router.inject(0, codec.encode(RobotState(**{**good.__dict__, "sender": 77})))  # from a non-neighbour
    run.router.inject(0, codec.encode(RobotState(**{**good.__dict__, "step": step - 1})))  # stale step
    run.router.inject(0, codec.encode(RobotState(**{**good.__dict__, "map_cells": np.array([10**8], np.int32),
                                                    "map_states": np.zeros(1, np.int8)})))  # a cell off the grid
    assert len(core.rejected) - before == 4
    # Deliver the real traffic; a duplicate of one real message is rejected too.
    from collections import deque

    queue = deque((i, to, m) for i in sorted(outs) for to, m in outs[i])
    dup_done = False
    while queue:
        frm, to, msg = queue.popleft()
        data = codec.encode(msg)
        if to not in run.router.cores:
            continue
        nxt = run.router.inject(to, data)
        if not dup_done and to == 0 and isinstance(msg, RobotState):
            run.router.inject(0, data)
            dup_done = True
        queue.extend((to, t2, m2) for t2, m2 in nxt)
    assert dup_done and any("duplicate" in r for r in core.rejected)
    assert all(c.result is not None and c.result.step == step for c in run.router.cores.values())


def test_killed_robot_does_not_stop_the_others():
    run = _run(robots=4)
    for _ in range(5):
        run.step()
    run.router.kill(3)
    run.world.retire(3)
    for _ in range(5):
        m = run.step()
    assert sorted(run.router.cores) == [0, 1, 2] and m.explored > 0


def test_same_seed_same_run():
    a, b = _run(seed=4), _run(seed=4)
    for _ in range(15):
        ma, mb = a.step(), b.step()
        assert ma == mb
    for i in a.router.cores:
        np.testing.assert_array_equal(a.router.cores[i].weights, b.router.cores[i].weights)


@pytest.mark.parametrize("partition", ["power", "voronoi"])
def test_mass_is_conserved_across_hand_offs(partition):
    """p_s = 1, no birth, p_d = 0, map known: prediction and hand-offs only move mass; none is lost or doubled."""
    cfg = RobotConfig(birth_per_m2=0.0, p_d=0.0, partition=partition)
    run = _run(robots=5, config=cfg)
    for c in run.router.cores.values():
        c.states[:] = run.world.grid.cells  # every robot knows the map: no cell is found occupied later
    run.step()
    total0 = _total_mass(run)
    n_free = int(run.world.grid.free.sum())
    assert total0 == pytest.approx(n_free * run.router.cores[0].model.prior_per_cell, rel=1e-12)
    moved = 0
    streak = np.zeros(run.world.geometry.size, int)  # consecutive steps a cell was held by two robots
    for _ in range(25):
        before = {i: c.held.copy() for i, c in run.router.cores.items()}
        run.step()
        moved += sum(int((before[i] != c.held).sum()) for i, c in run.router.cores.items())
        assert _total_mass(run) == pytest.approx(total0, rel=1e-12, abs=1e-12)
        held = sum(c.held.astype(int) for c in run.router.cores.values())
        # A robot whose diagram lacks a generator can route a cell to the wrong neighbour, which
        # forwards it next step: the mass is split for a step, never doubled, and it does not last.
        streak = np.where(held > 1, streak + 1, 0)
        assert streak.max() <= 2, "a cell stays split between two robots"
        assert (held > 1).sum() <= 0.05 * held.size
    assert moved > 0, "no cell changed hands: the test proves nothing"


def test_config_rejects_impossible_values():
    for kw in (dict(p_d=2.0), dict(d_f_m=0.0), dict(partition="hex"), dict(strategy="random")):
        with pytest.raises(ConfigError):
            RobotConfig(**kw)


def test_paper_mission_explores_and_switches_strategies():
    """20 robots, 20 targets on the paper map: within 100 steps 70 % of the building is explored and all
    strategies occur (how long the rest takes is measured by the study, docs/study/results.md)."""
    run = _run(map_name="paper", robots=20, targets=20, seed=0)
    seen = set()
    every = {STRATEGY_EXPLORE, STRATEGY_COVER, STRATEGY_TRACK}
    for _ in range(100):
        m = run.step()
        seen |= set(m.strategies)
        if m.explored >= 0.7 and every <= seen:
            break
    assert m.explored >= 0.7, m.explored
    assert every <= seen


def _known_map_run(config, unknown_to=None, share_graphs=False):
    """Every robot knows the map before it starts (robot ``unknown_to`` all but its farthest free cell).

    By default each core has its own graph cache, as a robot alone in its process: fields travel."""
    run = _run(robots=5, config=config, share_graphs=share_graphs)
    for c in run.router.cores.values():
        c.states[:] = run.world.grid.cells
    if unknown_to is not None:
        g, start = run.world.geometry, run.world.reading(unknown_to).pose_m
        free = np.flatnonzero(run.world.grid.cells.reshape(-1) == 0)
        far = free[np.argmax(np.linalg.norm(g.cell_to_world(g.unflat(free)) - start, axis=1))]
        run.router.cores[unknown_to].states.reshape(-1)[far] = UNKNOWN
    return run


def _states_sent(run):
    """The latest RobotState each robot sent each link: (sender, addressee) -> message."""
    sent = {}

    def watch(frm, to, msg):
        if isinstance(msg, RobotState):
            sent[(frm, to)] = msg

    run.router.watch = watch
    return sent


@pytest.mark.parametrize("field_format", ["tree", "full"])
def test_shared_distance_fields_change_nothing_and_replace_the_links_dijkstras(field_format):
    """With share_fields a robot uses its links' own fields (sent as trees or in full); the run is
    bit-identical to computing them."""
    shared = _known_map_run(RobotConfig(field_format=field_format))
    alone = _known_map_run(RobotConfig(share_fields=False))
    sent = _states_sent(shared)
    link_steps = used = 0
    for _ in range(30):
        rs, ra = shared.router.run_step({i: shared.world.reading(i) for i in shared.router.cores}), \
            alone.router.run_step({i: alone.world.reading(i) for i in alone.router.cores})
        link_steps += sum(len(r.links) for r in rs.values())
        used += sum(len(r.fields_used) for r in rs.values())
        assert all(r.fields_used == () for r in ra.values())
        for i in rs:
            np.testing.assert_array_equal(rs[i].command.waypoint_m, ra[i].command.waypoint_m)
            np.testing.assert_array_equal(rs[i].estimates.positions_m, ra[i].estimates.positions_m)
            assert rs[i].links == ra[i].links and rs[i].neighbours == ra[i].neighbours
            np.testing.assert_array_equal(shared.router.cores[i].weights, alone.router.cores[i].weights)
            np.testing.assert_array_equal(shared.router.cores[i].owner, alone.router.cores[i].owner)
        shared.world.advance({i: r.command.waypoint_m for i, r in rs.items()})
        alone.world.advance({i: r.command.waypoint_m for i, r in ra.items()})
    adopted = sum(c.fields_adopted for c in shared.router.cores.values())
    assert sum(c.fields_adopted for c in alone.router.cores.values()) == 0
    # Step 0 has no graph yet to take a field from; from step 1 on every link's field is used.
    assert used >= 0.9 * link_steps * 29 / 30 and adopted > used - adopted, (adopted, used, link_steps)
    st = next(m for m in sent.values() if m.field_node >= 0)
    if field_format == "tree":  # a few hundred bytes instead of 8 per node
        assert st.field_m.size == 0 and 0 < st.field_tree.size < 2000
    else:
        assert st.field_tree.size == 0 and st.field_m[st.field_node] == 0.0


def test_robots_of_one_process_share_the_fields_of_their_graph():
    """Cores sharing a GraphCache and knowing the same map compute each field once: none is rebuilt from
    a tree, every link's field is used, and the run equals that of cores alone."""
    shared = _known_map_run(RobotConfig(), share_graphs=True)
    alone = _known_map_run(RobotConfig())
    for _ in range(8):
        ms, ma = shared.step(), alone.step()
        assert (ms.ospa_m, ms.est_count) == (ma.ospa_m, ma.est_count)
        for i, c in shared.router.cores.items():
            np.testing.assert_array_equal(c.weights, alone.router.cores[i].weights)
            assert c.result.fields_used == alone.router.cores[i].result.fields_used
    assert len({id(c.k.graph) for c in shared.router.cores.values()}) == 1
    assert sum(c.fields_adopted for c in shared.router.cores.values()) == 0
    assert sum(c.fields_adopted for c in alone.router.cores.values()) > 0


def test_in_sorted_is_isin():
    from agents.holdings import in_sorted as _in_sorted
    rng = np.random.default_rng(4)
    for _ in range(100):
        cells = np.unique(rng.integers(0, 40, rng.integers(0, 15)))
        values = rng.integers(-2, 45, rng.integers(0, 20)).astype(rng.choice([np.int32, np.int64]))
        np.testing.assert_array_equal(_in_sorted(values, cells), np.isin(values, cells))


def test_near_is_the_whole_grid_dilation_and_chebyshev_distance():
    from scipy import ndimage

    from agents.holdings import near_cells as _near
    rng = np.random.default_rng(5)
    for _ in range(200):
        ny, nx = rng.integers(1, 30, 2)
        reach = int(rng.integers(0, 5))
        cells = np.unique(rng.integers(0, ny * nx, rng.integers(0, 6)))
        mask = np.zeros(ny * nx, bool)
        mask[cells] = True
        whole = ndimage.binary_dilation(mask.reshape(ny, nx), iterations=reach, structure=np.ones((3, 3), bool)) \
            if reach and cells.size else mask.reshape(ny, nx)
        probe = rng.integers(0, ny * nx, 40)
        np.testing.assert_array_equal(_near(cells, (ny, nx), reach)(probe), whole.reshape(-1)[probe])
        py, px = np.divmod(probe, nx)
        cy, cx = np.divmod(cells, nx)
        cheb = [bool(cells.size) and int(np.min(np.maximum(abs(cy - y), abs(cx - x)))) <= reach
                for y, x in zip(py, px)]
        np.testing.assert_array_equal(_near(cells, (ny, nx), reach)(probe), cheb)


def test_euclidean_power_owner_is_the_first_argmin_of_all_powers(monkeypatch):
    from agents import partition
    from agents.partition import euclidean_power_owner as _euclidean_power_owner
    rng = np.random.default_rng(6)
    for trial in range(300):
        k, m = int(rng.integers(1, 30)), int(rng.integers(1, 400))
        centres = rng.uniform(0, 100, (m, 2)).round(int(rng.integers(0, 3)))
        poses = rng.uniform(0, 100, (k, 2)).round(int(rng.integers(0, 3)))
        if trial % 3 == 0:
            poses[rng.integers(0, k)] = poses[0]  # equal powers: the first generator wins
        radii = rng.uniform(0, 10, k).round(int(rng.integers(0, 2)))
        power = np.sum((centres[None] - poses[:, None]) ** 2, axis=-1) - (radii**2)[:, None]
        np.testing.assert_array_equal(_euclidean_power_owner(centres, poses, radii), np.argmin(power, axis=0))
        monkeypatch.setattr(partition, "_EUCLIDEAN_BLOCK", 0)  # one generator at a time
        np.testing.assert_array_equal(_euclidean_power_owner(centres, poses, radii), np.argmin(power, axis=0))
        monkeypatch.undo()


def test_a_field_from_another_map_is_not_used():
    """A link that knows different free space sends a field with another digest: it is computed, not taken."""
    run = _known_map_run(RobotConfig(), unknown_to=1)
    sent = _states_sent(run)
    run.step()
    assert sent and all(st.field_node == -1 for st in sent.values())  # step 0: no diagram yet, no field
    run.step()
    core, other = run.router.cores[0], run.router.cores[1]
    assert 1 in core.result.links and len(core.result.links) >= 2
    theirs, mine = sent[(1, 0)], sent[(0, 1)]
    assert theirs.field_node >= 0 and mine.field_node >= 0 and theirs.map_digest != mine.map_digest
    assert 1 not in core.result.fields_used and 0 not in other.result.fields_used
    assert set(core.result.fields_used) == set(core.result.links) - {1}


def test_a_robot_with_share_fields_off_takes_no_field_and_sends_none():
    """share_fields is per robot: off, a robot computes every field itself even when its links send theirs."""
    run = _run(robots=5, share_graphs=False)
    off = RobotConfig(share_fields=False)
    run.router.cores[0] = RobotCore(0, run.world.geometry, off)
    for c in run.router.cores.values():
        c.states[:] = run.world.grid.cells
    sent = _states_sent(run)
    for _ in range(6):
        run.step()
    core = run.router.cores[0]
    assert core.fields_adopted == 0 and core.result.fields_used == ()
    assert all(sent[(j, 0)].field_node >= 0 for j in core.result.links)  # the others did send
    other = run.router.cores[core.result.links[0]]
    assert sent[(0, other.id)].field_node == -1 and other.fields_adopted > 0


def test_adjacent_pairs_and_sorted_unique_match_plain_python():
    from agents.holdings import sorted_unique as _sorted_unique
    from agents.partition import adjacent_pairs as _adjacent_pairs
    rng = np.random.default_rng(3)
    for _ in range(50):
        ny, nx = rng.integers(1, 9, 2)
        owner = rng.choice(np.array([-1, 0, 2, 7, 2**31 - 1]), size=(ny, nx))
        want = set()
        for y in range(ny):
            for x in range(nx):
                for dy, dx in ((0, 1), (1, 0)):
                    if y + dy < ny and x + dx < nx:
                        a, b = int(owner[y, x]), int(owner[y + dy, x + dx])
                        if a != b and a >= 0 and b >= 0:
                            want |= {(a, b), (b, a)}
        assert _adjacent_pairs(owner) == want
        cells = rng.integers(0, 20, rng.integers(0, 12))
        np.testing.assert_array_equal(_sorted_unique(cells), np.unique(cells))
        np.testing.assert_array_equal(_sorted_unique(np.unique(cells)), np.unique(cells))


def test_birth_is_added_once_per_cell_while_diagrams_disagree():
    """While the explored maps (and so the diagrams) of linked robots differ, two robots can hold parts of
    one cell; its birth b(x) must still be added once, by the robot that owns and keeps it."""
    from protocol.grid import FREE

    grid = load_map("paper")
    # (a birth density of 1e-6 gives this mission moments where diagrams disagree; at the default 1e-5
    # its 60 steps happen to have none)
    run = InMemoryRun.create(World(grid, fleet_starts(grid, 12), seed=0), RobotConfig(birth_per_m2=1e-6))
    born = {}
    rule = GridPhd.birth_cells

    def spy(holdings, *args):
        born[id(holdings)] = b = rule(holdings, *args)
        return b

    GridPhd.birth_cells = spy
    twice = split = 0
    try:
        for _ in range(60):
            born.clear()
            run.step()
            n = sum(b.astype(int) for b in born.values())
            held = sum((c.held & (c.states.reshape(-1) == FREE)).astype(int) for c in run.router.cores.values())
            twice += int((n > 1).sum())
            split += int((held > 1).sum())
    finally:
        GridPhd.birth_cells = rule
    # Cells held by two robots happen (split > 0: the test can fail; birth on every held cell would give
    # twice == split). Birth twice is left only between two robots whose cells touch unlinked, which the
    # link hold makes rare: measured 0 of 33 here.
    assert split > 20 and twice <= 0.1 * split, (twice, split)


def test_everything_a_step_changes_lives_in_the_knowledge_that_a_step_tried_again_restores():
    # A try of a step starts from the robot's Knowledge as it began the step (agents.step.StepStart). The
    # rest of a core is fixed for the run, is the step itself, or is the run's record: a new attribute
    # that a step changes belongs in Knowledge, or a step tried again would keep what the abandoned try did.
    run = _run()
    for _ in range(3):
        run.step()
    fixed = {"id", "team_size", "geometry", "config", "planner", "partition", "graphs"}
    step = {"cur", "early", "_at_step_start"}
    record = {"rejected", "rejections"}
    for core in run.router.cores.values():
        assert set(vars(core)) == fixed | step | record | {"k"}
        start = core._at_step_start
        assert start.step == core.cur.step and start.knowledge is not core.k
        assert start.knowledge.map.states is not core.k.map.states and start.knowledge.filter.held is not core.held


def test_a_start_step_that_raises_leaves_the_robot_as_it_was_before_the_call(monkeypatch):
    import copy
    import dataclasses

    run = _run(robots=3)
    for _ in range(3):
        run.step()
    core = run.router.cores[0]
    reading = run.world.reading(0)  # the next step's

    def boom():
        raise RuntimeError("a part of the step failed")

    def same(a, b) -> bool:
        return (np.array_equal(a.map.states, b.map.states) and np.array_equal(a.filter.weights, b.filter.weights)
                and np.array_equal(a.filter.held, b.filter.held) and a.links.links == b.links.links
                and a.map.sent_seq == b.map.sent_seq and np.array_equal(a.pose_m, b.pose_m))

    # A new step: what the call changed in place is undone.
    before, cur = copy.deepcopy(core.k), core.cur
    monkeypatch.setattr(core, "_send_states", boom)
    with pytest.raises(RuntimeError):
        core.start_step(reading)
    assert core.cur is cur and same(core.k, before)
    # A try again of a step begun: the robot is back in the (unfinished) try it was in.
    monkeypatch.undo()
    core.start_step(reading)
    mid, cur = core.k, core.cur
    monkeypatch.setattr(core, "_send_states", boom)
    with pytest.raises(RuntimeError):
        core.start_step(dataclasses.replace(reading, attempt=1))
    assert core.k is mid and core.cur is cur and cur.attempt == 0
