"""The protocol of one step: its phases, what each waits for, and what a robot does when it is complete.

Everything that affects the step's state machine lives in this module (the
h11 rule): :data:`STEP_PROTOCOL` holds, for each phase, what it waits for,
the condition that completes it, the handler that then runs, what that
sends and the phase that follows, as data (the names of the core's methods); :func:`advance` is the whole machine. The
robot core (:class:`agents.core.RobotCore`) supplies the conditions and
handlers by the names the table gives; the tries of a step are
:class:`StepStart` (what a step that is tried again starts from) and
:func:`epoch` (which try a message belongs to). The semantics of tries,
deaths and stalls: ``docs/design.md``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from protocol.messages import Checkpoint, MotionCommand, SensorReading, TargetEstimates

if TYPE_CHECKING:
    from agents.corrector import IteratedCorrector

Outgoing = tuple[int, object]  # (addressee robot id, message)


class Phase(enum.IntEnum):
    """The phases of one step, in order (see :data:`STEP_PROTOCOL`)."""

    STATES = 1  # exchanging RobotState
    HANDOFFS = 2  # exchanging LinkUpdate
    CORRECTOR = 3  # exchanging normalisers, one sensor at a time
    ESTIMATES = 4  # waiting for the Checkpoint of every next link (the estimate uses the cell neighbours')
    DONE = 5  # the step's result is ready


class Rule(NamedTuple):
    """One phase of :data:`STEP_PROTOCOL`: the names of the core's methods that make it up."""

    waits_for: str  # what it waits for, from which robots
    work: str | None  # run first each time (as far as what has arrived allows), returns messages
    complete: str  # -> bool: everything the phase waits for is in
    missing: str  # -> [(robot, kind)]: what it still waits for
    then: str  # run once it is complete; returns the messages it sends
    sends: str  # what ``then`` sends
    next: Phase


#: The protocol of one step, phase by phase (h11 style: the transitions as data, :func:`advance` the machine).
#:
#: At any phase, a link that says it is not linked (``Unlink``) leaves the links, and the same rules
#: then apply to the others. A message of the next step (or of a later try of this one) waits in
#: ``early`` until that step begins; a Checkpoint of this step's try is kept whatever the phase.
STEP_PROTOCOL: dict[Phase, Rule] = {
    Phase.STATES: Rule(
        waits_for="a RobotState from every link", work=None, complete="states_in", missing="states_missing",
        then="after_states", sends="a LinkUpdate to each link (the diagram, introductions, hand-offs)",
        next=Phase.HANDOFFS),
    Phase.HANDOFFS: Rule(
        waits_for="a LinkUpdate from every link", work=None, complete="handoffs_in", missing="handoffs_missing",
        then="after_handoffs", sends="nothing (hand-offs merged, birth added)", next=Phase.CORRECTOR),
    Phase.CORRECTOR: Rule(
        waits_for="every normaliser of the step (agents.corrector)", work="corrector", complete="corrector_done",
        missing="normalisers_missing", then="after_corrector",
        sends="a Checkpoint to each link of the next step (after NUSC, the plan and the links)",
        next=Phase.ESTIMATES),
    Phase.ESTIMATES: Rule(
        waits_for="a Checkpoint from every link of the next step", work=None, complete="checkpoints_in",
        missing="checkpoints_missing", then="finish", sends="nothing (the step's result is ready)",
        next=Phase.DONE),
}


def advance(core) -> list[Outgoing]:
    """Move ``core``'s current step through :data:`STEP_PROTOCOL` as far as what has arrived allows.

    A part that raises fails the step: the exception goes to the caller (the
    shell logs it), ``cur.failed`` says where, and the step goes no further
    (a half-done handler is never run again). The robot then never commands
    the step, which the world reports as a stall.
    """
    out: list[Outgoing] = []
    while (cur := core.cur) is not None and cur.phase is not Phase.DONE and not cur.failed:
        rule = STEP_PROTOCOL[cur.phase]
        try:
            if rule.work is not None:
                out += getattr(core, rule.work)()
            if not getattr(core, rule.complete)():
                break
            out += getattr(core, rule.then)() or []
        except Exception as exc:
            cur.failed = f"phase {cur.phase.name}: {type(exc).__name__}: {exc}"
            raise
        cur.phase = rule.next
    return out


