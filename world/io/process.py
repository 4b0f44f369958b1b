"""The world process: serves sensor readings over Zenoh and advances lock-step time.

A thin asyncio shell around :class:`world.sim.World` and the lock-step
rules of :class:`world.lockstep.LockStep`:

1. Wait until every expected robot's liveliness token is present (a robot
   whose token vanished is retired; nothing is decided by a timeout) and,
   with a ``supervisor_pid``, the supervisor's token too: the supervisor
   declares it after its subscriptions, so it sees every step from step 0.
   When a robot's process exits, the supervisor declares an ``exited``
   token for the robot, and the world retires it as if its own token had
   vanished: a robot process killed before it could declare its token is
   retired before step 0, and the fleet starts without it.
2. For each step: the readings are ready, a :class:`ClockTick` is
   published; each robot queries its :class:`SensorReading` on its sensor
   key and answers with a :class:`MotionCommand` on its command key. When
   every live robot has commanded (a robot is dead only when its token
   vanishes: it is retired for good), the world moves robots and targets
   and publishes :class:`GroundTruth`. A robot that dies before it
   commanded the step makes the world tick the same step again, with the
   next ``attempt`` and without it: every robot restarts the step from its
   state at the step's start, so the outcome does not depend on how far
   the dead robot got. A robot that dies after its command is retired at
   the end of the step: its command is applied and the next step starts
   without it, just as a step tried again without it would be. With a
   supervisor, a step in which it carries out process faults (kill,
   freeze; ``fault_steps``, from the scenario) ends only once its
   :class:`FaultsDone` has come: a fault drawn inside a step acts inside
   it, however late a busy supervisor sees the step begin.
3. After the last step a final tick (``final=True``) is published, and
   the world waits until every live robot has left (its token vanished)
   before it goes: Zenoh does not order the world's own token vanishing
   after its last tick, so a robot could otherwise see the world die
   before its final tick arrives. With a supervisor it also waits
   until the supervisor has left: the world is the router of a local run,
   and the robots' last estimates may still be on their way through it.

While a step waits, the world publishes a :class:`WaitReport` naming the
robots (or the supervisor) it waits for every ``report_every_s`` (for the supervisor's
watchdog; the report never changes what the step contains).

A malformed query or command never stops the world: it is logged and
answered with an :class:`ErrorReply` (queries) or dropped (commands). The
robots of the run are ``0 .. expected_robots - 1``: a liveliness token, a
command or a sensor query of any other robot id (a process that speaks for a
robot nobody runs) is ignored, never waited for (a query gets an
:class:`ErrorReply`). Each kind of bad input costs one log line every few
seconds at most (``protocol.io.ratelog``), however much of it comes.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from dataclasses import dataclass, field

import numpy as np

from protocol import codec, keys
from protocol.io import recording
from protocol.io.ratelog import RateLimitedLog
from protocol.errors import ProtocolError, ScoutError
from protocol.messages import ClockTick, ErrorReply, FaultsDone, MotionCommand, SensorQuery, WaitReport
from protocol.io.transport import Bus, ZenohSettings, open_session, pump
from world.lockstep import RUNNING, STARTING, LockStep
from world.sim import World

log = logging.getLogger("scout.world")



def _process_exists(pid: int) -> bool:
    """Whether process ``pid`` still exists (the supervisor need not be this process's parent: a zygote forks it)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

@dataclass(frozen=True)
class WorldRunSettings:
    """How the world process runs (not what it simulates)."""

    run_id: str
    steps: int  # number of lock-steps to simulate
    expected_robots: int  # robots 0..n-1 the world waits for at start-up
    report_every_s: float = 5.0  # while a step waits, publish a WaitReport this often [s] (never decides)
    # With a supervisor (its pid), start only once it is live and go only once it has left; if that process
    # is gone before its token appears, the world gives up. None: no supervisor.
    supervisor_pid: int | None = None
    # Steps with process faults the supervisor carries out (kill, freeze; from the scenario): with a
    # supervisor, such a step ends only once its FaultsDone has come (or the supervisor is gone).
    fault_steps: frozenset[int] = frozenset()


@dataclass
class StepStats:
    steps_done: int = 0
    wall_s: float = 0.0
    bad_messages: int = 0
    retired: list = field(default_factory=list)  # (robot, step) in the order they died
    redone_steps: int = 0  # steps tried again because a robot died before it commanded them
    strangers: int = 0  # tokens, commands and queries of robot ids that are not robots of the run


class WorldServer:
    """Owns a :class:`World` and talks to the robots through a :class:`Bus`."""

    def __init__(self, world: World, run: WorldRunSettings, bus: Bus, rec=None) -> None:
        self.world = world
        self.rec = rec
        self.run = run
        self.bus = bus
        self.gate = LockStep(frozenset(range(run.expected_robots)), run.steps)
        self.commands: dict[int, np.ndarray] = {}
        self.stats = StepStats()
        self._served: tuple[int, dict[int, bytes]] = (-1, {})  # (step, encoded readings)
        self._changed = asyncio.Event()
        self.supervisor = "absent"  # its liveliness token: "absent" (never seen), "live" (present) or "gone"
        self.faults_done: set[int] = set()  # steps whose process faults the supervisor has carried out
        self._dropped = RateLimitedLog(log)  # bad input: one line per kind every few seconds

    def of_run(self, robot: int) -> bool:
        """Whether ``robot`` is a robot of the run (``0 .. expected_robots - 1``)."""
        return 0 <= robot < self.run.expected_robots

    # Runs on a zenoh thread: must only read prepared data.
    def answer_sensor_query(self, key: str, payload: bytes) -> tuple[bool, bytes]:
        try:
            q = codec.decode(payload, SensorQuery)
            k = keys.parse_key(key)
            if k.robot != q.robot:
                raise ProtocolError(f"query for robot {q.robot} on the key of robot {k.robot}", "robot")
            if not self.of_run(q.robot):
                self.stats.strangers += 1
                raise ProtocolError(f"robot {q.robot} is not a robot of this run", "robot")
            step, replies = self._served
            data = replies.get(q.robot)
            if data is None:
                raise ProtocolError(f"robot {q.robot} is not a live robot of this world", "robot")
            if q.step != step:
                raise ProtocolError(f"step {q.step} is not the current step {step}", "step")
            return True, data
        except ScoutError as e:
            self._dropped("bad sensor query", "bad sensor query on %s: %s", key, e)
            self.stats.bad_messages += 1
            return False, codec.encode(ErrorReply(reason=str(e)[:4096]))

    def on_command(self, key: str, payload: bytes) -> None:
        try:
            cmd = codec.decode(payload, MotionCommand)
            k = keys.parse_key(key)
            if k.robot != cmd.robot:
                raise ProtocolError(f"command of robot {cmd.robot} on the key of robot {k.robot}", "robot")
            if not self.of_run(cmd.robot):
                self.stats.strangers += 1
                raise ProtocolError(f"robot {cmd.robot} is not a robot of this run", "robot")
            if cmd.step == self.gate.step and cmd.attempt < self.gate.attempt:
                log.info("ignored robot %d's command of attempt %d of step %d: the step is being tried again",
                         cmd.robot, cmd.attempt, cmd.step)
                return
            refused = self.gate.command(cmd.robot, cmd.step, cmd.attempt)
            if refused:
                raise ProtocolError(refused, "step")
            self.commands[cmd.robot] = np.asarray(cmd.waypoint_m, dtype=float)
            self._changed.set()
        except ScoutError as e:
            self._dropped("bad command", "dropped bad command on %s: %s", key, e)
            self.stats.bad_messages += 1
            return
        try:  # only saves time (advance works it out anyway): never let it drop the command
            self.world.prepare(cmd.robot, self.commands[cmd.robot])  # while the others still compute
        except Exception:
            log.exception("could not prepare the move of robot %d (advance will)", cmd.robot)

    def on_liveliness(self, key: str, kind: str) -> None:
        try:
            k = keys.parse_key(key)
        except ProtocolError as e:
            self._dropped("bad liveliness key", "ignored liveliness key %s: %s", key, e)
            return
        if not self.of_run(k.id):  # nobody runs it: never waited for, never retired
            self.stats.strangers += 1
            self._dropped("stranger's token", "ignored the liveliness token %s (%s): robot %d is not a robot of "
                          "this run", key, kind, k.id)
            return
        # A robot's own token vanished, or the supervisor's ``exited`` token for it appeared (its process
        # has exited: the only word of a robot killed before it declared its token).
        gone = kind == "put" if k.role == "exited" else kind != "put"
        if k.role == "robot" and kind == "put":
            if not self.gate.alive(k.id) and k.id in self.gate.retired:
                log.warning("robot %d is back after it was retired: ignored (it must not rejoin)", k.id)
        elif gone and self.gate.dead(k.id):
            redo = self.gate.attempt != self.world.attempt
            log.warning("robot %d died at step %d: the world carries on without it%s", k.id, self.world.step,
                        " (the step is tried again without it)" if redo else "")
            self.stats.retired.append((k.id, self.world.step))
            # After its command the step stands with it (its move too), and it is retired from the next.
            self.world.retire(k.id, after_step=not redo and k.id in self.commands)
            if redo:
                self.commands.pop(k.id, None)
            while self.world.attempt < self.gate.attempt:
                self.world.redo_step()
            self._prepare_replies()
        self._changed.set()

    def on_faults_done(self, key: str, payload: bytes) -> None:
        try:
            done = codec.decode(payload, FaultsDone)
        except ScoutError as e:
            self._dropped("bad message", "dropped bad message on %s: %s", key, e)
            self.stats.bad_messages += 1
            return
        self.faults_done.add(done.step)
        self._changed.set()

    def _faults_carried_out(self, step: int) -> bool:
        """Whether step ``step`` may end as far as the supervisor's process faults go."""
        return (self.run.supervisor_pid is None or step not in self.run.fault_steps or step in self.faults_done
                or self.supervisor == "gone")

    def on_supervisor_liveliness(self, key: str, kind: str) -> None:
        """The supervisor's token: the world goes at the end only while it is absent (a token that vanished
        when a starved router let its lease run out, and came back, still counts)."""
        if kind == "put":
            if self.supervisor == "gone":
                log.warning("the supervisor's token is back (its lease had run out)")
            self.supervisor = "live"
        else:
            self.supervisor = "gone"
        self._changed.set()

    @property
    def _supervisor_absent(self) -> bool:
        return self.run.supervisor_pid is not None and self.supervisor == "absent"

    @property
    def _supervisor_left(self) -> bool:
        return self.run.supervisor_pid is None or self.supervisor == "gone"

    def _waiting_for(self) -> str:
        """What the world waits for now, in words (for its wait reports)."""
        parts = ["the supervisor to come alive"] if self._supervisor_absent else []
        what = self.gate.waiting_for()
        if what and not (self.gate.state == RUNNING and self._supervisor_absent):  # step 0 not yet ticked
            verb = {STARTING: "to come alive", RUNNING: "to command"}.get(self.gate.state, "to leave")
            parts.append(f"robots {what} {verb}")
        if self.gate.state == RUNNING and not self._faults_carried_out(self.gate.step):
            parts.append(f"the supervisor's faults of step {self.gate.step}")
        if self.gate.left and not self._supervisor_left:
            parts.append("the supervisor to leave")
        return "; ".join(parts)

    def _prepare_replies(self) -> None:
        w = self.world
        replies = {i: codec.encode(w.reading(i)) for i in w.robots}
        # One assignment: the zenoh thread sees either the old or the new pair.
        self._served = (w.step, replies)

    def _publish_truth(self) -> None:
        truth = self.world.truth()
        self.bus.put(keys.truth_key(self.run.run_id), codec.encode(truth))
        if self.rec is not None:
            recording.log_truth(self.rec, self.world.geometry, truth, self.world.known)

    async def _wait_until(self, predicate) -> None:
        """Wait, however long, until ``predicate()``; report what is awaited every ``report_every_s``."""
        waited_s = 0.0
        while not predicate():
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), self.run.report_every_s)
            except TimeoutError:
                if self._supervisor_absent and not _process_exists(self.run.supervisor_pid):
                    raise ScoutError("the supervisor that started this world exited before it came alive") from None
                waited_s += self.run.report_every_s
                text = self._waiting_for()[:3900] + f" (waited {waited_s:.0f} s)"
                log.info("step %d: waiting for %s", self.gate.step, text)
                self.bus.put(keys.wait_key(self.run.run_id, "world", 0), codec.encode(
                    WaitReport(step=self.gate.step, role="world", id=0, waiting_for=text)))

    async def serve(self) -> StepStats:
        bus, run, w, gate = self.bus, self.run, self.world, self.gate
        pumps = [
            asyncio.ensure_future(pump(bus.watch_liveliness(keys.alive_all(run.run_id, "robot")), self.on_liveliness)),
            asyncio.ensure_future(pump(bus.subscribe(keys.cmd_all(run.run_id)), self.on_command)),
        ]
        if run.supervisor_pid is not None:
            pumps.append(asyncio.ensure_future(pump(bus.watch_liveliness(
                keys.alive_key(run.run_id, "supervisor", 0)), self.on_supervisor_liveliness)))
            pumps.append(asyncio.ensure_future(pump(bus.watch_liveliness(
                keys.alive_all(run.run_id, "exited")), self.on_liveliness)))
            if run.fault_steps:
                bus.subscribe_handler(keys.faults_key(run.run_id), self.on_faults_done)
        bus.serve(keys.sensor_all(run.run_id), self.answer_sensor_query)
        bus.serve(keys.map_key(run.run_id), lambda _k, _p: (True, codec.encode(w.world_map())))
        bus.declare_token(keys.alive_key(run.run_id, "world", 0))
        try:
            await self._wait_until(lambda: gate.state != STARTING and not self._supervisor_absent)
            if gate.expected and not gate.live:
                raise ScoutError(f"every robot ({len(gate.expected)}) died before the first step")
            for i in w.robots:
                if i not in gate.live:
                    w.retire(i)
            t0 = time.perf_counter()
            clock_key = keys.clock_key(run.run_id)
            while gate.state == RUNNING:
                if gate.expected and not gate.live:  # nobody left to sense, move or estimate: no mission
                    raise ScoutError(f"every robot ({len(gate.expected)}) died by step {w.step}")
                attempt = gate.attempt
                self.commands = {}
                self._prepare_replies()
                bus.put(clock_key, codec.encode(ClockTick(step=w.step, time_s=w.time_s, final=False,
                                                          attempt=attempt)))
                self._publish_truth()  # after the tick: the robots need not wait for it
                await self._wait_until(lambda: (gate.ready and self._faults_carried_out(w.step))
                                       or gate.attempt != attempt)
                if gate.attempt != attempt:  # a robot died before it commanded: the step again, without it
                    self.stats.redone_steps += 1
                    continue
                w.advance({i: self.commands[i] for i in sorted(self.commands)})
                gate.advance()
                self.stats.steps_done += 1
            self.stats.wall_s = time.perf_counter() - t0
            self._prepare_replies()
            bus.put(clock_key, codec.encode(ClockTick(step=w.step, time_s=w.time_s, final=True)))
            self._publish_truth()
            await self._wait_until(lambda: gate.left and self._supervisor_left)
            return self.stats
        finally:
            for p in pumps:
                p.cancel()


async def run_world(world: World, run: WorldRunSettings, zenoh_settings: ZenohSettings,
                    rrd_path: str | None = None, connect_url: str | None = None) -> StepStats:
    """Run the world process until ``run.steps`` steps are done; always closes the session and recording."""
    rec = None
    if rrd_path or connect_url:
        rec = recording.open_recording(run.run_id, rrd_path, connect_url)
        recording.log_map(rec, world.geometry, world.grid.cells)
    try:
        with open_session(zenoh_settings) as session:
            bus = Bus(session, asyncio.get_running_loop())
            return await WorldServer(world, run, bus, rec).serve()
    finally:
        if rec is not None:
            recording.close_recording(rec)
