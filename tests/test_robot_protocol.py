"""The robot core message by message (h11 style): feed it events, check what comes out and what it waits for.

Two robots in one 10 m x 6 m room, both seeing all of it; robot 0 detects
one target, robot 1 detects nothing. Each test drives the two cores by
hand through one step of :data:`agents.core.STEP_PROTOCOL`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents import phd
from agents.config import RobotConfig
from agents.core import REJECTIONS_KEPT, Phase, RobotCore
from protocol.grid import FREE, GridGeometry
from protocol.messages import (
    Checkpoint,
    LinkUpdate,
    PartialNormaliser,
    RobotState,
    SensorReading,
    TotalNormaliser,
    Unlink,
)

GEOMETRY = GridGeometry(1.0, (0.0, 0.0), (6, 10))
POSES_M = {0: (2.5, 3.5), 1: (7.5, 3.5)}
TARGET_M = (3.2, 2.9)


def _reading(robot: int, step: int = 0, detections=None, attempt: int = 0, retired=()) -> SensorReading:
    cells = np.arange(GEOMETRY.size, dtype=np.int32)
    Z = np.asarray(detections if detections is not None else np.zeros((0, 2)), dtype=float).reshape(-1, 2)
    radio = [1 - robot] if 1 - robot not in retired else []
    return SensorReading(step=step, robot=robot, pose_m=np.array(POSES_M[robot]), seen_cells=cells,
                         seen_states=np.full(cells.size, FREE, dtype=np.int8), detections_m=Z,
                         radio_neighbours=np.array(radio, dtype=np.int32), sensor_range_m=12.0,
                         retired=np.array(retired, dtype=np.int32), attempt=attempt)


def _kinds(out):
    return [(to, type(msg)) for to, msg in out]


def _pair():
    cfg = RobotConfig(clutter_rate=0.05, nusc_radius_scale_m=2.0)  # (a small room: radii of a few metres)
    return RobotCore(0, GEOMETRY, cfg), RobotCore(1, GEOMETRY, cfg)


def _msg(out, kind):
    (msg,) = [m for _, m in out if isinstance(m, kind)]
    return msg


def test_one_step_message_by_message():
    r0, r1 = _pair()
    # STATES: each sends its state to its link and waits for the link's.
    out0 = r0.start_step(_reading(0, detections=[TARGET_M]))
    out1 = r1.start_step(_reading(1))
    assert _kinds(out0) == [(1, RobotState)] and _kinds(out1) == [(0, RobotState)]
    assert r0.phase is Phase.STATES and r0.waiting_for() == [(1, "robot_state")]
    # HANDOFFS: with the link's state in, the diagram is made and the PHD predicted and routed.
    lu0 = r0.receive(_msg(out1, RobotState))
    lu1 = r1.receive(_msg(out0, RobotState))
    assert _kinds(lu0) == [(1, LinkUpdate)] and _kinds(lu1) == [(0, LinkUpdate)]
    assert r0.phase is Phase.HANDOFFS and r0.waiting_for() == [(1, "link_update")]
    # CORRECTOR, sensor 0 (robot 0's, one detection): robot 0 waits for robot 1's share of the normaliser.
    assert r0.receive(_msg(lu1, LinkUpdate)) == []
    assert r0.phase is Phase.CORRECTOR and r0.waiting_for() == [(1, "partial_normaliser")]
    part = r1.receive(_msg(lu0, LinkUpdate))
    assert _kinds(part) == [(0, PartialNormaliser)]
    assert _msg(part, PartialNormaliser).holds_fov_cells  # robot 1 holds cells robot 0 saw
    assert r1.waiting_for() == [(0, "total_normaliser")]
    # Robot 0 sums the shares, sends the total, applies both sensors (robot 1's has no measurement),
    # and plans: its Checkpoint goes to its link of the next step.
    done0 = r0.receive(_msg(part, PartialNormaliser))
    assert _kinds(done0) == [(1, TotalNormaliser), (1, Checkpoint)]
    # ESTIMATES: it waits for its cell neighbour's PHD at the border (its Checkpoint).
    assert r0.phase is Phase.ESTIMATES and r0.waiting_for() == [(1, "checkpoint")] and r0.result is None
    done1 = r1.receive(_msg(done0, TotalNormaliser))
    assert _kinds(done1) == [(0, Checkpoint)] and r1.phase is Phase.ESTIMATES
    assert r0.receive(_msg(done1, Checkpoint)) == [] and r1.receive(_msg(done0, Checkpoint)) == []
    assert r0.phase is Phase.DONE and r0.waiting_for() == [] and r0.result.step == 0
    assert r1.phase is Phase.DONE and r1.result.step == 0
    # The team's PHD is the centralised filter's: predict, then the iterated corrector (Eq. 1, Eq. 2).
    model = r0.model
    free = np.ones(GEOMETRY.shape, dtype=bool)
    prior = np.full(GEOMETRY.shape, model.prior_per_cell)
    all_cells = np.arange(GEOMETRY.size)
    central = phd.centralised_step(model, free, prior, [(0, all_cells, np.array([TARGET_M])),
                                                        (1, all_cells, np.zeros((0, 2)))])
    team = r0.phd_grid() + r1.phd_grid()
    assert not (r0.held & r1.held).any() and (r0.held | r1.held).all()
    np.testing.assert_allclose(team, central, rtol=1e-12, atol=1e-15)
    # The estimate is the detected target, reported once.
    est = np.concatenate([r0.result.estimates.positions_m, r1.result.estimates.positions_m])
    assert len(est) == 1 and np.linalg.norm(est[0] - TARGET_M) < 1.0


def test_a_message_of_the_next_step_waits_and_a_duplicate_is_ignored():
    r0, r1 = _pair()
    s0 = _msg(r0.start_step(_reading(0)), RobotState)
    s1 = _msg(r1.start_step(_reading(1)), RobotState)
    lu0 = r0.receive(s1)
    assert r0.receive(s1) == [] and "duplicate robot_state" in r0.rejected[-1]
    lu1 = r1.receive(s0)
    out0 = r0.receive(_msg(lu1, LinkUpdate))
    out1 = r1.receive(_msg(lu0, LinkUpdate))  # no detection anywhere: no normaliser
    assert _kinds(out0) == [(1, Checkpoint)] and _kinds(out1) == [(0, Checkpoint)]
    r0.receive(_msg(out1, Checkpoint))
    r1.receive(_msg(out0, Checkpoint))
    assert r0.phase is Phase.DONE and r1.phase is Phase.DONE
    # Robot 1 begins step 1 first: its state reaches robot 0 before robot 0's step 1 and waits for it.
    nxt = r1.start_step(_reading(1, step=1))
    assert r0.receive(_msg(nxt, RobotState)) == [] and r0.phase is Phase.DONE
    out0 = r0.start_step(_reading(0, step=1))
    assert _kinds(out0) == [(1, RobotState), (1, LinkUpdate)] and r0.phase is Phase.HANDOFFS
    # A message of a step long gone is ignored, with its reason.
    assert r0.receive(s1) == [] and "stale" in r0.rejected[-1]


@pytest.mark.parametrize("phase", [Phase.STATES, Phase.HANDOFFS, Phase.CORRECTOR, Phase.ESTIMATES, Phase.DONE])
def test_a_step_tried_again_without_a_dead_link_is_the_step_begun_without_it(phase):
    """Robot 1 dies while robot 0 is in ``phase`` of step 0: the world's next try of step 0 (attempt 1,
    robot 1 retired) gives robot 0 exactly what a robot that never had robot 1 computes, and a message of
    the abandoned try that comes late is ignored."""
    r0, r1 = _pair()
    s0 = _msg(r0.start_step(_reading(0, detections=[TARGET_M])), RobotState)
    s1 = _msg(r1.start_step(_reading(1)), RobotState)
    late = s1
    if phase >= Phase.HANDOFFS:
        lu1 = r1.receive(s0)
        lu0 = r0.receive(s1)
        late = _msg(lu1, LinkUpdate)
    if phase >= Phase.CORRECTOR:
        r0.receive(_msg(lu1, LinkUpdate))
    if phase >= Phase.ESTIMATES:
        cp1 = r1.receive(_msg(lu0, LinkUpdate))
        r0.receive(_msg(cp1, PartialNormaliser))
    if phase is Phase.DONE:  # the whole step, message by message, on a new pair
        r0, r1 = _pair()
        queue = [(0, to, m) for to, m in r0.start_step(_reading(0, detections=[TARGET_M]))]
        queue += [(1, to, m) for to, m in r1.start_step(_reading(1))]
        late = queue[-1][2]
        cores = {0: r0, 1: r1}
        while queue:
            frm, to, m = queue.pop(0)
            queue += [(to, t, x) for t, x in cores[to].receive(m)]
    assert r0.phase is phase
    out = r0.start_step(_reading(0, detections=[TARGET_M], attempt=1, retired=(1,)))
    assert out == [] and r0.phase is Phase.DONE and r0.waiting_for() == []  # no link left
    assert r0.receive(late) == [] and "stale" in r0.rejected[-1]
    alone = RobotCore(0, GEOMETRY, r0.config)
    alone.start_step(_reading(0, detections=[TARGET_M], retired=(1,)))
    np.testing.assert_array_equal(r0.weights, alone.weights)
    np.testing.assert_array_equal(r0.result.estimates.positions_m, alone.result.estimates.positions_m)
    np.testing.assert_array_equal(r0.result.command.waypoint_m, alone.result.command.waypoint_m)
    assert r0.result.command.attempt == 1 and r0.dead == {1}


def _router_pair():
    from agents.router import InMemoryRouter

    r0, r1 = _pair()
    router = InMemoryRouter({0: r0, 1: r1})
    sent = {}
    router.watch = lambda frm, to, msg: sent.__setitem__((type(msg), frm, k[0]), msg)
    k = [0]

    def step(det0=None, det1=None):
        sent.clear()
        out = router.run_step({0: _reading(0, k[0], det0), 1: _reading(1, k[0], det1)})
        k[0] += 1
        return out, dict(sent)

    return r0, r1, step


def test_the_first_diagram_is_weighted_by_what_each_robot_sees():
    """Algorithm 1's start: U_i of step 0 comes from the uniform prior over F_i updated by the robot's own
    first measurements (Eq. 2 with one sensor), not from the prior alone (which gives a plain Voronoi)."""
    r0, r1, step = _router_pair()
    _, sent = step(det0=[TARGET_M])
    u0, u1 = sent[(RobotState, 0, 0)].nusc_U, sent[(RobotState, 1, 0)].nusc_U
    model, free = r0.model, np.ones(GEOMETRY.shape, bool)
    prior = np.full(GEOMETRY.shape, model.prior_per_cell)
    cells = np.arange(GEOMETRY.size)
    from agents.planner import nusc

    seen = phd.update_grid(model, free, prior, cells, np.array([TARGET_M]))
    unseen = phd.update_grid(model, free, prior, cells, np.zeros((0, 2)))
    assert u0 == pytest.approx(nusc(seen.ravel(), model.p_d, r0.config.nusc_mu)[2], rel=1e-12)
    assert u1 == pytest.approx(nusc(unseen.ravel(), model.p_d, r0.config.nusc_mu)[2], rel=1e-12)
    assert u0 > u1  # robot 0 watches a target: a smaller power cell


def test_nusc_is_over_the_whole_field_of_view_including_the_links_cells():
    """Eq. (5): C_max over all of F_i. Robot 0 sees the whole room; the target's PHD sits in robot 1's cell."""
    from agents.planner import nusc

    r0, r1, step = _router_pair()
    far = (7.2, 2.9)  # in robot 1's cell
    step(det0=[far])
    assert r1.owner[2, 7] == 1 and r1.phd_grid()[2, 7] > 10 * r0.phd_grid().max()
    _, sent = step()
    theirs = sent[(LinkUpdate, 1, 1)]  # robot 1's mass after its hand-offs of step 1 (the whole room is F_0)
    mu = r0.config.nusc_mu
    whole = nusc(np.concatenate([r0.phd_grid().ravel(), theirs.kept_weights_in_view]), r0.model.p_d, mu)[2]
    own_only = nusc(r0.phd_grid().ravel(), r0.model.p_d, mu)[2]
    assert r0.result.nusc_U == pytest.approx(whole, rel=1e-12) and whole > own_only + 1e-3


def test_no_robot_tracks_at_step_0_for_want_of_a_relayed_frontier_distance():
    """Every beta starts unknown; a robot without a frontier in its cell at step 0 takes the distance to the
    nearest frontier of its own map, so it covers (beta <= d_f) instead of tracking nothing."""
    from agents.planner import STRATEGY_TRACK
    from deploy.inmemory import InMemoryRun
    from deploy.maps import fleet_starts, load_map
    from world.sim import World

    grid = load_map("paper")
    run = InMemoryRun.create(World(grid, fleet_starts(grid, 12), seed=0))
    m = run.step()
    assert STRATEGY_TRACK not in m.strategies and sum(m.strategies.values()) == 12
    assert all(np.isfinite(c.result.beta_m) and c.result.beta_m < c.config.d_f_m for c in run.router.cores.values())


def test_a_target_on_a_cell_border_is_reported_once():
    """Its mass is split by the border; the robot that holds its peak reports it, with both sides' mass."""
    r0, r1, step = _router_pair()
    border = (5.0, 3.0)  # the two cells meet at x = 5 m
    for _ in range(3):
        results, _ = step(det0=[border], det1=[border])
    assert (r0.owner == 0).sum() == (r1.owner == 1).sum()  # an even split: the mass lies on both sides
    side0, side1 = r0.phd_grid()[:, 4].sum(), r1.phd_grid()[:, 5].sum()
    assert min(side0, side1) > 0.2
    est = [(i, p, w) for i, r in results.items() for p, w in zip(r.estimates.positions_m, r.estimates.weights)]
    assert len(est) == 1
    _, pos, mass = est[0]
    assert np.linalg.norm(pos - border) < 0.5 and mass > side0 + side1 - 0.05


