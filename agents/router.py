"""An in-memory router for robot cores: delivers each message only to its addressee.

The same :class:`~agents.core.RobotCore` runs here and in a Zenoh process.
Every message goes through the real codec (encode, then decode), so what a
core receives is exactly what it would get over the wire; a message that
does not decode is dropped with a logged reason, as the process shell does.
Delivery order is deterministic (first in, first out).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

from agents.core import RobotCore, StepResult
from protocol import codec
from protocol.errors import ProtocolError
from protocol.messages import SensorReading

log = logging.getLogger("scout.router")


class Deadlock(RuntimeError):
    """The fleet stopped making progress before every robot finished its step."""


@dataclass
class Delivery:
    step: int
    sender: int
    to: int
    kind: str
    nbytes: int


@dataclass
class InMemoryRouter:
    cores: dict[int, RobotCore]
    deliveries: list[Delivery] = field(default_factory=list)
    record: bool = True
    max_messages_per_step: int = 1_000_000

    def kill(self, robot: int) -> None:
        """Robot ``robot`` dies: it is gone, and its links learn it (as from liveliness)."""
        self.cores.pop(robot, None)
        for i in sorted(self.cores):
            self.cores[i].peer_lost(robot)

    def inject(self, to: int, data: bytes) -> list:
        """Hand raw bytes to a core as if they came off the wire (for fault injection)."""
        try:
            msg = codec.decode(data)
        except ProtocolError as e:
            log.info("robot %d: dropped undecodable message: %s", to, e)
            if to in self.cores:
                self.cores[to].rejected.append(f"undecodable: {e}")
            return []
        return self.cores[to].receive(msg)

    def run_step(self, readings: dict[int, SensorReading]) -> dict[int, StepResult]:
        """Run one lock-step of every live core; returns each core's result."""
        queue: deque = deque()
        for i in sorted(self.cores):
            for to, msg in self.cores[i].start_step(readings[i]):
                queue.append((i, to, msg))
        count = 0
        while queue:
            frm, to, msg = queue.popleft()
            count += 1
            if count > self.max_messages_per_step:
                raise Deadlock("message storm: more than max_messages_per_step in one step")
            data = codec.encode(msg)
            if self.record:
                self.deliveries.append(Delivery(getattr(msg, "step", -1), frm, to, type(msg).KIND, len(data)))
            if to not in self.cores:
                continue  # addressee is dead: the message is lost, as on a network
            for nxt_to, nxt in self.inject(to, data):
                queue.append((to, nxt_to, nxt))
        missing = [i for i in sorted(self.cores) if self.cores[i].result is None
                   or self.cores[i].result.step != readings[i].step]
        if missing:
            detail = {i: (self.cores[i].cur.phase if self.cores[i].cur else None) for i in missing}
            raise Deadlock(f"robots {missing} did not finish step (phase per robot: {detail})")
        return {i: self.cores[i].result for i in sorted(self.cores)}
