"""Robots that die at any moment of a step (in memory): the step is tried again without them.

The process tests (``test_faults_process.py``) kill real processes at random
wall times; here every moment of a step is reached deterministically.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from agents.core import Peer
from deploy.inmemory import InMemoryRun
from deploy.maps import fleet_starts, load_map
from helpers import record_deliveries
from world.sim import World, WorldConfig
from world.targets import TargetModel


def _run(robots=6, seed=3, map_name="paper", targets=8):
    grid = load_map(map_name)
    world = World(grid, fleet_starts(grid, robots), WorldConfig(targets=TargetModel(count=targets)), seed=seed)
    return InMemoryRun.create(world)


def _kill_when(run, victim: int, step: int, phase, after: int = 0):
    """Kill ``victim`` at the ``after``-th delivery of ``step`` at which its core is in ``phase``."""
    done = []
    seen = [0]

    def hook(router, _count):
        core = router.cores.get(victim)
        if done or core is None or core.cur is None or core.cur.step != step:
            return
        if phase == "finished" and core.result is not None and core.result.step == step or \
                core.result is None and (phase == "any" or core.cur.phase == phase):
            seen[0] += 1
            if seen[0] > after:
                router.kill(victim)
                done.append(phase)

    run.router.on_delivery = hook
    return done


@pytest.mark.parametrize("phase", [1, 2, 3, 4, "finished"])
def test_a_robot_killed_in_any_phase_does_not_stop_its_neighbours(phase):
    run = _run()
    for _ in range(6):
        run.step()
    victim = max(run.router.cores, key=lambda i: len(run.router.cores[i].links))
    done = _kill_when(run, victim, 6, phase)
    for _ in range(6):  # Deadlock if any live robot cannot finish a step
        run.step()
    assert done == [phase], "the kill never happened: the test proves nothing"
    assert victim not in run.router.cores and len(run.router.cores) == 5
    assert all(victim not in c.links for c in run.router.cores.values())
    assert run.router.redone_steps == (0 if phase == "finished" else 1)


def test_a_robot_killed_before_it_senses_is_not_waited_for():
    run = _run()
    for _ in range(4):
        run.step()
    run.router.kill(2)
    for _ in range(4):
        run.step()
    assert 2 not in run.world.robots


@pytest.mark.parametrize("seed", range(6))
def test_deaths_at_random_moments_never_deadlock(seed):
    """Two robots die at random deliveries, possibly in one step, possibly in a step's second try."""
    rng = np.random.default_rng(seed)
    run = _run(robots=7, seed=seed)
    for _ in range(5):
        run.step()
    victims = [int(v) for v in rng.choice(sorted(run.router.cores), size=2, replace=False)]
    at = run.router.delivered + int(rng.integers(1, 400))
    at2 = at + int(rng.integers(0, 300))

    def hook(router, count):
        for k, victim in ((at, victims[0]), (at2, victims[1])):
            if count == k and victim in router.cores:
                router.kill(victim)

    run.router.on_delivery = hook
    for _ in range(8):
        run.step()
    assert not any(v in run.router.cores for v in victims), "a kill never happened"
    for c in run.router.cores.values():
        assert not set(victims) & c.links and set(victims) <= c.dead


# ------------------------------------------------------- a death gives the same run at any moment
def _outcome(run) -> list:
    """Everything a run computed so far that a user sees, exactly: metrics, and each robot's PHD and result."""
    cores = run.router.cores
    return [run.metrics, sorted(cores), [(cores[i].weights.tobytes(), cores[i].held.tobytes(),
                                          cores[i].result.estimates.positions_m.tobytes(),
                                          cores[i].result.command.waypoint_m.tobytes(), cores[i].strategy,
                                          cores[i].mass_adopted) for i in sorted(cores)]]


@pytest.fixture(scope="module")
def six_steps():
    run = _run()
    for _ in range(6):
        run.step()
    victim = max(run.router.cores, key=lambda i: run.router.cores[i].phd_mass)  # most to lose
    return run, victim


@pytest.mark.parametrize("after", [0, 3, 11, 40, 90])
def test_a_death_at_any_moment_of_a_step_gives_the_run_of_a_death_before_it(six_steps, after):
    """Killed at the ``after``-th delivery of step 6 that finds it unfinished: step 6 is tried again
    without it, and steps 6-9 are exactly those of a run where it died before step 6 began."""
    base, victim = six_steps
    ref = copy.deepcopy(base)
    ref.router.kill(victim)
    for _ in range(4):
        ref.step()
    run = copy.deepcopy(base)
    done = _kill_when(run, victim, 6, "any", after=after)
    for _ in range(4):
        run.step()
    assert done == ["any"], "the kill never happened: the test proves nothing"
    assert run.router.redone_steps == 1 and ref.router.redone_steps == 0
    assert _outcome(run) == _outcome(ref)