# --------------------------------------------------------------------------
# Bad input from the network: refused before it changes anything, never a crash (issue 28)
# --------------------------------------------------------------------------


def _team_pair():
    r0, r1 = _pair()
    return RobotCore(0, GEOMETRY, r0.config, team_size=2), RobotCore(1, GEOMETRY, r0.config, team_size=2)


def _deliver(cores: dict, queue: list) -> None:
    """Deliver ``(to, message)`` pairs, and whatever they cause, until nothing is left to deliver."""
    while queue:
        to, msg = queue.pop(0)
        if to in cores:
            queue += cores[to].receive(msg)


def test_a_reading_that_cannot_be_the_robots_is_refused_before_anything_changes():
    r0, _ = _team_pair()
    good = _reading(0)
    cells = good.seen_cells.copy()
    cells[-1] = GEOMETRY.size  # one past the last cell: an IndexError deep in the core before
    bad = {
        "another robot's": _reading(1),
        "a cell off the grid": dataclasses.replace(good, seen_cells=cells),
        "a pose off the grid": dataclasses.replace(good, pose_m=np.array([-0.5, 3.0])),
        "a radio neighbour nobody runs": dataclasses.replace(good, radio_neighbours=np.array([1, 2], np.int32)),
        "a retired robot nobody runs": dataclasses.replace(good, retired=np.array([9], np.int32)),
    }
    for name, reading in bad.items():
        assert r0.reading_problem(reading), name
        with pytest.raises(ValueError, match="cannot take"):
            r0.start_step(reading)
        assert r0.cur is None and r0.phase is None and not r0.links, name
    assert r0.reading_problem(good) == ""
    assert _kinds(r0.start_step(good)) == [(1, RobotState)]
    # Whoever is in the team is known only when it is given: without it, any robot id may be a robot.
    assert RobotCore(0, GEOMETRY, r0.config).reading_problem(bad["a radio neighbour nobody runs"]) == ""


