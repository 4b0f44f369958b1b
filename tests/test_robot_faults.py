"""Robots that die at any moment of a step, learned by each neighbour at its own time (in memory).

The process tests (``test_faults_process.py``) kill real processes at random
wall times; here every moment of a step is reached deterministically.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from deploy.inmemory import InMemoryRun
from deploy.maps import fleet_starts, load_map
from world.sim import World, WorldConfig
from world.targets import TargetModel


def _run(robots=6, seed=3, map_name="paper", targets=8):
    grid = load_map(map_name)
    world = World(grid, fleet_starts(grid, robots), WorldConfig(targets=TargetModel(count=targets)), seed=seed)
    return InMemoryRun.create(world)


def _kill_when(run, victim: int, step: int, phase, notify=True):
    """Kill ``victim`` at the first delivery of ``step`` at which its core is in ``phase``."""
    done = []

    def hook(router, _count):
        core = router.cores.get(victim)
        if done or core is None or core.cur is None or core.cur.step != step:
            return
        if phase == "finished" and core.result is not None and core.result.step == step or \
                core.result is None and core.cur.phase == phase:
            router.kill(victim, notify=notify)
            done.append(phase)

    run.router.on_delivery = hook
    return done


@pytest.mark.parametrize("phase", [1, 2, 3, "finished"])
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


def test_a_robot_killed_before_it_senses_is_not_waited_for():
    run = _run()
    for _ in range(4):
        run.step()
    run.router.kill(2)
    for _ in range(4):
        run.step()
    assert 2 not in run.world.robots


@pytest.mark.parametrize("seed", range(12))
def test_deaths_learned_late_and_in_any_order_never_deadlock(seed):
    """A robot dies at a random delivery; each other robot learns it at its own random later delivery."""
    rng = np.random.default_rng(seed)
    run = _run(robots=7, seed=seed)
    for _ in range(5):
        run.step()
    victims = [int(v) for v in rng.choice(sorted(run.router.cores), size=2, replace=False)]
    at = run.router.delivered + int(rng.integers(1, 400))
    at2 = at + int(rng.integers(0, 300))
    notices: dict[int, list[tuple[int, int]]] = {}

    def hook(router, count):
        for k, victim in ((at, victims[0]), (at2, victims[1])):
            if count == k and victim in router.cores:
                router.kill(victim, notify=False)
                for i in sorted(router.cores):
                    notices.setdefault(count + int(rng.integers(0, 120)), []).append((victim, i))
        for dead, to in notices.pop(count, []):
            router.notify(dead, to)

    run.router.on_delivery = hook
    for _ in range(8):
        run.step()
    assert not any(v in run.router.cores for v in victims), "a kill never happened"
    for c in run.router.cores.values():
        assert not set(victims) & c.links


def test_unlink_resolves_a_one_sided_link():
    """Robot a counts b as a link, b does not (their introducer died after telling only a, once a had
    everything it needed from it): b answers a's RobotState with Unlink, and neither waits for the other."""
    run = _run(robots=10, seed=2)
    for _ in range(30):
        run.step()
    cores = run.router.cores
    a, b = next((i, j) for i in sorted(cores) for j in sorted(cores) if i != j and j not in cores[i].links)
    cores[a].links.add(b)  # what a's _update_links does with an introduction
    cores[a].peers[b] = (cores[b].pose_m.copy(), cores[b].nusc_U, np.inf, 0)
    mark = cores[a].sent_seq.get(b, -1)
    start = len(run.router.deliveries)
    run.step()  # Deadlock if a waited for b
    unlinks = [(d.sender, d.to) for d in run.router.deliveries[start:] if d.kind == "unlink"]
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
    cores[0].peer_lost(stranger)
    assert cores[0].not_linked(stranger, step) == []  # the dead get nothing


# ----------------------------------------------------------------- PHD mass of a robot that dies
def _fleet_mass(run) -> float:
    return sum(c.phd_mass for c in run.router.cores.values())


def _handed_over(run, victim: int) -> None:
    """The reference: the victim's cells handed over to one live link before the step, by hand, and the
    victim gone without any recovery (its mirrors and the hand-offs to it forgotten)."""
    cores = run.router.cores
    v = cores[victim]
    heir = cores[min(v.links)]
    heir.weights += v.weights
    heir.held |= v.held
    for c in cores.values():
        c.mirrors.pop(victim, None)
        c.handed.pop(victim, None)
    run.router.kill(victim)


@pytest.fixture(scope="module")
def six_steps():
    run = _run()
    for _ in range(6):
        run.step()
    victim = max(run.router.cores, key=lambda i: run.router.cores[i].phd_mass)  # most to lose
    return run, victim


