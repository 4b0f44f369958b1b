"""The TOMB/P as a robot's filter (agents/tomb_filter.py): the team equals the centralised TOMB/P."""

from __future__ import annotations

import numpy as np
import pytest

from agents import phd as phdlib
from agents import tomb as tb
from agents.config import RobotConfig
from agents.holdings import mirror_holders
from agents.tomb_filter import MIRROR_COPIES, SHARE_COLUMNS, TombRows, TombTracks
from deploy.inmemory import InMemoryRun
from deploy.maps import fleet_starts, load_map
from protocol import codec
from protocol.errors import ProtocolError
from protocol.grid import FREE
from protocol.messages import PartialNormaliser
from world.sim import World, WorldConfig
from world.targets import TargetModel


def _centralised(cores, grid):
    """The centralised TOMB/P's step (the robots' model, on the true map): every sensor in id order."""
    flt = next(iter(cores.values())).target_filter
    model, tomb = flt.model, flt.tomb
    free = grid.cells == FREE
    kernel = phdlib.motion_kernel(model, free)
    F, Q = tb.cv_matrices(model.dt_s, tomb.accel_psd_m2_s3)
    state = {"tracks": tb.Tracks.empty(), "D": phdlib.prior_grid(model, free).ravel()}

    def step(k: int, sensors) -> tuple[tb.Tracks, np.ndarray]:
        tracks, D = tb.predict(model, tomb, state["tracks"], state["D"], free, kernel, F, Q)
        for i, fov, z in sorted(sensors, key=lambda s: s[0]):
            tracks, D = tb.scan_update(model, tomb, tracks, D, free.ravel(), fov, z, k, i)
        state.update(tracks=tracks, D=D)
        return tracks, D

    return step


def _team_equals(cores, tracks: tb.Tracks, D: np.ndarray, k: int) -> None:
    team = tb.Tracks.concat([c.target_filter.tracks for c in cores.values()])
    np.testing.assert_array_equal(team.label, tracks.label, err_msg=f"step {k}")
    assert (team.P == np.swapaxes(team.P, 1, 2)).all(), f"step {k}: a covariance is not exactly symmetric"
    for name in ("r", "m", "P"):
        np.testing.assert_allclose(getattr(team, name), getattr(tracks, name), rtol=0, atol=1e-9, err_msg=f"step {k}")
    undetected = sum(np.where(c.held, c.target_filter.weights, 0.0) for c in cores.values())
    np.testing.assert_allclose(undetected, D, rtol=0, atol=1e-9, err_msg=f"step {k}")


def _team_of_eight():
    """8 robots with the tomb filter on the paper map, knowing it, and the centralised TOMB/P beside them."""
    grid = load_map("paper")
    world = World(grid, fleet_starts(grid, 8), WorldConfig(targets=TargetModel(count=10)), seed=4)
    run = InMemoryRun.create(world, RobotConfig(filter="tomb"))
    cores = run.router.cores
    for c in cores.values():
        c.states[:] = grid.cells
    return world, run, cores, _centralised(cores, grid)


def _scans(readings) -> list:
    """Each robot's scan of the step: ``(robot, its free field of view, its measurements)``."""
    return [(i, np.sort(r.seen_cells[r.seen_states == FREE]).astype(np.int64), r.detections_m)
            for i, r in readings.items()]


def test_tracks_cross_the_wire_bit_for_bit_with_each_covariance_as_its_upper_triangle():
    """TombTracks sends 10 numbers of each (exactly symmetric) covariance; the receiver's tracks are the
    sender's to the bit, and a payload with a row missing is refused by name."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 4, 4))
    P = A @ np.swapaxes(A, 1, 2)
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    sent = tb.Tracks(rng.uniform(size=3), rng.normal(size=(3, 4)), P, np.array([[7, 2, 0], [7, 2, 1], [9, 0, 4]]))
    packed = codec.pack_payloads({"filter": TombTracks.of(sent)})
    got = codec.unpack_payload(packed, "filter", TombTracks).tracks()
    for name in ("r", "m", "P", "label"):
        np.testing.assert_array_equal(getattr(got, name), getattr(sent, name))
    assert got.label.dtype == np.int64
    with pytest.raises(ProtocolError, match="P_triu"):
        TombTracks(r=sent.r, m=sent.m, P_triu=np.zeros((2, 10)), label=sent.label.astype(np.int32)).validate()


def test_moving_robots_on_real_links_hold_the_centralised_tomb_over_200_steps():
    """8 robots that move by Algorithm 1 on the paper map (knowing it), linked by radio and cells, with the
    world's clutter: after every step the tracks the team holds (each by one robot) are the centralised
    TOMB/P's, label for label, and the undetected intensity they hold is its. Tracks change hands."""
    world, run, cores, central = _team_of_eight()
    handed = reported = 0
    holder_before: dict = {}
    for k in range(200):
        readings = run.readings()
        sensors = _scans(readings)
        results = run.router.run_step(readings)
        tracks, D = central(k, sensors)
        _team_equals(cores, tracks, D, k)
        holders = {tuple(lab): i for i, c in cores.items() for lab in c.target_filter.tracks.label.tolist()}
        handed += sum(1 for lab, i in holders.items() if lab in holder_before and holder_before[lab] != i)
        holder_before = holders
        reported += sum(len(r.estimates.positions_m) for r in results.values())
        world.advance({i: r.command.waypoint_m for i, r in results.items()})
    assert handed > 5 and reported > 300, (handed, reported)


