"""The robot side of the world's lock-step protocol, shared by every robot client.

:class:`Clock` collects the world's clock ticks (and notices the world's
death) in the background; robots iterate over the ticks in order (a tick
of a try the world has begun again is skipped, and so is the tick of a try
the process's robots have already commanded: see :meth:`Clock.finish`) and can ask, while a step
runs, whether the world has begun the step again (a robot died before it
commanded) or moved past it (then the world has retired them: it only
advances once every live robot has commanded). ``query_reading`` asks the world for a robot's sensor reading
of a step, as long as the world lives, and takes only a reading that is the
robot's own, of that step and passing the robot's checks (whoever else
answers on its sensor key). Used by the real robot process
(``agents.io.process``) and the scripted fleet (``world.io.scripted_fleet``).
No timeout here decides anything: a query that gets no answer is asked
again, a world that is gone ends the iteration.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Callable

from protocol import codec, keys
from protocol.errors import ProtocolError
from protocol.messages import ClockTick, ErrorReply, SensorQuery, SensorReading
from protocol.io.ratelog import RateLimitedLog
from protocol.io.transport import Bus

log = logging.getLogger("scout.lockstep")
_dropped = RateLimitedLog(log)  # the replies robots drop (bad bytes, another robot's reading, ...), by robot

#: Longest one sensor query blocks the event loop [s] before it is asked again (see ``query_reading``).
QUERY_SLICE_S = 1.0


class Clock:
    """The world's clock ticks, in order; iteration ends at the final tick or when the world is gone.

    Create it *before* declaring the robot's liveliness token: the world
    starts ticking as soon as it sees the token, and a tick published before
    the subscription exists would be missed.
    """

    def __init__(self, bus: Bus, run_id: str, who: str) -> None:
        self.who = who
        self.latest = (-1, 0)  # the newest (step, attempt) the world has announced
        self.finished = (-1, 0)  # the newest (step, attempt) every robot of this process has commanded
        self.world_alive = True
        self.final_seen = False  # the world's last tick arrived (else it vanished, or we were cut off)
        self._change_waiters: list[asyncio.Future] = []  # next_change() futures: done at the next tick or death
        self._ticks: asyncio.Queue = asyncio.Queue()
        self._raw = bus.subscribe(keys.clock_key(run_id))
        self._world = bus.watch_liveliness(keys.alive_key(run_id, "world", 0))
        self._tasks = [asyncio.ensure_future(self._read_ticks()), asyncio.ensure_future(self._watch_world())]

    async def _read_ticks(self) -> None:
        while True:
            _key, data = await self._raw.get()
            try:
                tick = codec.decode(data, ClockTick)
            except ProtocolError as e:
                log.warning("%s: bad clock tick: %s", self.who, e)
                continue
            self.latest = max(self.latest, (tick.step, tick.attempt))
            self._ticks.put_nowait(tick)
            self._changed()

    async def _watch_world(self) -> None:
        while True:
            _key, kind = await self._world.get()
            if kind == "delete":
                self.world_alive = False
                self._ticks.put_nowait(None)
                self._changed()
                return

    def _changed(self) -> None:
        waiters, self._change_waiters = self._change_waiters, []
        for f in waiters:
            if not f.done():
                f.set_result(None)

    def next_change(self) -> asyncio.Future:
        """A future that completes at the next tick or at the world's death.

        Made at once (unlike a task waiting on an event, which looks at the
        event only when it first runs, after another waiter may have cleared
        it), so a change that comes after the call is never missed. Cancel
        it to stop waiting.
        """
        if len(self._change_waiters) >= 64:  # (waits given up since the last tick)
            self._change_waiters = [f for f in self._change_waiters if not f.done()]
        f = asyncio.get_running_loop().create_future()
        self._change_waiters.append(f)
        return f

    def finish(self, step: int, attempt: int) -> None:
        """Every robot of this process has commanded try ``attempt`` of ``step``: skip its tick if it comes.

        A robot that asks for its reading after the world has begun a step
        again gets the reading of the new try, so it can finish that try
        before the try's own tick arrives; asking again on that tick would
        find the world already at the next step.
        """
        self.finished = max(self.finished, (step, attempt))

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()

    async def __aiter__(self) -> AsyncIterator[ClockTick]:
        try:
            while True:
                tick = await self._ticks.get()
                if tick is None:
                    log.warning("%s: the world's liveliness token vanished before its final tick (the world "
                                "died, or this process was cut off, e.g. frozen past the lease): stopping", self.who)
                    return
                if tick.final:
                    self.final_seen = True
                    return
                if (tick.step, tick.attempt) < self.latest:
                    continue  # a try of a step the world has already begun again (or moved past)
                if (tick.step, tick.attempt) <= self.finished:
                    continue  # a try this process has already done (its reading came before its tick)
                yield tick
        finally:
            self.close()


def reading_problem(reading: SensorReading, robot: int, step: int) -> str:
    """Why ``reading`` is not robot ``robot``'s reading of ``step`` (``""`` when it is).

    The world answers a query for the step it is at only, so a reading of
    another step, like one of another robot, did not come from it.
    """
    if reading.robot != robot:
        return f"it is robot {reading.robot}'s"
    if reading.step != step:
        return f"it is of step {reading.step}, not of step {step}"
    return ""


async def query_reading(bus: Bus, run_id: str, robot: int, step: int, clock: Clock,
                        check: Callable[[SensorReading], str] | None = None,
                        ) -> tuple[SensorReading | None, bytes, str]:
    """Robot ``robot``'s reading of ``step``, its encoded bytes and ``""``; or ``(None, b"", why)``.

    The query blocks the event loop while it waits (:meth:`Bus.replies`),
    so a world that is alive but slow to answer is asked again every
    :data:`QUERY_SLICE_S` at most (the loop runs in between: inboxes,
    liveliness), for as long as the world lives. ``why`` is the world's reason for refusing (for example: this
    robot has been retired), or says that the world is gone.

    Every reply is heard (:meth:`Bus.replies`: every queryable, none
    consolidated away) and the first reading that is
    this robot's, of ``step`` (:func:`reading_problem`) and passes ``check``
    (the robot's own: its cells inside its grid, ...) is the answer. A reply
    that fails is dropped with a log line (rate-limited) and the robot goes
    on: the world's reply may still come, or come to the next query.
    """
    key, query = keys.sensor_key(run_id, robot), codec.encode(SensorQuery(robot=robot, step=step))
    while True:
        if not clock.world_alive:
            return None, b"", "the world is gone"
        reasons = []
        for ok, data in bus.replies(key, query, QUERY_SLICE_S):
            try:
                msg = codec.decode(data, SensorReading if ok else ErrorReply)
            except ProtocolError as e:
                _dropped(f"bad sensor reply {robot}", "robot %d: dropped a sensor reply that does not decode: %s",
                         robot, e)
                continue
            if not ok:
                reasons.append(msg.reason)
                continue
            why = reading_problem(msg, robot, step) or (check(msg) if check is not None else "")
            if why:
                _dropped(f"foreign sensor reading {robot}", "robot %d: dropped a sensor reading of step %d: %s",
                         robot, step, why)
                continue
            return msg, data, ""
        if reasons:
            return None, b"", "; ".join(reasons)
        await asyncio.sleep(0.01)  # no good answer yet: the loop runs, then ask again
