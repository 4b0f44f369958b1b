"""The robots' side of the lock-step clock (protocol.io.lockstep.Clock), fed by a fake bus: no Zenoh."""

from __future__ import annotations

import asyncio

from protocol import codec
from protocol.io import lockstep
from protocol.messages import ClockTick


class QueueBus:
    """The two subscriptions a Clock makes, as plain queues the test fills."""

    def __init__(self) -> None:
        self.ticks: asyncio.Queue = asyncio.Queue()
        self.world: asyncio.Queue = asyncio.Queue()

    def subscribe(self, key: str) -> asyncio.Queue:
        return self.ticks

    def watch_liveliness(self, key: str) -> asyncio.Queue:
        return self.world


def tick(step: int, attempt: int = 0, final: bool = False) -> tuple[str, bytes]:
    return "clock", codec.encode(ClockTick(step=step, time_s=float(step), attempt=attempt, final=final))


async def _steps_seen(schedule) -> list[tuple[int, int]]:
    """Run a robot over the clock and return the tries it ran.

    ``schedule`` maps a try the robot runs to (ticks that arrive while it runs, ticks that arrive
    50 ms after it, the try it commands: the world's newer try when its reading was of that one).
    """
    bus = QueueBus()
    clock = lockstep.Clock(bus, "r", "robot 0")
    bus.ticks.put_nowait(tick(0))
    seen = []
    loop = asyncio.get_running_loop()
    async for t in clock:
        seen.append((t.step, t.attempt))
        now, later, commanded = schedule.get((t.step, t.attempt), ([], [], None))
        for a in now:
            bus.ticks.put_nowait(a)
        for a in later:
            loop.call_later(0.05, bus.ticks.put_nowait, a)
        await asyncio.sleep(0.01)  # the clock's reader takes what arrived
        clock.finish(*(commanded or (t.step, t.attempt)))
    assert clock.final_seen
    return seen


def test_a_try_done_before_its_tick_came_is_not_done_again():
    # At step 1 a robot elsewhere dies: this robot's reading is already of the new try (1, 1), it
    # commands that try, and the try's tick arrives only then; the world is at step 2 by the time
    # anyone could ask it for step 1 again.
    schedule = {(0, 0): ([tick(1)], [], None), (1, 0): ([tick(1, 1)], [tick(2)], (1, 1)),
                (2, 0): ([tick(3, final=True)], [], None)}
    assert asyncio.run(_steps_seen(schedule)) == [(0, 0), (1, 0), (2, 0)]


def test_a_try_not_done_is_still_ticked():
    # The robot commanded try 0 of step 1 only: the world's try 1 of step 1 must still be run.
    schedule = {(0, 0): ([tick(1)], [], None), (1, 0): ([tick(1, 1)], [], None),
                (1, 1): ([tick(2, final=True)], [], None)}
    assert asyncio.run(_steps_seen(schedule)) == [(0, 0), (1, 0), (1, 1)]
