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
class InMemoryRouter:
    """Delivers messages between cores; deaths at any moment of a step.

    ``on_delivery(router, count)`` (optional) is called after each delivered
    message, with the number delivered so far in this router's life: the
    in-memory engine's kills (``deploy.inmemory.InMemoryKills``) and the
    tests kill a robot there, in the middle of a step. The router then does what
    the world does (``world.io.process``): if the dead robot had not
    finished the step, the step is tried again without it, with the
    readings ``redo(dead)`` returns (the world's next attempt); if it had,
    the step stands and the caller retires it before the next step. What
    was still queued is delivered too (every core ignores a message of an
    abandoned try).
    """

    cores: dict[int, RobotCore]
    max_messages_per_step: int = 1_000_000
    on_delivery: object = None
    watch: object = None  # optional watch(sender, addressee, message), called for every message sent
    delivered: int = 0
    redone_steps: int = 0
    sent: dict[int, list[int]] = field(default_factory=dict)  # sender -> [messages, bytes] it sent, on the wire
    sent_by_kind: dict[str, list[int]] = field(default_factory=dict)  # message kind -> [messages, bytes] sent
    _queue: deque = field(default_factory=deque)  # (from, to, message, its bytes, decoded) still to deliver
    _died: list = field(default_factory=list)  # robots killed in this step before they finished it
    _finished_dead: dict = field(default_factory=dict)  # robots killed in this step after they finished it

    def kill(self, robot: int) -> None:
        """Robot ``robot`` dies now: it is gone, and what is addressed to it is lost."""
        core = self.cores.pop(robot, None)
        if core is None:
            return
        if core.result is None or core.result.step != core.cur.step:
            self._died.append(robot)
        else:  # its step stands: its result counts, as the world counts its command
            self._finished_dead[robot] = core.result

    def inject(self, to: int, data: bytes) -> list:
        """Hand raw bytes to a core as if they came off the wire (for fault injection)."""
        try:
            msg = codec.decode(data)
        except ProtocolError as e:
            msg = e
        return self._receive(to, msg)

    def _receive(self, to: int, msg) -> list:
        """A decoded message (or the ProtocolError its bytes gave) for core ``to``."""
        if isinstance(msg, ProtocolError):
            log.info("robot %d: dropped undecodable message: %s", to, msg)
            if to in self.cores:
                self.cores[to].record_rejection(f"undecodable: {msg}")
            return []
        return self.cores[to].receive(msg)

    def run_step(self, readings: dict[int, SensorReading], redo=None) -> dict[int, StepResult]:
        """Run one lock-step of every live core; returns each core's result.

        ``redo(dead)``: the readings of the step's next try without the
        robots ``dead`` (needed only when a robot dies during the step).
        """
        queue = self._queue
        self._finished_dead = {}
        while True:
            self._died = []
            for i in sorted(self.cores):
                if i in self.cores:  # (an on_delivery hook may have killed it)
                    self._post(i, self.cores[i].start_step(readings[i]))
            self._deliver(queue)
            if not self._died:
                break
            if redo is None:
                raise Deadlock(f"robots {self._died} died during the step and no redo was given")
            readings = redo(sorted(self._died))
            self.redone_steps += 1
        missing = [i for i in sorted(self.cores) if self.cores[i].result is None
                   or self.cores[i].result.step != readings[i].step]
        if missing:
            detail = {i: self.cores[i].waiting_for() for i in missing}
            raise Deadlock(f"robots {missing} did not finish step (waiting for: {detail})")
        results = {i: self.cores[i].result for i in self.cores} | self._finished_dead
        return {i: results[i] for i in sorted(results)}

    def _post(self, frm: int, out: list) -> None:
        """Queue what core ``frm`` sent, encoded now (as its process encodes it when it sends).

        A message sent to several links (one object, queued one after the
        other) is encoded and decoded once, as a process encodes it once:
        every addressee gets the same decoded, read-only message. An array
        in several of the batch's messages (the kept cells of every
        LinkUpdate) is encoded, and decoded, once (the codec's memos).
        """
        enc_memo: dict = {}
        dec_memo: dict = {}
        done: dict[int, tuple] = {}  # id(message) -> (its bytes, the decoded message or the ProtocolError)
        for to, msg in out:
            got = done.get(id(msg))
            if got is None:
                data = codec.encode(msg, enc_memo)
                try:
                    got = done[id(msg)] = (data, codec.decode(data, memo=dec_memo))
                except ProtocolError as e:
                    got = done[id(msg)] = (data, e)
            self._queue.append((frm, to, msg, *got))

    def _deliver(self, queue: deque) -> None:
        """Deliver until nothing is queued, or until a robot dies before it finished the step; each delivery
        counts its bytes."""
        count = 0
        while queue and not self._died:
            frm, to, msg, data, decoded = queue.popleft()
            count += 1
            if count > self.max_messages_per_step:
                raise Deadlock("message storm: more than max_messages_per_step in one step")
            counts = self.sent.setdefault(frm, [0, 0])
            counts[0] += 1
            counts[1] += len(data)
            counts = self.sent_by_kind.setdefault(msg.KIND, [0, 0])
            counts[0] += 1
            counts[1] += len(data)
            if self.watch is not None:
                self.watch(frm, to, msg)
            if to in self.cores:  # else the addressee is dead: the message is lost, as on a network
                self._post(to, self._receive(to, decoded))
            self.delivered += 1
            if self.on_delivery is not None:
                self.on_delivery(self, self.delivered)