def waiting_for(core) -> list[tuple[int, str]]:
    """What ``core`` waits for in its current step: ``(robot, message kind)`` pairs, sorted (empty: done)."""
    cur = core.cur
    if cur is None or cur.result is not None:
        return []
    return sorted(getattr(core, STEP_PROTOCOL[cur.phase].missing)())


def epoch(msg) -> tuple[int, int]:
    """``(step, attempt)``: the try of a step that produced ``msg`` (a Checkpoint: of the step before its own)."""
    step = msg.step - 1 if isinstance(msg, Checkpoint) else msg.step
    return step, msg.attempt


@dataclass
class StepResult:
    """What one robot produced in one step (for the shell and for evaluation)."""

    step: int
    command: MotionCommand
    estimates: TargetEstimates
    strategy: int
    goal_m: np.ndarray
    beta_m: float
    nusc_U: float
    links: tuple[int, ...]  # the robots it was linked to when the step began (a lost one included)
    neighbours: tuple[int, ...]
    next_links: tuple[int, ...] = ()  # its links for the next step (where its Checkpoint goes)
    fields_used: tuple[int, ...] = ()  # links whose own distance field it used (a Dijkstra saved each)


@dataclass
class Sensor:
    """One robot's sensor of this step, as the iterated corrector (Eq. 2) uses it."""

    fov: np.ndarray  # sorted flat indices of the free cells the sensor saw
    Z: np.ndarray  # (M, 2) measurements [m]
    area_m2: float


@dataclass
class StepState:
    """One step of one robot: its phase (:data:`STEP_PROTOCOL`) and what it has received so far."""

    step: int
    reading: SensorReading
    corrector: IteratedCorrector
    attempt: int = 0  # the try of the step (the world's, in the reading): messages of another try are ignored
    phase: Phase = Phase.STATES
    links_at_start: tuple[int, ...] = ()  # the links messages of this step may go to
    got: dict = field(default_factory=dict)  # (kind, sender) -> message, phases STATES and HANDOFFS
    sensors: dict[int, Sensor] = field(default_factory=dict)  # own and links' sensors of this step
    waypoint_m: np.ndarray | None = None  # Algorithm 1's next waypoint, once the corrector is done
    neighbours: tuple[int, ...] = ()  # the cell neighbours of this step's diagram
    next_links: tuple[int, ...] = ()  # the links of the next step (where the Checkpoint went)
    result: StepResult | None = None
    failed: str = ""  # where and why a part of the step raised (the step then goes no further)
    # Bookkeeping of the map relay and of the distance fields taken from links (a Dijkstra saved each).
    sent_seq_before: dict = field(default_factory=dict)  # peer -> its map-delta mark before this step
    fields_from: set = field(default_factory=set)  # links whose distance field was taken
    fields_kept: set = field(default_factory=set)  # links whose usable field this robot already had

    def all_in(self, kind: type, links) -> bool:
        """A message of ``kind`` (RobotState, LinkUpdate) from every one of ``links``."""
        return all((kind, j) in self.got for j in links)

    def missing(self, kind: type, links) -> list[tuple[int, str]]:
        return [(j, kind.KIND) for j in links if (kind, j) not in self.got]


@dataclass
class StepStart:
    """What a robot began a step with: a step tried again starts from it (``docs/design.md``, tries).

    ``knowledge`` is the robot's whole changing state (:class:`agents.core.Knowledge`), copied;
    ``early`` the messages of the step that had come before it began.
    """

    step: int
    knowledge: object
    early: list