def test_a_checkpoint_goes_whole_to_three_links_spread_over_their_ids():
    """mirror_holders: every link for the grid PHD (None) or a robot with at most three links; else the
    lowest, the middle and the highest of the sorted ids."""
    assert mirror_holders((5, 1, 9, 2), None) == (1, 2, 5, 9)
    assert mirror_holders((4, 2), MIRROR_COPIES) == (2, 4)
    assert mirror_holders((1, 2, 3, 12, 14, 15, 20), 3) == (1, 12, 20)
    assert mirror_holders((8, 3, 5, 1), 3) == (1, 5, 8)  # ids 1, 3, 5, 8 at positions 0, 1.5 -> 2, 3


@pytest.mark.parametrize("with_holder", [False, True], ids=["alone", "with-its-lowest-holder"])
def test_a_dead_robots_tracks_are_taken_over_and_the_team_still_equals_the_centralised_tomb(with_holder):
    """As above, and robot 3 dies after step 50 holding tracks (alone, or with the lowest-id link that
    holds its whole Checkpoint): the lowest-id live holder of its mirror takes over its undetected mass and
    tracks; the team equals the centralised TOMB/P fed by the live robots' scans, and no track is lost.
    Robot 3 has more links than copies of its Checkpoint, and the links without a copy hold it bare."""
    world, run, cores, central = _team_of_eight()
    victim, held_at_death = 3, 0
    for k in range(90):
        if k == 51:
            links = cores[victim].cur.next_links
            holders = mirror_holders(links, MIRROR_COPIES)
            assert len(links) > MIRROR_COPIES == len(holders), links
            for j in links:
                assert (len(cores[j].mirrors[victim].cells) > 0) == (j in holders), (j, holders)
            held_at_death = len(cores[victim].target_filter.tracks)
            for dead in (victim, holders[0]) if with_holder else (victim,):
                run.router.kill(dead)
        readings = run.readings()
        sensors = _scans(readings)
        results = run.router.run_step(readings)
        tracks, D = central(k, sensors)
        _team_equals(cores, tracks, D, k)
        world.advance({i: r.command.waypoint_m for i, r in results.items()})
    assert victim not in cores and held_at_death > 0


def test_the_tomb_filter_gives_the_same_run_in_both_engines_with_a_robot_killed(tmp_path):
    """Robot processes over Zenoh (its tracks in LinkUpdate and Checkpoint payloads, its shares in the
    partial normalisers) and the in-memory engine, robot 1 killed at step 9: the same files, byte for byte."""
    from test_plugins import _same_in_both_engines

    scenario = tmp_path / "tomb.toml"
    scenario.write_text('[mission]\nmap = "procedural:3"\nrobots = 5\ntargets = 5\nduration_s = 40.0\nseed = 2\n'
                        '[robot]\nfilter = "tomb"\n')
    s = _same_in_both_engines(tmp_path, scenario, robot=1, step=9)
    assert s["failed"] is None and s["stalled"] is None and s["scenario"]["robot"]["filter"] == "tomb"


def test_the_filters_study_runs_the_paper_mission_with_each_filter():
    from deploy.scenario import from_dict
    from deploy.study import load_study, scenario_for, study_path

    study = load_study(study_path("filters"))
    filters = {}
    for config in ("phd", "tomb"):
        sc = scenario_for(study, config, 2)
        assert (sc.mission.duration_s, sc.mission.robots, sc.mission.targets, sc.mission.seed) == (4000.0, 20, 20, 2)
        filters[config] = from_dict({"robot": sc.robot}).robot_config().filter
    assert filters == {"phd": "phd", "tomb": "tomb"}


def test_a_share_payload_that_does_not_fit_the_sensors_measurements_is_refused_by_name():
    """A link's share of robot i's sensor arrives with association rows of the wrong width: robot i records
    why it refused the payload, keeps the share without it, and the team still finishes the step."""
    import dataclasses
    from collections import deque

    world, run, cores, _ = _team_of_eight()
    for _ in range(5):
        run.step()
    readings = run.readings()
    i = next(i for i in sorted(cores) if len(readings[i].detections_m) and cores[i].links)
    j, M = min(cores[i].links), len(readings[i].detections_m)
    bad = codec.pack_payloads({"filter": TombRows(psi=np.ones((1, M + 1)))})
    outs = {r: cores[r].start_step(readings[r]) for r in sorted(cores)}
    queue = deque((r, to, m) for r in sorted(outs) for to, m in outs[r])
    spoilt = 0
    while queue:
        frm, to, msg = queue.popleft()
        if isinstance(msg, PartialNormaliser) and (frm, to) == (j, i):
            msg, spoilt = dataclasses.replace(msg, payload=bad), spoilt + 1
        if to in cores:
            queue.extend((to, t2, m2) for t2, m2 in run.router.inject(to, codec.encode(msg)))
    assert spoilt == 1
    assert any(f"refused robot {j}'s share payload: {M + 1} association columns for {M} measurements" in r
               for r in cores[i].rejected)
    assert all(c.result is not None and c.result.step == readings[i].step for c in cores.values())
