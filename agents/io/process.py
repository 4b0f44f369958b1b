"""Robot process: one or more :class:`RobotCore` tasks in one asyncio loop, over Zenoh.

A thin shell. Each robot task

- declares its liveliness token ``scout/<run>/alive/robot/<id>``;
- subscribes only to its own inbox ``scout/<run>/nbr/<id>/**``;
- on each clock tick queries its sensor reading, feeds it to the core, and
  publishes what the core sends on ``scout/<run>/nbr/<to>/<id>/<kind>``;
- feeds every inbox message to the core (a message that does not decode, or
  whose key does not match its content, is dropped with a logged reason);
- takes only a reading that is its own, of the step, with every cell on its
  grid (``lockstep.query_reading``, ``RobotCore.reading_problem``), whoever
  else answers on its sensor key;
- when the core finishes the step, publishes its target estimates, its
  status and then its motion command;
- on a tick that begins the same step again (a robot died before it
  commanded it), feeds the core that step's new reading: the core goes
  back to the state it began the step with, so what the dead robot had
  sent, and when each robot heard of the death, change nothing.

Bad input never kills a robot: what it drops (a bad message or reading, or
one the core raised on) costs one log line, rate-limited per reason
(``protocol.io.ratelog``), and the robot goes on.

Nothing here is decided by a clock. A step lasts until the core has
everything it needs; a linked robot is given up only when the world
retires it (its liveliness token vanished). Lost or corrupted neighbour messages are recovered: every
neighbour message travels sealed with a CRC-32 (``codec.seal``), and a
robot that makes no progress for a while sends a :class:`Resend` to each
robot it waits for (the while is :func:`resend_wait_s`: ``resend_after_s``,
or up to 4x longer where its recent steps took longer without any loss, so
that a slow machine is not taken for a lossy one; doubling while nothing
comes),
which sends again what it sent it in that step's try (duplicates are
ignored by the core; a robot that does not count the asker as a link
answers Unlink). Robots learn of deaths from the world only (the
``retired`` of their readings), never from each other's liveliness.
A robot whose world moves past its unfinished step, or refuses its reading,
has been retired (it was frozen past the lease): it stops, without
rejoining with stale state.

Several tasks in one process (``--agents-per-process``) use the same code
and the same Zenoh keys, so placement does not change what is computed.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

from agents.config import RobotConfig
from agents.core import RobotCore
from agents.geodesic import GraphCache
from protocol import codec, keys
from protocol.io import lockstep
from protocol.io import recording as rec_mod
from protocol.io.ratelog import RateLimitedLog
from protocol.errors import ProtocolError
from protocol.grid import GridGeometry
from protocol.faults import MessageFaults
from protocol.messages import ClockTick, Resend, WaitReport
from protocol.io.transport import Bus, ZenohSettings, open_session

log = logging.getLogger("scout.robot")


class Retired(Exception):
    """The world has moved on without this robot (it was frozen or too long gone): it must not rejoin."""


#: Steps without a resend whose wall durations set the wait before asking again (:func:`resend_wait_s`).
CLEAN_STEPS_KEPT = 16


def resend_wait_s(clean_steps_s, resend_after_s: float) -> float:
    """How long [s] a robot waits without progress before it asks its awaited links again.

    ``clean_steps_s``: the wall durations [s] of its recent steps that ended
    without a resend (all messages came by themselves). Their median,
    within ``[resend_after_s, 4 * resend_after_s]``: on a machine where a
    step takes seconds (200 robots on 2 cores) a link's message is seconds
    away without being lost, and asking for it again every half second
    would only add messages; the bound keeps a lost message's recovery
    within a few seconds. Steps that needed a resend are left out, so lost
    messages do not stretch the wait that recovers them.
    """
    if not clean_steps_s:
        return resend_after_s
    return min(max(statistics.median(clean_steps_s), resend_after_s), 4.0 * resend_after_s)


@dataclass
class RobotTask:
    core: RobotCore
    bus: Bus
    run_id: str
    rec: object | None = None
    log_every: int = 10
    faults: MessageFaults | None = None  # injected on the neighbour messages it sends
    resend_after_s: float = 0.5  # ask the awaited links again after this long without progress [s]
    messages_sent: int = 0
    bytes_sent: int = 0
    bad_messages: int = 0
    steps_done: int = 0
    resend_requests: int = 0  # Resend messages it sent (recovery of lost messages)
    resent: int = 0  # messages it sent again on request
    sent_by_kind: dict = field(default_factory=dict)  # message kind -> [frames, bytes] it put on neighbour keys

    def __post_init__(self) -> None:
        self.clean_steps_s: collections.deque = collections.deque(maxlen=CLEAN_STEPS_KEPT)
        # CPU time [s] of the main thread by part: core, decode, encode, put, publish, rerun.
        self.cpu_s: dict[str, float] = dict.fromkeys(("core", "decode", "encode", "put", "publish", "rerun"), 0.0)
        self.done = asyncio.Event()
        self.taken_in_at = 0.0  # time.monotonic() of the last message taken in (progress) [s]
        self.log = rec_mod.RobotLog(self.rec, self.core.geometry, self.id) if self.rec is not None else None
        self._last_step_done = -1
        self.finished = (-1, 0)  # the newest (step, attempt) this robot has commanded
        self._parsed: dict[str, keys.ParsedKey] = {}  # inbox keys seen (a few per link), parsed once
        # (step, attempt) -> {to: [(key, frame)]}: what it sent in its current step's try
        self._outbox: tuple[tuple[int, int], dict[int, list[tuple[str, bytes]]]] = ((-1, 0), {})
        self._dropped = RateLimitedLog(log)  # bad input it drops: one line per reason every few seconds
        self._ignored = RateLimitedLog(log, level=logging.INFO)  # messages the core ignores (RobotCore.rejected)

    @property
    def id(self) -> int:
        return self.core.id

    def _wire(self, key: str, frame: bytes) -> None:
        """Put one frame on a neighbour key, counted (the counters are what goes on the wire)."""
        self.bus.put(key, frame)
        self.messages_sent += 1
        self.bytes_sent += len(frame)
        counts = self.sent_by_kind.setdefault(key.rpartition("/")[2], [0, 0])
        counts[0] += 1
        counts[1] += len(frame)

    def _put(self, key: str, frame: bytes) -> None:
        """Send a neighbour frame through the injected message faults, if any."""
        if self.faults is None or not self.faults.active:
            self._wire(key, frame)
            return
        for delay_s, data in self.faults.apply(frame):
            if delay_s:
                self.bus.loop.call_later(delay_s, self._wire, key, data)
            else:
                self._wire(key, data)

    def send(self, out) -> None:
        encoded: dict[int, bytes] = {}  # a message sent to several links is encoded once
        memo: dict = {}  # and an array in several messages (codec.encode)
        cur = self.core.cur
        step, epoch = (cur.step, (cur.step, cur.attempt)) if cur is not None else (-1, (-1, 0))
        if self._outbox[0] != epoch:
            self._outbox = (epoch, {})
        box = self._outbox[1]
        for to, msg in out:
            t = time.thread_time()
            data = encoded.get(id(msg))
            if data is None:
                data = encoded[id(msg)] = codec.seal(codec.encode(msg, memo))
            t2 = time.thread_time()
            key = keys.nbr_key(self.run_id, to, self.id, type(msg).KIND)
            self._put(key, data)
            if getattr(msg, "step", None) in (step, step + 1):  # (a Checkpoint is for the next step)
                box.setdefault(to, []).append((key, data))
            self.cpu_s["encode"] += t2 - t
            self.cpu_s["put"] += time.thread_time() - t2
        self._check_done()

    def _check_done(self) -> None:
        r = self.core.result
        if r is not None and not self.done.is_set() and self.core.cur is not None and r.step == self.core.cur.step:
            self.done.set()

    def on_message(self, key: str, frame: bytes) -> None:
        t0 = time.thread_time()
        try:
            k = self._parsed.get(key)
            if k is None:
                k = keys.parse_key(key)
                if len(self._parsed) >= 4096:
                    self._parsed.clear()
                self._parsed[key] = k
            msg = codec.decode(codec.unseal(frame))
            if k.to != self.id or getattr(msg, "sender", None) != k.frm or type(msg).KIND != k.kind:
                raise ProtocolError(f"key {key} does not match the message it carries", "key")
        except ProtocolError as e:
            self.bad_messages += 1
            self._dropped("bad message", "robot %d: dropped bad message on %s: %s", self.id, key, e)
            return
        t = time.thread_time()
        self.cpu_s["decode"] += t - t0
        try:
            if isinstance(msg, Resend):
                self._resend(msg)
                return
            rejections = self.core.rejections
            out = self.core.receive(msg)
            if self.core.rejections != rejections:  # ignored, with its reason: one line per kind of message
                self._ignored(type(msg).KIND, "%s", self.core.rejected[-1])
        except Exception as e:  # a peer's message must never kill the robot
            self.bad_messages += 1
            self._dropped("message the core refused", "robot %d: dropped %s from %d: the core raised %s: %s",
                          self.id, type(msg).KIND, k.frm, type(e).__name__, e, exc_info=True)
            return
        self.cpu_s["core"] += time.thread_time() - t
        self.taken_in_at = time.monotonic()
        self.send(out)

    def _resend(self, req: Resend) -> None:
        """Send robot ``req.sender`` again what it was sent in step ``req.step``'s try ``req.attempt``."""
        epoch, box = self._outbox
        if (req.step, req.attempt) != epoch:
            return
        frames = box.get(req.sender, [])
        if not frames:  # nothing sent to it: it counts us as a link and we do not (its state was lost)
            self.send(self.core.not_linked(req.sender, req.step))
        for key, data in frames:
            self._put(key, data)
            self.resent += 1

    def _ask_again(self, step: int, attempt: int) -> str:
        """Ask every robot this one waits for to send again; what it waits for, as text."""
        waiting = self.core.waiting_for()
        data = codec.seal(codec.encode(Resend(step=step, sender=self.id, attempt=attempt)))
        for j in sorted({j for j, _kind in waiting}):
            self._wire(keys.nbr_key(self.run_id, j, self.id, Resend.KIND), data)
            self.resend_requests += 1
        return ", ".join(f"{kind} from {j}" for j, kind in waiting) or "nothing (step not begun)"

    async def step(self, tick: ClockTick, clock: lockstep.Clock) -> bool:
        """Run step ``tick.step`` to the end, however long it takes; False if the world is gone.

        When the world begins the step again (a robot died before it
        commanded), the robot begins the new try at once, with a new reading,
        without waiting for that try's tick: another robot of this process may
        have read the new try already and be waiting for this one's messages,
        while the process takes its next tick only once all its robots are
        done. Raises :class:`Retired` when the world refuses this robot or
        moves past the step before it is done (it only does that for a robot
        it has retired). While the step waits, the robots awaited are asked
        again every ``resend_after_s`` and a :class:`WaitReport` is published.
        """
        while True:
            finished = await self._try(tick, clock)
            if finished is not None:
                return finished

    async def _try(self, tick: ClockTick, clock: lockstep.Clock) -> bool | None:
        """One try of step ``tick.step`` (the world's current one); None if the world began the step again, or
        if the core could not take the reading (the step is then asked for again)."""
        reading, _, refused = await lockstep.query_reading(self.bus, self.run_id, self.id, tick.step, clock,
                                                           check=self.core.reading_problem)
        if reading is None:
            if not clock.world_alive:
                return False
            raise Retired(f"robot {self.id}: the world refused its reading of step {tick.step}: {refused}")
        cur = self.core.cur
        if cur is not None and cur.step == reading.step and reading.attempt <= cur.attempt:
            return True  # this try is done already (the world's reading is of it)
        if self.id in reading.retired.tolist():
            raise Retired(f"robot {self.id}: the world has retired it (step {tick.step})")
        if not await self._start(reading):
            return None
        ended = await self._wait_for_end(tick, clock, reading)
        if ended is not True:
            return ended
        r = self.core.result
        t = time.thread_time()
        self._publish(r, reading.attempt)
        t2 = time.thread_time()
        self.cpu_s["publish"] += t2 - t
        if self.log is not None:
            heavy = r.step % self.log_every == 0
            self.log.add(self.core.pose_m, r, tick.time_s, rec_mod.robot_layers(self.core) if heavy else None)
            if heavy:  # the steps so far
                self.log.flush()
        self.cpu_s["rerun"] += time.thread_time() - t2
        return True

    async def _start(self, reading) -> bool:
        """Begin the step of ``reading`` in the core and send what it sends; False (after a pause) if the core
        raised on the reading (it is then back where it was, ``RobotCore.start_step``)."""
        self.done.clear()
        t = time.thread_time()
        try:
            out = self.core.start_step(reading)
        except Exception as e:  # the core is back where it was (start_step): ask again, after a pause
            self.bad_messages += 1
            self._dropped("reading the core refused", "robot %d: dropped its reading of step %d: the core raised "
                          "%s: %s", self.id, reading.step, type(e).__name__, e, exc_info=True)
            await asyncio.sleep(lockstep.QUERY_SLICE_S)
            return False
        self.cpu_s["core"] += time.thread_time() - t
        self.send(out)
        return True

    async def _wait_for_end(self, tick: ClockTick, clock: lockstep.Clock, reading) -> bool | None:
        """Wait until the core has finished the try of ``reading`` (True), asking the robots it waits for
        again while nothing comes; False if the world is gone, None if it begins the step again."""
        waited_s = 0.0
        report_s = 5.0
        first_s = resend_wait_s(self.clean_steps_s, self.resend_after_s)
        quiet_s = first_s  # doubles while nothing comes (up to 8x), back after any progress
        began = since = time.monotonic()  # the last progress [s]: a message taken in, the clock, the step's start
        asked = False
        while not self.done.is_set():
            if clock.latest[0] > tick.step:
                raise Retired(f"robot {self.id}: the world is at step {clock.latest[0]} while it is in step "
                              f"{tick.step}: it was retired")
            if clock.latest > (reading.step, reading.attempt):
                return None  # the world begins this step again
            if not clock.world_alive:
                return False
            # Woken by the step's end or the clock, and at least every resend_after_s to look for progress:
            # messages that do not end the step are taken in by the inbox's callback without waking this
            # loop. It asks again once quiet_s has passed since the last progress, as if every message had
            # woken it (to within the scheduler's delay).
            waits = [asyncio.ensure_future(self.done.wait()), clock.next_change()]
            timeout_s = min(self.resend_after_s, max(0.0, since + quiet_s - time.monotonic()))
            done, pending = await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
            for w in pending:
                w.cancel()
            if done:
                since, quiet_s = time.monotonic(), first_s
            elif self.taken_in_at > since:
                since, quiet_s = self.taken_in_at, first_s
            if done or time.monotonic() - since < quiet_s:
                continue
            # No progress for quiet_s: ask again (recovery, never a decision).
            since = time.monotonic()
            waited_s += quiet_s
            quiet_s = min(2 * quiet_s, 8 * first_s)
            asked = True
            what = self._ask_again(tick.step, reading.attempt)
            if waited_s >= report_s:
                report_s *= 2
                log.info("robot %d: step %d waits for %s (%.0f s)", self.id, tick.step, what, waited_s)
                self.bus.put(keys.wait_key(self.run_id, "robot", self.id), codec.encode(
                    WaitReport(step=tick.step, role="robot", id=self.id,
                               waiting_for=f"{what[:3900]} (waited {waited_s:.0f} s)")))
        if not asked:
            self.clean_steps_s.append(time.monotonic() - began)
        return True

    def _publish(self, r, attempt: int) -> None:
        """Publish the finished step's result ``r`` (estimates, status, then the command) and count the step."""
        self.bus.put(keys.est_key(self.run_id, self.id), codec.encode(r.estimates))
        status = self.core.status(self.messages_sent, self.bytes_sent)
        self.bus.put(keys.status_key(self.run_id, self.id), codec.encode(status))
        self.bus.put(keys.cmd_key(self.run_id, self.id), codec.encode(r.command))
        self.finished = (r.step, attempt)
        if r.step != self._last_step_done:  # (a step tried again counts once)
            self.steps_done += 1
            self._last_step_done = r.step


