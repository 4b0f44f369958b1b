"""The robot's shell against bad input (issue 28): readings that are not its own, and a core that raises.

A robot takes only a reading that is its own, of the step it asked for, with
every cell on its grid, whoever else answers on its sensor key; anything its
core raises on a message or a reading is logged (rate-limited) and the robot
goes on. The queries run over a real Zenoh router on a private unix socket,
in this process.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from types import SimpleNamespace

import numpy as np
import pytest

from agents.core import RobotCore
from agents.io.process import RobotTask
from protocol import codec, keys
from protocol.grid import FREE, GridGeometry
from protocol.io import lockstep
from protocol.io.ratelog import RateLimitedLog
from protocol.io.transport import REPLY_ENCODING, Bus, ZenohSettings, open_session, unix_endpoint
from protocol.messages import ClockTick, RobotState, SensorReading

RUN = "shell"
GEOMETRY = GridGeometry(1.0, (0.0, 0.0), (6, 10))


def _reading(robot: int = 0, step: int = 0, cells=None) -> SensorReading:
    cells = np.arange(GEOMETRY.size, dtype=np.int32) if cells is None else np.asarray(cells, dtype=np.int32)
    return SensorReading(step=step, robot=robot, pose_m=np.array([2.5, 3.5]), seen_cells=cells,
                         seen_states=np.full(cells.size, FREE, dtype=np.int8), detections_m=np.zeros((0, 2)),
                         radio_neighbours=np.zeros(0, np.int32), sensor_range_m=12.0,
                         retired=np.zeros(0, np.int32))


WORLD_READING = codec.encode(_reading())
ROGUE_READINGS = {  # what answers first on robot 0's sensor key, and what the robot must make of it
    "a cell off the grid": codec.encode(_reading(cells=[0, GEOMETRY.size])),
    "another robot's": codec.encode(_reading(robot=1)),
    "another step's": codec.encode(_reading(step=4)),
    "not a reading": b"\x93garbage",
}


async def _ask_with_a_rogue(endpoint: str, rogue: bytes | None, rogue_after_s: float = 0.0,
                            world_after_s: float = 0.0) -> tuple[SensorReading, float]:
    """Robot 0's reading of step 0 while a rogue queryable answers ``rogue`` (None: never) after
    ``rogue_after_s`` and the world answers after ``world_after_s``; and how long the query took [s]."""
    router = ZenohSettings(mode="router", listen=(endpoint,))
    client = ZenohSettings(mode="client", connect=(endpoint,))
    key = keys.sensor_key(RUN, 0)
    warm_up = [True]  # (until both are known here, both answer at once)

    def world(_key: str, _payload: bytes) -> tuple[bool, bytes]:
        if not warm_up[0]:
            time.sleep(world_after_s)
        return True, WORLD_READING

    def answer_rogue(query) -> None:
        if warm_up[0]:
            query.reply(query.key_expr, b"", encoding=REPLY_ENCODING)
        elif rogue is None:
            time.sleep(3.0)  # past the robot's query slice: it must not wait for this one
        else:
            time.sleep(rogue_after_s)
            query.reply(query.key_expr, rogue, encoding=REPLY_ENCODING)

    with open_session(router) as world_s, open_session(client) as rogue_s, open_session(client) as robot_s:
        loop = asyncio.get_running_loop()
        Bus(world_s, loop).serve(key, world)
        # Complete: under Zenoh's default query target it may be the only queryable asked (not here, where the
        # world is the router: Zenoh's default consolidation is what hid the world's reply).
        rogue_q = rogue_s.declare_queryable(key, answer_rogue, complete=True)
        bus = Bus(robot_s, loop)
        deadline = time.monotonic() + 10.0
        while len(list(bus.replies(key, b"", 0.5))) < 2:
            assert time.monotonic() < deadline, "the queryables never became known here"
        warm_up[0] = False
        clock = SimpleNamespace(world_alive=True)
        t0 = time.monotonic()
        reading, data, why = await lockstep.query_reading(bus, RUN, 0, 0, clock,
                                                          check=RobotCore(0, GEOMETRY).reading_problem)
        took = time.monotonic() - t0
        rogue_q.undeclare()
        assert why == "" and data == WORLD_READING
        return reading, took


@pytest.mark.process
@pytest.mark.parametrize("rogue", sorted(ROGUE_READINGS))
def test_a_robot_takes_the_worlds_reading_whatever_a_rogue_queryable_answers_first(tmp_path, rogue, caplog,
                                                                                    monkeypatch):
    monkeypatch.setattr(lockstep, "_dropped", RateLimitedLog(lockstep.log))  # (no line held back by another test)
    endpoint = unix_endpoint("router", str(tmp_path))
    reading, _ = asyncio.run(_ask_with_a_rogue(endpoint, ROGUE_READINGS[rogue], world_after_s=0.05))
    assert reading.robot == 0 and reading.step == 0 and reading.seen_cells.size == GEOMETRY.size
    assert "robot 0: dropped a sensor re" in caplog.text


@pytest.mark.process
def test_a_rogue_reply_after_the_worlds_does_not_replace_it(tmp_path):
    # Zenoh's default consolidation keeps one reply per key, the last when none is timestamped: the
    # rogue's, which then was the only reply the robot saw.
    endpoint = unix_endpoint("router", str(tmp_path))
    reading, _ = asyncio.run(_ask_with_a_rogue(endpoint, ROGUE_READINGS["a cell off the grid"], rogue_after_s=0.2))
    assert reading.seen_cells.size == GEOMETRY.size


@pytest.mark.process
def test_a_rogue_queryable_that_never_answers_does_not_hold_the_robot(tmp_path):
    reading, took = asyncio.run(_ask_with_a_rogue(unix_endpoint("router", str(tmp_path)), None))
    assert reading.robot == 0 and took < 0.9 * lockstep.QUERY_SLICE_S, took


class _Bus:
    """What a robot task puts, kept (no Zenoh)."""

    def __init__(self) -> None:
        self.sent: list = []
        self.loop = None

    def put(self, key: str, data: bytes) -> None:
        self.sent.append((key, data))


def _task() -> RobotTask:
    async def make() -> RobotTask:  # (made inside an event loop, as a robot process makes it)
        return RobotTask(RobotCore(0, GEOMETRY, team_size=2), _Bus(), RUN)

    return asyncio.run(make())


def _state(sender: int = 1, step: int = 0) -> RobotState:
    return RobotState(step=step, sender=sender, pose_m=np.array([7.5, 3.5]), nusc_U=0.0, beta_m=1.0, strategy=1,
                      sensor_range_m=12.0, neighbour_ids=np.zeros(0, np.int32), neighbour_poses_m=np.zeros((0, 2)),
                      neighbour_U=np.zeros(0), map_cells=np.zeros(0, np.int32), map_states=np.zeros(0, np.int8),
                      fov_cells=np.zeros(0, np.int32), measurements_m=np.zeros((0, 2)), map_digest=0,
                      field_node=-1, field_tree=np.zeros(0, np.uint8), field_m=np.zeros(0))


def test_a_message_the_core_raises_on_is_dropped_with_one_log_line_and_the_robot_goes_on(monkeypatch, caplog):
    task = _task()
    key, frame = keys.nbr_key(RUN, 0, 1, RobotState.KIND), codec.seal(codec.encode(_state()))
    calls = []

    def receive(msg):
        calls.append(msg)
        if len(calls) <= 100:
            raise IndexError("index 99999 is out of bounds")
        return []

    monkeypatch.setattr(task.core, "receive", receive)
    for _ in range(100):
        task.on_message(key, frame)  # nothing raises out of it
    for _ in range(100):
        task.on_message(key, b"\x00 not a sealed frame")
    assert task.bad_messages == 200
    assert caplog.text.count("the core raised IndexError") == 1 and caplog.text.count("dropped bad message") == 1
    task.on_message(key, frame)  # the core takes messages again: the robot went on
    assert len(calls) == 101 and task.bad_messages == 200


def test_a_reading_the_core_raises_on_is_dropped_and_asked_for_again(monkeypatch, caplog):
    task = _task()
    good = _reading()
    monkeypatch.setattr(lockstep, "QUERY_SLICE_S", 0.01)
    asked = []

    async def query_reading(bus, run_id, robot, step, clock, check=None):
        asked.append(step)
        assert check is not None and check(good) == "" and check(dataclasses.replace(good, robot=1))
        return good, b"", ""

    monkeypatch.setattr(lockstep, "query_reading", query_reading)
    real, fails = task.core.start_step, [1]

    def start_step(reading):
        if fails:
            fails.pop()
            raise RuntimeError("a bug deep in the core")
        return real(reading)

    monkeypatch.setattr(task.core, "start_step", start_step)
    tick = ClockTick(step=0, time_s=0.0)
    clock = SimpleNamespace(world_alive=True, latest=(0, 0), changed=asyncio.Event())

    async def run() -> bool | None:
        first = await task._try(tick, clock)
        assert first is None and task.bad_messages == 1 and task.core.cur is None
        return await task._try(tick, clock)  # asked again: a robot alone ends its step at once

    assert asyncio.run(run()) is True and asked == [0, 0]
    assert task.core.result.step == 0 and "dropped its reading of step 0: the core raised RuntimeError" in caplog.text
    assert [k.rsplit("/", 2)[-2] for k, _ in task.bus.sent] == ["est", "status", "cmd"]


def test_a_rate_limited_log_says_how_many_lines_it_held_back(monkeypatch, caplog):
    import logging

    from protocol.io import ratelog

    now = [100.0]
    monkeypatch.setattr(ratelog, "monotonic", lambda: now[0])
    out = RateLimitedLog(logging.getLogger("scout.test"), every_s=10.0)
    logged = [out("bad", "line %d", k) for k in range(5)] + [out("other", "other line")]
    now[0] += 10.0
    logged.append(out("bad", "line %d", 5))
    assert logged == [True, False, False, False, False, True, True]
    assert caplog.messages == ["line 0", "other line", "line 5 (and 4 more of these since the last such line)"]
    assert out.counts == {"bad": 6, "other": 1}


def test_the_wait_before_asking_again_follows_the_steps_that_needed_no_resend():
    """resend_wait_s: the base on a machine with no clean step yet; the median of the clean steps' wall
    durations; never below the base, never above four times it."""
    from agents.io.process import resend_wait_s

    assert resend_wait_s([], 0.5) == 0.5
    assert resend_wait_s([0.01, 0.02, 0.05], 0.5) == 0.5  # a fast machine: the base
    assert resend_wait_s([1.0, 3.0, 1.2, 0.9], 0.5) == pytest.approx((1.0 + 1.2) / 2)  # even count: mid-mean
    assert resend_wait_s([1.5, 9.0, 1.0], 0.5) == pytest.approx(1.5)  # one slow step does not set it
    assert resend_wait_s([30.0, 40.0, 50.0], 0.5) == 2.0  # at most 4x the base
    assert resend_wait_s([2.0, 2.0], 0.25) == 1.0  # (4 x 0.25 caps 2.0)


class _Clock:
    """The robot side's view of the world's clock (``lockstep.Clock``) without Zenoh: ``announce`` a try."""

    def __init__(self, latest) -> None:
        self.latest, self.world_alive = latest, True
        self._waiters: list = []

    def next_change(self):
        f = asyncio.get_running_loop().create_future()
        self._waiters.append(f)
        return f

    def announce(self, at) -> None:
        self.latest = at
        for f in self._waiters:
            f.done() or f.set_result(None)
        self._waiters = []


class _Robot:
    """A robot task of one process in step 3 (``RobotTask.step``): it reads the world's newest try, may
    need another robot's messages of that try, and commands it."""

    def __init__(self, name: str, world: dict, began: dict, progress: asyncio.Event, needs: str = "",
                 on_first_try=None) -> None:
        self.name, self.world, self.began, self.progress = name, world, began, progress
        self.needs, self.on_first_try, self.finished = needs, on_first_try, (-1, 0)

    async def step(self, tick, clock) -> bool:
        while True:
            at = self.world["try"]  # its reading: the world's try now (its tick may not have come yet)
            self.began.setdefault(at, set()).add(self.name)
            self.progress.set()
            if self.on_first_try is not None and at == (3, 0):
                self.on_first_try(clock)
                await asyncio.sleep(0)
                continue
            while self.needs and self.needs not in self.began[at]:  # it waits for that robot's messages
                self.progress.clear()
                await self.progress.wait()
            self.finished = at
            return True


