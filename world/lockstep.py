"""The world's lock-step rules, as a sans-I/O state machine fed with events.

No clock decides anything here. The world advances a step only when every
live robot has sent its command for that step, and a robot stops being live
only when its liveliness token disappears (the Zenoh lease is the one
failure detector): a slow robot is waited for, however slow.

States and transitions (``event -> effect``)::

    STARTING  alive(i) ............... i joins; when every expected robot has
                                       joined -> RUNNING (step 0)
              dead(i) ................ i will never join: it is retired
                                       (so the start never waits for it)
    RUNNING   command(i, step, a) .... accepted if i is live, (step, a) is the
                                       current step and attempt and i has
                                       not commanded yet; otherwise refused
                                       with a reason
              dead(i) ................ i retired for good (a later alive(i),
                                       e.g. a frozen robot that wakes up, is
                                       ignored); if i had not commanded the
                                       step, the step is tried again without
                                       it: attempt + 1, no commands yet (its
                                       outcome must not depend on how far i
                                       got, see ``agents.core``)
              ready ............... -> every live robot has commanded:
                                       the shell calls ``advance()``
              advance() .............. next step, no commands yet
                                       (-> DONE after the last step)
    DONE      dead(i) ................ i has left after the final tick (not
                                       a death: nothing is retired)
              left ................ -> every live robot has left: the world
                                       may go (its token vanishing earlier
                                       could reach a robot before the final
                                       tick does, and the robot would think
                                       the world died)
              (every other event is ignored)

``waiting_for()`` names the robots the current step waits for: that is what
a watchdog reports when nothing moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

STARTING, RUNNING, DONE = "starting", "running", "done"


@dataclass
class LockStep:
    """Lock-step bookkeeping for ``expected`` robots over ``steps`` steps."""

    expected: frozenset[int]
    steps: int
    state: str = STARTING
    step: int = 0
    attempt: int = 0  # the try of the current step (a death before its command starts another)
    live: set[int] = field(default_factory=set)  # joined, not retired, not left after the end
    retired: set[int] = field(default_factory=set)  # dead, never live again
    commanded: set[int] = field(default_factory=set)  # live robots with a command for this step

    def __post_init__(self) -> None:
        self.expected = frozenset(int(i) for i in self.expected)
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        self._check_started()

    # --- events ----------------------------------------------------------
    def alive(self, robot: int) -> bool:
        """Robot ``robot``'s liveliness token appeared; True if it (still) counts as live."""
        if robot in self.retired or robot not in self.expected:
            return False
        if self.state == STARTING:
            self.live.add(robot)
            self._check_started()
        return robot in self.live

    def dead(self, robot: int) -> bool:
        """Robot ``robot``'s token vanished; True if this retired a live (or awaited) robot."""
        if robot in self.retired or robot not in self.expected:
            return False
        if self.state == DONE:
            self.live.discard(robot)
            return False
        self.retired.add(robot)
        self.live.discard(robot)
        if self.state == RUNNING and robot not in self.commanded:
            self.attempt += 1
            self.commanded = set()
        self.commanded.discard(robot)
        self._check_started()
        return True

    def command(self, robot: int, step: int, attempt: int = 0) -> str:
        """A motion command of ``robot`` for ``step`` (its try ``attempt``): ``""`` if accepted, else why not."""
        if self.state != RUNNING:
            return f"the world is {self.state}"
        if robot not in self.live:
            return f"robot {robot} is not a live robot of this world"
        if step != self.step:
            return f"command for step {step}, world is at step {self.step}"
        if attempt != self.attempt:
            return f"command for attempt {attempt} of step {step}, the world is at attempt {self.attempt}"
        if robot in self.commanded:
            return f"robot {robot} already commanded step {step}"
        self.commanded.add(robot)
        return ""

    def advance(self) -> None:
        """The shell has applied the step's commands: begin the next step."""
        if not self.ready:
            raise RuntimeError(f"step {self.step} is not complete: waiting for {self.waiting_for()}")
        self.step += 1
        self.attempt = 0
        self.commanded = set()
        if self.step >= self.steps:
            self.state = DONE

    # --- queries -----------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Running, and every live robot has commanded the current step."""
        return self.state == RUNNING and self.live <= self.commanded

    @property
    def left(self) -> bool:
        """Done, and every robot still live at the end has left (its token vanished after the final tick)."""
        return self.state == DONE and not self.live

    def waiting_for(self) -> list[int]:
        """Robots the world waits for now: to come alive (starting), to command (running) or to leave (done)."""
        if self.state == STARTING:
            return sorted(self.expected - self.live - self.retired)
        if self.state == RUNNING:
            return sorted(self.live - self.commanded)
        return sorted(self.live)

    def _check_started(self) -> None:
        if self.state == STARTING and self.expected <= self.live | self.retired:
            self.state = RUNNING if self.steps > 0 else DONE