async def step_together(tasks: list[RobotTask], tick: ClockTick, clock: lockstep.Clock) -> bool:
    """Run step ``tick.step`` in every robot task of one process until all have commanded its newest try;
    False if the world is gone.

    The newest try is the latest the clock has announced of the step, or
    one a robot of the process has commanded already (a robot that asks
    for its reading after the world began the step again reads the new
    try before its tick arrives). A robot that has commanded an older try
    takes the newest at once: a robot of the process still in the step may
    be linked to it and wait for its messages of that try, while the
    process takes its next tick only once all its robots are done. The
    decision is taken here, for all of them at once, each time a robot
    ends a try or the clock changes. A robot that raises (``Retired``) stops
    the others.
    """
    running: dict[asyncio.Future, RobotTask] = {}
    try:
        while True:
            tries = [(tick.step, tick.attempt)] + [t.finished for t in tasks if t.finished[0] == tick.step]
            if clock.latest[0] == tick.step:
                tries.append(clock.latest)
            newest = max(tries)
            busy = {id(t) for t in running.values()}
            for t in tasks:
                if t.finished < newest and id(t) not in busy:
                    running[asyncio.ensure_future(t.step(tick, clock))] = t
            if not running:
                return True
            change = clock.next_change()
            done, _ = await asyncio.wait([*running, change], return_when=asyncio.FIRST_COMPLETED)
            change.cancel()
            for fut in [f for f in done if f in running]:
                del running[fut]
                if not fut.result():  # (a robot that raised raises here)
                    return False
    finally:
        for fut in running:
            fut.cancel()