def _step_3(*robots_of, clock_at=(3, 0)):
    """Step 3 of one process's robots (made by ``robots_of(world, began, progress)``) through
    ``step_together``; what each commanded last and who began each try."""
    from agents.io.process import step_together

    async def run():
        world, began, progress = {"try": clock_at}, {}, asyncio.Event()
        clock = _Clock(clock_at)
        robots = [make(world, began, progress) for make in robots_of]
        done = await asyncio.wait_for(step_together(robots, ClockTick(step=3, time_s=3.0), clock), 5.0)
        return done, {r.name: r.finished for r in robots}, began

    return asyncio.run(run())


def test_a_robot_that_commanded_a_try_takes_the_next_try_while_a_robot_of_its_process_is_still_in_the_step():
    """Robots A and B run in one process. A commands try 0 of step 3; B, still in it, learns that the world
    begins the step again (a robot of another process died) and in the new try waits for A's messages.
    A must take the new try without waiting for the process's next tick (the process takes that only
    once all its robots are done): otherwise B waits for ever (a stall seen at 200 robots)."""
    def begin_again(world):
        def on_first_try(clock):
            world["try"] = (3, 1)
            clock.announce((3, 1))
        return on_first_try

    done, finished, began = _step_3(lambda w, b, p: _Robot("A", w, b, p),
                                    lambda w, b, p: _Robot("B", w, b, p, needs="A", on_first_try=begin_again(w)))
    assert (done, finished) == (True, {"A": (3, 1), "B": (3, 1)})
    assert began == {(3, 0): {"A", "B"}, (3, 1): {"A", "B"}}


def test_a_robot_that_commanded_an_older_try_takes_the_one_another_robot_of_its_process_read_early():
    """B commands try 0 of step 3 (it needs nobody); A, in try 0, finds the world at try 1 (a death
    elsewhere) and commands it before try 1's tick reaches the process. B must take try 1 too, though the
    clock still says try 0: the world waits for B's command of try 1."""
    def begin_again_quietly(world):
        def on_first_try(clock):
            world["try"] = (3, 1)  # no tick yet
        return on_first_try

    done, finished, began = _step_3(lambda w, b, p: _Robot("B", w, b, p),
                                    lambda w, b, p: _Robot("A", w, b, p, on_first_try=begin_again_quietly(w)))
    assert (done, finished) == (True, {"A": (3, 1), "B": (3, 1)})
    assert began == {(3, 0): {"A", "B"}, (3, 1): {"A", "B"}}