def _mass_after_step_6(base, victim, how) -> float:
    run = copy.deepcopy(base)
    if how == "between steps":
        run.router.kill(victim)
    elif how == "before its state reached anyone":
        def hook(router, _count):
            if victim in router.cores:
                router.kill(victim, unsent_to=set(router.cores))

        run.router.on_delivery = hook
    else:
        done = _kill_when(run, victim, 6, how)
    run.step()
    assert victim not in run.router.cores
    if how not in ("between steps", "before its state reached anyone"):
        assert done == [how]
    return _fleet_mass(run)


@pytest.mark.parametrize("how", ["between steps", "before its state reached anyone"])
def test_a_dead_robots_phd_mass_is_taken_over_exactly(six_steps, how):
    """Killed between steps or before its step-6 state reached anyone: the team's PHD mass after step 6
    equals that of a run where its cells were handed over to a live link before the step (1e-9)."""
    base, victim = six_steps
    ref = copy.deepcopy(base)
    _handed_over(ref, victim)
    ref.step()
    lost = copy.deepcopy(base)
    for c in lost.router.cores.values():  # the control: nothing recovered
        c.mirrors.pop(victim, None)
        c.handed.pop(victim, None)
    lost.router.kill(victim)
    lost.step()
    assert _fleet_mass(ref) - _fleet_mass(lost) > 5.0, "the victim held little mass: the test proves nothing"
    assert _mass_after_step_6(base, victim, how) == pytest.approx(_fleet_mass(ref), abs=1e-9)


@pytest.mark.parametrize("phase", [2, 3])
def test_a_robot_dying_mid_step_loses_only_that_steps_update_of_its_mass(six_steps, phase):
    """Killed after its state went out: the mirror of its kept cells is adopted and the hand-offs to it
    taken back; only its step-6 birth and corrector update are missing (here under 0.5 % of the team's mass:
    the update it missed would have lowered the mass on its field of view by up to p_d)."""
    base, victim = six_steps
    ref = copy.deepcopy(base)
    _handed_over(ref, victim)
    ref.step()
    got = _mass_after_step_6(base, victim, phase)
    assert got == pytest.approx(_fleet_mass(ref), rel=5e-3)
    assert got != pytest.approx(_fleet_mass(ref), abs=1e-9)  # (the update it missed: not exact)


def test_a_robot_killed_after_finishing_a_step_has_its_checkpoint_adopted(six_steps):
    """Killed after step 6 ended for it, its checkpoint of step 7 sent (and delivered before the death is
    learned, as on the network): same mass after step 7 as a hand-over of its cells before step 7."""
    base, victim = six_steps
    killed = copy.deepcopy(base)
    done = _kill_when(killed, victim, 6, "finished", notify=False)
    killed.step()
    killed.step()
    assert done == ["finished"]
    ref = copy.deepcopy(base)
    ref.router.on_delivery = None
    ref.step()
    _handed_over(ref, victim)
    ref.step()
    assert _fleet_mass(killed) == pytest.approx(_fleet_mass(ref), abs=1e-9)


@pytest.mark.parametrize("seed", [5, 9, 11, 15, 16, 19, 20, 22, 23])  # the runs with such a moment
def test_mass_recovered_during_a_corrector_never_makes_a_robot_wait_for_a_normaliser(seed):
    """The victim dies just as its adopter, in its corrector, has passed a sensor whose view it held no
    cell of (so it told the sensing robot so, and gets no total) while the victim's mirror holds cells of
    that view. Held at once, that mass would make the adopter wait for that total for ever (seen under
    load); it is held from the adopter's next step on."""
    run = _run(robots=8, seed=seed, targets=12)
    for _ in range(3):
        run.step()
    hit = []

    def hook(router, _count):
        if hit:
            return
        for a, core in router.cores.items():
            cur = core.cur
            if cur is None or core.result is not None or cur.phase != 3:
                continue
            for victim, m in core.mirrors.items():
                live = sorted(j for j in m.links if j in router.cores and j != victim)
                if victim not in router.cores or not live or live[0] != a:
                    continue
                for sid in cur.corrector.order[:cur.corrector.cursor]:
                    s = cur.sensors[sid]
                    if sid not in (a, victim) and len(s.Z) and not core._touches(s) and \
                            np.isin(np.asarray(m.cells), s.fov).any():
                        hit.append((victim, a, sid))
                        router.kill(victim)
                        return

    run.router.on_delivery = hook
    for _ in range(6):  # Deadlock if a robot waits for what never comes
        run.step()
        if hit:
            break
    assert hit, "no such moment in this run: the test proves nothing"
    run.step()
    assert hit[0][0] not in run.router.cores