async def run_robots(run_id: str, ids: list[int], geometry: GridGeometry, config: RobotConfig,
                     zenoh_settings: ZenohSettings, rrd_path: str | None = None,
                     connect_url: str | None = None, recording_id: str | None = None, log_every: int = 10,
                     stats_dir: str | None = None, faults: MessageFaults | None = None,
                     fault_seed: int = 0, team_size: int | None = None) -> dict[int, int]:
    """Run robot tasks ``ids`` until the world's final tick, the world's death or retirement; steps per robot.

    ``team_size``: the run's robots are ``0 .. team_size - 1`` (the scenario's robot count); the robots
    link only to those (``RobotCore``). None: any id.
    """
    startup_cpu_s = time.process_time()  # interpreter and imports, before any robot work
    rec = None
    if rrd_path or connect_url:
        rec = rec_mod.open_recording(recording_id or run_id, rrd_path, connect_url)
    tasks: dict[int, RobotTask] = {}
    retired = ""
    try:
        with open_session(zenoh_settings) as session:
            loop = asyncio.get_running_loop()
            bus = Bus(session, loop)
            clock = lockstep.Clock(bus, run_id, f"robots {ids}")  # before the tokens: no tick is missed
            graphs = GraphCache()  # the robots of this process share graphs and fields (a memo)
            for i in ids:
                mf = faults.seeded(fault_seed, i) if faults is not None else None
                task = RobotTask(RobotCore(i, geometry, config, graphs, team_size), bus, run_id, rec, log_every,
                                 faults=mf)
                tasks[i] = task
                bus.subscribe_handler(keys.nbr_inbox(run_id, i), task.on_message)
            for i in ids:
                bus.declare_token(keys.alive_key(run_id, "robot", i))
            try:
                async for tick in clock:
                    if not await step_together(list(tasks.values()), tick, clock):
                        break
                    clock.finish(*min(t.finished for t in tasks.values()))
            except Retired as e:
                retired = str(e)
                log.warning("%s: stopping without rejoining", e)
            else:
                if not clock.final_seen:
                    retired = "the world vanished before its final tick (or this process was cut off from it)"
            finally:
                clock.close()
    finally:
        if rec is not None:
            for t in tasks.values():
                try:
                    t.log.flush(rec_mod.robot_layers(t.core))  # the last steps, and the layers of the last
                except Exception:  # never lose the rest of the recording over the last few rows
                    log.exception("robot %d: could not log its last steps", t.id)
            rec_mod.close_recording(rec)
        if stats_dir:
            _write_stats(stats_dir, tasks, startup_cpu_s, retired)
    return {i: t.steps_done for i, t in tasks.items()}


def _write_stats(stats_dir: str, tasks: dict[int, RobotTask], startup_cpu_s: float, retired: str) -> None:
    """Write each robot's counters to ``<stats_dir>/robot-<id>.json``."""
    for i, t in tasks.items():
        stats = dict(robot=i, steps=t.steps_done, messages_sent=t.messages_sent, bytes_sent=t.bytes_sent,
                     sent_by_kind={k: list(v) for k, v in sorted(t.sent_by_kind.items())},
                     cpu_s={k: round(v, 3) for k, v in t.cpu_s.items()},
                     process_cpu_s=round(time.process_time(), 3),
                     main_thread_cpu_s=round(time.thread_time(), 3), startup_cpu_s=round(startup_cpu_s, 3),
                     robots_in_process=len(tasks),
                     bad_messages=t.bad_messages, rejected=t.core.rejections,
                     resend_requests=t.resend_requests, resent=t.resent,
                     fields_adopted=t.core.fields_adopted,
                     faults=dict(t.faults.counts) if t.faults is not None else {},
                     retired=retired)
        (Path(stats_dir) / f"robot-{i}.json").write_text(json.dumps(stats))