def test_a_step_start_that_raises_half_way_leaves_the_robot_as_it_was(monkeypatch):
    """The shell gives the reading again: the step is then exactly that of a robot that never failed."""
    cores, twins = dict(enumerate(_team_pair())), dict(enumerate(_team_pair()))
    for pair in (cores, twins):
        _deliver(pair, [(to, m) for i in (0, 1) for to, m in pair[i].start_step(_reading(i, detections=[TARGET_M]))])
        assert all(c.phase is Phase.DONE for c in pair.values())
    r0 = cores[0]
    real, calls = r0._send_states, []

    def fails_once():
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("a bug deep in the core")
        return real()

    monkeypatch.setattr(r0, "_send_states", fails_once)
    moved = dataclasses.replace(_reading(0, step=1, detections=[TARGET_M]), pose_m=np.array([3.5, 2.5]))
    weights, links, early = r0.weights.copy(), set(r0.links), list(r0.early)
    with pytest.raises(RuntimeError):
        r0.start_step(moved)  # (it had taken the pose and the map, and saved the step's start)
    assert r0.cur.step == 0 and r0.phase is Phase.DONE and r0.result.step == 0
    assert r0.pose_m.tolist() == list(POSES_M[0]) and r0.links == links and r0.early == early
    np.testing.assert_array_equal(r0.weights, weights)
    for pair in (cores, twins):
        out = [(to, m) for to, m in pair[0].start_step(moved)]
        out += pair[1].start_step(_reading(1, step=1))
        _deliver(pair, out)
    for i in (0, 1):
        assert cores[i].phase is Phase.DONE and cores[i].result.step == 1
        np.testing.assert_array_equal(cores[i].weights, twins[i].weights)
        np.testing.assert_array_equal(cores[i].result.command.waypoint_m, twins[i].result.command.waypoint_m)