def test_a_death_after_finishing_a_step_gives_the_run_of_a_death_after_it(six_steps):
    """Killed once its step 6 is done (its Checkpoint of step 7 sent): step 6 stands, and steps 7-9 are
    exactly those of a run where it died between steps 6 and 7."""
    base, victim = six_steps
    ref = copy.deepcopy(base)
    ref.step()
    ref.router.kill(victim)
    for _ in range(3):
        ref.step()
    run = copy.deepcopy(base)
    done = _kill_when(run, victim, 6, "finished")
    for _ in range(4):
        run.step()
    assert done == ["finished"] and run.router.redone_steps == 0
    assert _outcome(run) == _outcome(ref)


def _fleet_mass(run) -> float:
    return sum(c.phd_mass for c in run.router.cores.values())


def test_a_dead_robots_phd_mass_is_taken_over_exactly(six_steps):
    """Dead before step 6 (or, the same, at any moment of it): the team's PHD mass after step 6 equals
    that of a run where its cells were handed over to its lowest-id link before the step (1e-9)."""
    base, victim = six_steps
    ref = copy.deepcopy(base)
    cores = ref.router.cores
    v = cores[victim]
    heir = cores[min(v.links)]
    heir.weights[:] += v.weights
    heir.held[:] |= v.held
    for c in cores.values():
        c.mirrors.pop(victim, None)
    ref.router.kill(victim)
    ref.step()
    lost = copy.deepcopy(base)
    for c in lost.router.cores.values():  # the control: nothing recovered
        c.mirrors.pop(victim, None)
    lost.router.kill(victim)
    lost.step()
    assert _fleet_mass(ref) - _fleet_mass(lost) > 5.0, "the victim held little mass: the test proves nothing"
    killed = copy.deepcopy(base)
    _kill_when(killed, victim, 6, 3)
    killed.step()
    assert killed.router.redone_steps == 1
    assert _fleet_mass(killed) == pytest.approx(_fleet_mass(ref), abs=1e-9)


def test_unlink_resolves_a_one_sided_link():
    """Robot a counts b as a link, b does not (their introducer died after telling only a, once a had
    everything it needed from it): b answers a's RobotState with Unlink, and neither waits for the other."""
    run = _run(robots=10, seed=2)
    for _ in range(30):
        run.step()
    cores = run.router.cores
    a, b = next((i, j) for i in sorted(cores) for j in sorted(cores) if i != j and j not in cores[i].links)
    cores[a].links.add(b)  # what agents.links.update_links does with an introduction
    cores[a].peers[b] = Peer(cores[b].pose_m.copy(), cores[b].nusc_U, np.inf, 0)
    mark = cores[a].sent_seq.get(b, -1)
    sent = record_deliveries(run.router)
    run.step()  # Deadlock if a waited for b
    unlinks = [(d.sender, d.to) for d in sent if d.kind == "unlink"]
    assert unlinks == [(b, a)]
    assert b not in cores[a].links and a not in cores[b].links
    assert cores[a].sent_seq.get(b, -1) == mark  # b dropped a's map delta: it is still due when they link
    run.step()


def test_a_robot_asked_to_resend_by_a_robot_it_is_not_linked_to_answers_unlink():
    """The other half of a one-sided link: a's RobotState to b was lost, so b only hears a's Resend."""
    run = _run(robots=6, seed=1)
    for _ in range(3):
        run.step()
    cores = run.router.cores
    step = cores[0].cur.step
    link = sorted(cores[0].links)[0]
    stranger = 99
    out = cores[0].not_linked(stranger, step)
    assert [(to, type(m).KIND, m.step, m.sender) for to, m in out] == [(stranger, "unlink", step, 0)]
    assert cores[0].not_linked(link, step) == []  # a link is answered with what was sent to it
    assert cores[0].not_linked(stranger, step + 1) == []  # not a step it is in
    cores[0].dead.add(stranger)
    assert cores[0].not_linked(stranger, step) == []  # the dead get nothing


def test_a_resend_from_a_link_of_the_next_step_is_never_answered_with_unlink():
    """Robot a waits in ESTIMATES for the Checkpoint of b, a link of the next step only, while b is still in
    its corrector: b must not tell a "not linked" (that would drop the new link from a's next step only);
    once b's corrector is done, what a asks for is b's Checkpoint, which b sends again."""
    run = _run(robots=10, seed=2)
    seen = []

    def hook(router, _count):
        for a, ca in router.cores.items():
            cur = ca.cur
            if seen or cur is None or ca.result is not None or cur.phase != 4:
                continue
            for b, _ in ca.checkpoints_missing():
                cb = router.cores.get(b)
                if b not in cur.links_at_start and cb is not None and cb.cur.step == cur.step and cb.phase < 4:
                    seen.append((a, b, cb.not_linked(a, cur.step)))
                    return

    run.router.on_delivery = hook
    for _ in range(40):
        run.step()
        if seen:
            break
    assert seen, "no robot waited for a new link's Checkpoint: the test proves nothing"
    assert seen[0][2] == []
