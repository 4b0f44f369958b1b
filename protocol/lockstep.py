"""The robot side of the world's lock-step protocol, shared by every robot client.

:class:`Clock` yields the world's clock ticks until its final tick or until
the world's liveliness token vanishes; ``query_reading`` asks the world for a
robot's sensor reading of a step. Used by the real robot process
(``agents.process``) and the scripted fleet (``world.scripted_fleet``).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator

from protocol import codec, keys
from protocol.errors import ProtocolError
from protocol.messages import ClockTick, ErrorReply, SensorQuery, SensorReading
from protocol.transport import Bus

log = logging.getLogger("scout.lockstep")

#: Longest the event loop is blocked by one sensor query [s] (see ``query_reading``).
QUERY_SLICE_S = 1.0


async def until_deleted(queue: asyncio.Queue) -> None:
    """Return when a liveliness queue reports a deletion."""
    while True:
        _key, kind = await queue.get()
        if kind == "delete":
            return


class Clock:
    """The world's clock ticks, in order; iteration ends at the final tick or when the world is gone.

    Create it *before* declaring the robot's liveliness token: the world
    starts ticking as soon as it sees the token, and a tick published before
    the subscription exists would be missed.
    """

    def __init__(self, bus: Bus, run_id: str, who: str) -> None:
        self.who = who
        self._queue = bus.subscribe(keys.clock_key(run_id))
        self._world = bus.watch_liveliness(keys.alive_key(run_id, "world", 0))

    async def __aiter__(self) -> AsyncIterator[ClockTick]:
        world_gone = asyncio.ensure_future(until_deleted(self._world))
        try:
            while True:
                nxt = asyncio.ensure_future(self._queue.get())
                done, _ = await asyncio.wait({nxt, world_gone}, return_when=asyncio.FIRST_COMPLETED)
                if world_gone in done:
                    nxt.cancel()
                    log.info("%s: the world is gone, stopping", self.who)
                    return
                _key, data = nxt.result()
                try:
                    tick = codec.decode(data, ClockTick)
                except ProtocolError as e:
                    log.warning("%s: bad clock tick: %s", self.who, e)
                    continue
                if tick.final:
                    return
                yield tick
        finally:
            world_gone.cancel()


async def query_reading(bus: Bus, run_id: str, robot: int, step: int,
                        timeout_s: float) -> tuple[SensorReading | None, bytes]:
    """Robot ``robot``'s reading of ``step`` and its encoded bytes; ``(None, b"")`` if refused or bad.

    :meth:`Bus.get` blocks the event loop while it waits, so a world that is
    alive but silent is asked again every :data:`QUERY_SLICE_S` at most (the
    loop runs in between: inboxes, liveliness) until ``timeout_s`` is spent.
    """
    deadline = time.monotonic() + timeout_s
    key, query = keys.sensor_key(run_id, robot), codec.encode(SensorQuery(robot=robot, step=step))
    while True:
        replies = await bus.get(key, query, max(0.001, min(QUERY_SLICE_S, deadline - time.monotonic())))
        if replies or time.monotonic() >= deadline:
            break
        await asyncio.sleep(0)
    for ok, data in replies:
        try:
            msg = codec.decode(data, SensorReading if ok else ErrorReply)
        except ProtocolError as e:
            log.warning("robot %d: bad sensor reply: %s", robot, e)
            continue
        if ok:
            return msg, data
        log.warning("robot %d: the world refused the query: %s", robot, msg.reason)
    return None, b""