def _introducing(lu: LinkUpdate, robot: int) -> LinkUpdate:
    """``lu`` with one more introduction: robot ``robot``, next to the receiver."""
    return dataclasses.replace(lu, introduce_ids=np.append(lu.introduce_ids, robot).astype(np.int32),
                               introduce_poses_m=np.vstack([lu.introduce_poses_m, [[5.0, 3.0]]]),
                               introduce_U=np.append(lu.introduce_U, 0.0))


@pytest.mark.parametrize("team", [None, 2])
def test_an_introduction_of_a_robot_nobody_runs_is_ignored_in_a_known_team(team):
    """Linked to a robot id that does not exist, a robot would wait for its Checkpoint for ever (the run hung
    until the watchdog); in a team of 2, robot 5 is nobody and its introduction is ignored."""
    r0, r1 = (RobotCore(i, GEOMETRY, _pair()[0].config, team_size=team) for i in (0, 1))
    s0 = _msg(r0.start_step(_reading(0)), RobotState)
    s1 = _msg(r1.start_step(_reading(1)), RobotState)
    lu0, lu1 = r0.receive(s1), r1.receive(s0)
    before = r0.rejections
    out0 = r0.receive(_introducing(_msg(lu1, LinkUpdate), 5))
    out1 = r1.receive(_msg(lu0, LinkUpdate))
    r0.receive(_msg(out1, Checkpoint))
    if team is None:  # the hazard: the stranger is a link of the next step, whose Checkpoint never comes
        assert 5 in r0.links and (5, Checkpoint) in _kinds(out0)
        assert r0.phase is Phase.ESTIMATES and r0.waiting_for() == [(5, "checkpoint")]
        return
    assert _kinds(out0) == [(1, Checkpoint)] and r0.links == {1}
    assert r0.phase is Phase.DONE and r0.result.next_links == (1,)
    assert r0.rejections == before + 1 and "introduction of 1 robots not of the team: [5]" in r0.rejected[-1]


