"""The world's lock-step rules (world.lockstep), fed with events: no clock anywhere."""

from __future__ import annotations

import numpy as np
import pytest

from world.lockstep import DONE, RUNNING, STARTING, LockStep


def test_starts_only_when_every_expected_robot_is_alive():
    g = LockStep(frozenset({0, 1, 2}), steps=5)
    assert g.state == STARTING and g.waiting_for() == [0, 1, 2]
    assert g.alive(0) and g.alive(2)
    assert g.state == STARTING and g.waiting_for() == [1]
    assert g.command(0, 0) == "the world is starting"
    assert g.alive(1)
    assert g.state == RUNNING and g.step == 0 and g.waiting_for() == [0, 1, 2]


def test_a_robot_that_dies_before_the_start_is_not_waited_for():
    g = LockStep(frozenset({0, 1}), steps=3)
    g.alive(0)
    assert g.dead(1) and g.state == RUNNING and g.waiting_for() == [0]
    assert g.alive(1) is False


def test_advances_only_when_every_live_robot_has_commanded():
    g = LockStep(frozenset({0, 1, 2}), steps=3)
    for i in (0, 1, 2):
        g.alive(i)
    assert g.command(1, 0) == "" and not g.ready
    assert g.command(0, 0) == "" and not g.ready and g.waiting_for() == [2]
    with pytest.raises(RuntimeError, match="waiting for"):
        g.advance()
    assert g.command(2, 0) == "" and g.ready
    g.advance()
    assert g.step == 1 and not g.ready and g.waiting_for() == [0, 1, 2]


def test_commands_that_do_not_count_are_refused_with_a_reason():
    g = LockStep(frozenset({0, 1}), steps=3)
    g.alive(0)
    g.alive(1)
    assert "step 1" in g.command(0, 1)
    assert g.command(0, 0) == ""
    assert "already" in g.command(0, 0)
    assert "not a live robot" in g.command(7, 0)
    assert g.waiting_for() == [1]


def test_death_is_the_only_way_to_stop_being_waited_for():
    g = LockStep(frozenset({0, 1, 2}), steps=4)
    for i in (0, 1, 2):
        g.alive(i)
    g.command(0, 0)
    assert g.dead(2) and g.waiting_for() == [0, 1]  # it had not commanded: the step is tried again
    assert g.attempt == 1 and "attempt 0" in g.command(1, 0, 0)
    assert not g.dead(2)  # once
    g.command(0, 0, 1)
    g.command(1, 0, 1)
    assert g.ready
    g.advance()
    assert g.waiting_for() == [0, 1] and g.attempt == 0


def test_a_dead_robot_that_comes_back_stays_retired():
    g = LockStep(frozenset({0, 1}), steps=4)
    g.alive(0)
    g.alive(1)
    g.dead(1)
    assert g.alive(1) is False  # a frozen robot whose session reconnects after the lease
    assert "not a live robot" in g.command(1, 0)
    assert g.waiting_for() == [0]


def test_a_command_that_arrived_before_a_death_does_not_count_twice():
    g = LockStep(frozenset({0, 1}), steps=2)
    g.alive(0)
    g.alive(1)
    g.command(1, 0)
    g.dead(1)  # it had commanded: the step stands
    assert not g.ready and g.waiting_for() == [0] and g.attempt == 0
    g.command(0, 0)
    g.advance()
    g.command(0, 1)
    g.advance()
    assert g.state == DONE and g.waiting_for() == [0] and not g.ready
    assert g.command(0, 2) == "the world is done"


def test_every_robot_dead_runs_the_world_alone_to_its_end():
    g = LockStep(frozenset({0}), steps=2)
    g.alive(0)
    g.dead(0)
    assert g.ready
    g.advance()
    g.advance()
    assert g.state == DONE


@pytest.mark.parametrize("seed", range(20))
def test_random_event_orders_never_advance_without_a_live_robot(seed):
    """Any interleaving of commands, deaths and repeats: a step is complete exactly when all live commanded."""
    rng = np.random.default_rng(seed)
    n, steps = 6, 8
    g = LockStep(frozenset(range(n)), steps=steps)
    for i in rng.permutation(n):
        g.alive(int(i))
    dead: set[int] = set()
    while g.state == RUNNING:
        sent: set[int] = set()
        while not g.ready:
            i = int(rng.integers(n))
            if rng.random() < 0.05 and i not in dead:
                tried = g.attempt
                g.dead(i)
                dead.add(i)
                assert g.attempt == (tried if i in sent else tried + 1)
                if g.attempt != tried:
                    sent = set()  # the step again: every command of the earlier try is void
                continue
            attempt = g.attempt if rng.random() < 0.9 else max(0, g.attempt - 1)
            ok = g.command(i, g.step if rng.random() < 0.9 else g.step + 1, attempt) == ""
            if ok:
                assert i not in dead and i not in sent and attempt == g.attempt
                sent.add(i)
        assert (set(range(n)) - dead) <= sent | dead
        g.advance()
    assert g.step == steps


def test_after_the_last_step_the_world_waits_until_every_live_robot_has_left():
    g = LockStep(frozenset({0, 1, 2}), steps=1)
    for i in (0, 1, 2):
        g.alive(i)
    g.dead(2)  # died while running: retired, not waited for at the end
    g.command(0, 0, 1)
    g.command(1, 0, 1)
    g.advance()
    assert g.state == DONE and not g.left and g.waiting_for() == [0, 1]
    assert g.dead(0) is False  # leaving after the final tick is not a death
    assert g.retired == {2} and g.waiting_for() == [1] and not g.left
    assert g.alive(2) is False and g.waiting_for() == [1]  # a retired robot that wakes is still not waited for
    g.dead(1)
    assert g.left and g.waiting_for() == []