def test_a_message_from_a_robot_nobody_runs_is_refused_and_not_answered():
    r0, _ = _team_pair()
    s = _msg(r0.start_step(_reading(0)), RobotState)
    stranger = dataclasses.replace(s, sender=7, step=0)
    assert r0.receive(stranger) == [] and "not a robot of the team" in r0.rejected[-1]
    assert r0.not_linked(7, 0) == []
    # Unknown team: a robot that counts this one as a link is answered, so it stops waiting (Unlink).
    alone = RobotCore(0, GEOMETRY, r0.config)
    alone.start_step(_reading(0))
    assert [type(m) for _, m in alone.receive(stranger)] == [Unlink]


def test_the_rejections_kept_are_bounded_and_every_one_is_counted():
    r0, r1 = _team_pair()
    s1 = _msg(r1.start_step(_reading(1)), RobotState)
    r0.start_step(_reading(0))
    r0.receive(s1)
    n = 3 * REJECTIONS_KEPT
    for k in range(n):
        r0.receive(dataclasses.replace(s1, step=0, attempt=0, nusc_U=float(k)))  # a duplicate each time
    assert r0.rejections == n and len(r0.rejected) == REJECTIONS_KEPT
    assert all("duplicate robot_state" in r for r in r0.rejected)
    assert r0.phase is Phase.HANDOFFS  # and the step goes on


def test_the_step_protocol_table_names_a_method_of_the_core_for_every_part_of_every_phase():
    from agents.step import STEP_PROTOCOL

    assert set(STEP_PROTOCOL) | {Phase.DONE} == set(Phase)  # every phase but the last has its rule
    for phase, rule in STEP_PROTOCOL.items():
        for name in (rule.work, rule.complete, rule.missing, rule.then):
            assert name is None or callable(getattr(RobotCore, name, None)), (phase, name)
        assert rule.next == phase + 1  # the phases follow one another, in order
