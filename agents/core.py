"""One robot's sans-I/O core: Algorithm 1 of the paper with the distributed PHD filter.

In go the robot's own :class:`SensorReading` and the messages its linked
neighbours address to it; out come messages addressed to linked neighbours,
its target estimates and its motion command. The core never touches a
clock, a socket or a random generator; the Zenoh process and the in-memory
router (``agents.router``) drive the same code.

Links (who talks to whom)
-------------------------
A robot exchanges messages only with its *links* ``L_i``, which are
symmetric so each robot knows whose messages to wait for:

- at step 0, the robots within radio range (the world's list; symmetric);
- a link ``(i, j)`` is kept for the next step when either robot's power cell
  shares an edge with the other's in its own diagram (``N_i``, Sec. III-A.1),
  which both learn from the :class:`LinkUpdate` messages of the step, or
  when the two are within ``link_range_m`` (twice the sensor range: their
  fields of view can reach each other's cells, and Dames 2020 sends the
  measurements to every robot whose cell meets the footprint). Both know
  both poses of the step, so both decide alike;
- a robot ``j`` introduces two of its links ``a`` and ``b`` to each other
  when their cells share an edge in ``j``'s diagram or they are within
  ``link_range_m`` (neighbours of neighbours); it tells both, so the new
  link is symmetric too;
- a link is also kept for ``link_hold_steps`` steps after the last step that
  justified it, so a link that flickers does not come and go;
- a link whose robot the world retires (``SensorReading.retired``) is
  dropped at the start of the next step, never within one;
- links never disagree (both members of an introduction hear it in the
  same step, and a step whose introducer dies before it commands the step
  is tried again). As a safeguard, a robot that counts another as a link
  sends it its ``RobotState``, and the other, should it not count the
  first as a link, answers :class:`Unlink` ("not linked this step"), so
  neither waits for the other (should that ``RobotState`` be lost, the other
  answers the same to the shell's ``Resend``, see
  :meth:`RobotCore.not_linked`).

One step, in phases (the rules: :data:`STEP_PROTOCOL`; STATES and HANDOFFS
send one message to every link and wait for one from every link, ESTIMATES
waits for one from every link of the next step):

1. STATES, ``RobotState``: pose, NUSC U, beta, strategy, neighbour list, the map
   cells learned since the last delta that peer got (all of the known map
   for a peer never linked before), this step's field of view and
   detections (the sensor of the corrector), and, when its map did not change
   since its last diagram, its own geodesic distance field: a link with the
   same known free space (same graph digest) takes it instead of computing it.
   Then the power diagram (Eq. 8, geodesic) over self and links.
2. HANDOFFS, ``LinkUpdate``: the sender's cell neighbours and introductions, and the
   predicted PHD (Eq. 1) of every cell it held that the receiver now owns
   (the hand-off).
3. CORRECTOR, ``PartialNormaliser`` / ``TotalNormaliser``: the iterated corrector
   (Eq. 2) over the sensors of self and links in increasing id; a robot
   computes its share of sensor ``s``'s normalisers only after applying
   every sensor ``< s`` that touches its cells, so the result equals the
   centralised iterated corrector. A sensor with no detection needs no
   normaliser, so none is exchanged for it, and the sensing robot sends its
   total only to the links that hold cells of its field of view (each
   partial says whether its sender does): the others would not use it.
4. Locally: NUSC (Eqs. 5-7) over the whole field of view (the links' part
   from their LinkUpdate), frontiers, beta, strategy and goal (Algorithm 1,
   Eqs. 9-12), the next waypoint along the geodesic path; then the
   ``Checkpoint`` (the mass it holds now) to the links of the next step.
5. ESTIMATES, ``Checkpoint``: with the checkpoints of all its links of the
   next step in (its mirrors of them, "A robot that dies"), the robot
   extracts its estimates from its own PHD plus theirs near its cells
   and reports only the peaks it holds, so a target on a cell border is
   reported once (:meth:`RobotCore._finish`).

Algorithm 1's start
-------------------
The paper first builds a power diagram weighted by each robot's C_max over
its field of view, from the uniform prior. A robot's step-0 U_i is that of
the prior over its F_i updated by its own first measurements alone (which
any robot can compute by itself), so the step-0 diagram is weighted by what
each robot sees. No beta has been relayed at step 0: a robot without a
frontier in its cell takes the distance to the nearest frontier of its own
known map instead, so Strategy 3 (beta > d_f) starts only once a beta says
the frontiers are far.

PHD storage
-----------
Each robot *holds* a set of cells with their PHD mass. Cells only ever move
between robots by hand-off, so mass is never duplicated or lost (a robot
that dies: below). The whole grid is held from the start: the
initial, uniform PHD (``prior_per_m2`` over the grid) sits on unknown
cells too, where it is neither predicted nor updated, and unknown cells are
owned by the Euclidean power distance. So a newly explored cell carries
the prior density, as the paper requires, without any robot creating mass;
a cell found to be occupied drops its mass. The initial holdings are the
cells each robot owns in its step-0 diagram; they partition the grid when
the start-up radio graph links every pair of robots whose cells touch (all
robots start together in the paper's scenario).

A robot that dies
-----------------
The world retires a robot when its liveliness token vanishes. If the
robot had not commanded the step yet, the world ticks the same step again
with the next ``attempt`` and without it, and every robot restarts the
step from the state it began it with (kept by :meth:`RobotCore.start_step`);
every message carries its step and try, and one of an earlier try is
ignored. So what the dead robot had sent before it died, and when each
robot learned of the death, change the wall time only: the step's outcome
is that of the step begun without the dead robot. A robot that dies after
it commanded its step had sent every message of the step (they went
before its command, on its one link to the router), so the step stands
and the robot is retired from the next one.

A robot learns of retired robots from its reading (``retired``), at the
start of a step and never during one. The mass a retired robot ``d``
began the step with is then taken over: ``d`` sends its ``Checkpoint`` (all
it holds after a step) to every link of the next step, and no robot
finishes a step before the Checkpoints of all its links of the next step
are in, so every link of ``d`` has it. The lowest-id live robot of the
links it names adds that mass to what it holds, which is exactly a
hand-over of ``d``'s cells to it at the start of the step: no mass is lost
or counted twice, and the run is the same however far ``d`` got in the
step it died in. A robot that dies in step 0 has no Checkpoint yet; step 0
tried again without it gives its cells, with their prior mass, to the
others' step-0 diagrams.
"""

from __future__ import annotations

import copy
import enum
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from agents import phd as phdlib
from agents import planner, plugins
from agents.config import RobotConfig
from agents.geodesic import FreeSpaceGraph, GraphCache, next_waypoint
from agents.partition import adjacent_pairs
from protocol.codec import pack_payloads, unpack_payload
from protocol.errors import ProtocolError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from protocol.messages import (
    Checkpoint,
    LinkUpdate,
    MotionCommand,
    PartialNormaliser,
    RobotState,
    RobotStatus,
    SensorReading,
    TargetEstimates,
    TotalNormaliser,
    Unlink,
)

log = logging.getLogger("scout.robot")

#: How far beyond its own cells a robot looks at its neighbours' PHD when it extracts estimates [m]:
#: the ``region_radius_m`` (2 m) plus the ``merge_radius_m`` (1 m) of ``phd.extract_estimates``.
_ESTIMATE_HALO_M = 3.0

_NO_FIELD = np.zeros(0)
_NO_FIELD.flags.writeable = False
_NO_TREE = np.zeros(0, dtype=np.uint8)
_NO_TREE.flags.writeable = False
_NO_CELLS = np.zeros(0, dtype=np.int64)
_NO_CELLS.flags.writeable = False

Outgoing = tuple[int, object]  # (addressee robot id, message)


class Peer(NamedTuple):
    """What a robot last heard of another: its RobotState, or the pose and NUSC of an introduction."""

    pose_m: np.ndarray  # its position [m]
    nusc_U: float  # its normalised unused sensing capacity U (Eqs. 5-7)
    beta_m: float  # its frontier distance beta [m] (inf: not known, an introduced robot)
    strategy: int  # its strategy (1, 2, 3; 0: not known)
    planner_payload: object = None  # its planner's payload of the last step (agents.plugins; None: none)

#: How many of its latest rejections (ignored messages, with their reason) a robot keeps; it counts all.
REJECTIONS_KEPT = 100

#: What trying a step again does not undo: fixed settings, caches of pure functions, the step itself
#: (replaced), the messages that came (sorted by try on the new start), the log of rejections.
_NOT_RESTORED = frozenset({"geometry", "config", "team_size", "model", "_kernels", "graphs", "cur", "early",
                           "rejected", "rejections", "_at_step_start", "planner", "partition"})
#: Restored by reference, not copied: the free-space graph (replaced when the map changes; in place it
#: only caches distance fields, which are the same whoever computed them).
_RESTORED_AS_IS = frozenset({"_graph"})
#: Restored as a copy of the container only: its items are replaced, never changed in place.
_RESTORED_SHALLOW = frozenset({"mirrors"})


def _epoch(msg) -> tuple[int, int]:
    """``(step, attempt)``: the try of a step that produced ``msg`` (a Checkpoint: of the step before its own)."""
    step = msg.step - 1 if isinstance(msg, Checkpoint) else msg.step
    return step, msg.attempt


class Phase(enum.IntEnum):
    """The phases of one step, in order (see :data:`STEP_PROTOCOL`)."""

    STATES = 1  # exchanging RobotState
    HANDOFFS = 2  # exchanging LinkUpdate
    CORRECTOR = 3  # exchanging normalisers, one sensor at a time
    ESTIMATES = 4  # waiting for the Checkpoint of every next link (the estimate uses the cell neighbours')
    DONE = 5  # the step's result is ready


#: The protocol of one step, phase by phase (h11 style: the rules in one place).
#:
#: ==========  ===========================================  =====================  =========================
#: phase       complete when                                then the robot         and sends
#: ==========  ===========================================  =====================  =========================
#: STATES      a RobotState from every link                 ``_after_states``      a LinkUpdate to each link
#: HANDOFFS    a LinkUpdate from every link                 ``_after_handoffs``    nothing
#: CORRECTOR   every sensor applied, every normaliser of    ``_after_corrector``   a Checkpoint to each link
#:             the step sent and received (the rules:                              of the next step
#:             ``_CorrectorState``)
#: ESTIMATES   a Checkpoint from every link of the next     ``_finish``            nothing (the result is
#:             step (its PHD after this step's corrector)                          ready)
#: ==========  ===========================================  =====================  =========================
#:
#: At any phase, a link that says it is not linked (``Unlink``) leaves the links, and the same rules
#: then apply to the others. A message of the next step (or of a later try of this one) waits in
#: ``early`` until that step begins; a Checkpoint of this step's try is kept whatever the phase.
STEP_PROTOCOL: dict[Phase, tuple[type | None, Phase]] = {
    Phase.STATES: (RobotState, Phase.HANDOFFS),
    Phase.HANDOFFS: (LinkUpdate, Phase.CORRECTOR),
    Phase.CORRECTOR: (None, Phase.ESTIMATES),
    Phase.ESTIMATES: (Checkpoint, Phase.DONE),
}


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
class _Sensor:
    fov: np.ndarray  # sorted flat indices of the free cells the sensor saw
    Z: np.ndarray  # (M, 2) measurements [m]
    area_m2: float


@dataclass
class _Mirror:
    """A link's PHD mass as it begins ``step`` (its Checkpoint), and its links of that step."""

    step: int
    links: tuple[int, ...]
    cells: np.ndarray
    weights: np.ndarray


@dataclass
class _CorrectorState:
    """Where a robot is in its step's iterated corrector (Eq. 2), sensor ``s`` by sensor in increasing id.

    For each sensor the robot needs ``eta_s`` (the total normalisers of
    ``s``'s measurements), then updates the cells it holds:

    ==============  ===========================================================  =====================
    sensor ``s``    this robot                                                   ``eta_s`` comes from
    ==============  ===========================================================  =====================
    no measurement  applies the factor ``1 - p_d`` on ``F_s``                      (none needed)
    a link's        sends its PartialNormaliser once; skips ``s`` if it holds       ``s``'s TotalNormaliser
                    no cell of ``F_s``, else waits for ``s``'s total
    its own         waits for every link's partial, sums them with its own,        itself
                    sends the total to the links that hold cells of ``F_s``
    ==============  ===========================================================  =====================

    A robot computes its share of ``s`` only after applying every sensor
    before ``s`` that touches its cells, so the result equals the
    centralised iterated corrector. The corrector is done when every sensor
    is applied (or skipped) and every normaliser of the step is sent and
    received, so none arrives after the step.
    """

    order: list[int] = field(default_factory=list)  # sensor ids, increasing
    cursor: int = 0  # order[cursor] is the next sensor to apply
    partials_sent: set = field(default_factory=set)  # links' sensors this robot sent its share of
    partials_in: dict[int, PartialNormaliser] = field(default_factory=dict)  # links' shares of its own
    own_partial: np.ndarray | None = None  # its own share of its own sensor
    own_eta: np.ndarray | None = None  # its own sensor's total, once computed (and sent)
    totals_in: dict[int, TotalNormaliser] = field(default_factory=dict)  # links' totals
    held_cells: np.ndarray | None = None  # the known free cells it holds (fixed through the corrector)


@dataclass
class _StepState:
    """One step of one robot: its phase (:data:`STEP_PROTOCOL`) and what it has received so far."""

    step: int
    reading: SensorReading
    attempt: int = 0  # the try of the step (the world's, in the reading): messages of another try are ignored
    phase: Phase = Phase.STATES
    links_at_start: tuple[int, ...] = ()  # the links messages of this step may go to
    got: dict = field(default_factory=dict)  # (kind, sender) -> message, phases STATES and HANDOFFS
    sensors: dict[int, _Sensor] = field(default_factory=dict)  # own and links' sensors of this step
    corrector: _CorrectorState = field(default_factory=_CorrectorState)
    kept: np.ndarray | None = None  # the cells it held after its prediction and did not route away
    waypoint_m: np.ndarray | None = None  # Algorithm 1's next waypoint, once the corrector is done
    neighbours: tuple[int, ...] = ()  # the cell neighbours of this step's diagram
    next_links: tuple[int, ...] = ()  # the links of the next step (where the Checkpoint went)
    result: StepResult | None = None
    # Bookkeeping of the map relay and of the distance fields taken from links (a Dijkstra saved each).
    sent_seq_before: dict = field(default_factory=dict)  # peer -> its map-delta mark before this step
    fields_from: set = field(default_factory=set)  # links whose distance field was taken
    fields_kept: set = field(default_factory=set)  # links whose usable field this robot already had


class RobotCore:
    """The state machine of robot ``robot_id`` (see the module docstring).

    ``team_size``: the robots of the run are ``0 .. team_size - 1``. A robot
    outside them (an id nobody runs) is never linked, introduced or
    answered: a link to it would wait for its messages for ever. None: the
    team is not known, any id may be a robot.
    """

    def __init__(self, robot_id: int, geometry: GridGeometry, config: RobotConfig | None = None,
                 graphs: GraphCache | None = None, team_size: int | None = None) -> None:
        self.id = int(robot_id)
        if team_size is not None and not (isinstance(team_size, int) and self.id < team_size):
            raise ValueError(f"robot {self.id} is not one of a team of {team_size!r} robots")
        self.team_size = team_size
        self.geometry = geometry
        self.config = cfg = config or RobotConfig()
        self.planner: plugins.Planner = plugins.resolve("planner", cfg.planner)(cfg)
        self.partition: plugins.Partition = plugins.resolve("partition", cfg.partition)(cfg)
        self.model = phdlib.PhdModel(
            geometry=geometry, survival_prob=cfg.p_s, max_speed_mps=cfg.target_max_speed_mps, dt_s=cfg.dt_s,
            birth_per_step=cfg.birth_per_m2 * geometry.resolution_m**2,
            prior_per_cell=cfg.prior_per_m2 * geometry.resolution_m**2, p_d=cfg.p_d, noise_var_m2=cfg.noise_var_m2,
            clutter_rate=cfg.clutter_rate)
        n = geometry.size
        self.states = np.full(geometry.shape, UNKNOWN, dtype=np.int8)  # the explored map
        self.weights = np.zeros(n)  # PHD mass per cell (only where held)
        self.held = np.zeros(n, dtype=bool)
        # Map relay: when each cell became known (a counter, not a clock), and how far each peer got.
        self.learned_seq = np.full(n, -1, dtype=np.int64)
        self.seq = 0
        self.sent_seq: dict[int, int] = {}  # peer -> learned_seq already sent to it
        self.links: set[int] = set()
        self.justified: dict[int, int] = {}  # link -> the last step its link was justified (_update_links)
        self.dead: set[int] = set()  # robots the world retired: never linked again
        self.peers: dict[int, Peer] = {}  # what each link and introduced robot last said of itself
        self.nusc_U = planner.nusc(np.array([self.model.prior_per_cell]), cfg.p_d, cfg.nusc_mu)[2]
        self.beta_m = math.inf
        self.strategy = 0
        self.neighbours: set[int] = set()
        self.pose_m = np.zeros(2)
        self.goal_m = np.zeros(2)
        self.planner_payload = None  # what the planner tells the links in the next RobotState
        self.owner: np.ndarray | None = None
        self.cur: _StepState | None = None
        self.early: list = []  # messages of the next step that arrived before it began
        self.rejected: deque[str] = deque(maxlen=REJECTIONS_KEPT)  # the latest ignored messages, why (logged)
        self.rejections = 0  # every message ignored over the run
        self._kernels = phdlib.KernelCache(max_entries=2)
        self.graphs = graphs or GraphCache()  # shared with the other robots of this process, if it runs several
        self._graph: FreeSpaceGraph | None = None
        self._dist_self: np.ndarray | None = None
        self._started = False
        self.fields_adopted = 0  # over the run (see _StepState.fields_from)
        # PHD mass of a robot that dies (module docstring): each link's mirror (its latest Checkpoint).
        self.mirrors: dict[int, _Mirror] = {}
        self.mass_adopted = 0.0  # over the run: mass taken over from dead robots' mirrors
        # The state this robot began its current step with, to try the step again (module docstring).
        self._at_step_start: tuple[int, dict, list] | None = None  # (step, state, early messages)

    # ------------------------------------------------------------------ inputs
    def reading_problem(self, reading: SensorReading) -> str:
        """Why ``reading`` cannot be this robot's (``""`` when it can): the shell drops such a reading.

        It must be this robot's, and everything it names must exist: its
        cells on this robot's grid, its pose on the grid, its radio
        neighbours and retired robots in the team. The codec has checked the
        rest (types, shapes, signs, finite values).
        """
        if reading.robot != self.id:
            return f"it is robot {reading.robot}'s, not robot {self.id}'s"
        n = self.geometry.size
        if reading.seen_cells.size and int(reading.seen_cells.max()) >= n:
            return f"seen_cells has a cell outside the grid of {n} cells"
        x0, x1, y0, y1 = self.geometry.extent_m
        x, y = float(reading.pose_m[0]), float(reading.pose_m[1])
        if not (x0 <= x < x1 and y0 <= y < y1):
            return f"pose_m ({x:.6g}, {y:.6g}) is off the grid"
        if self.team_size is not None:
            for name in ("radio_neighbours", "retired"):
                ids = getattr(reading, name)
                if ids.size and int(ids.max()) >= self.team_size:
                    return f"{name} names robot {int(ids.max())}, not one of the team of {self.team_size}"
        return ""

    def start_step(self, reading: SensorReading) -> list[Outgoing]:
        """Begin step ``reading.step`` with this robot's own sensor reading.

        Raises ValueError for a reading :meth:`reading_problem` refuses,
        before anything changes. Should anything else raise on the way, the
        robot is back in the state it had before the call, so the same
        reading (or the world's next) can be given again.
        """
        why = self.reading_problem(reading)
        if why:
            raise ValueError(f"robot {self.id}: a reading it cannot take: {why}")
        cur = self.cur
        if cur is not None and reading.step == cur.step and reading.attempt <= cur.attempt:
            raise ValueError(f"robot {self.id}: attempt {reading.attempt} of step {reading.step} after "
                             f"attempt {cur.attempt}")
        before = (cur, list(self.early), self._at_step_start)
        try:
            return self._start_step(reading)
        except Exception:
            self._undo_start(*before)
            raise

    def _undo_start(self, cur: _StepState | None, early: list, at_step_start) -> None:
        """Back to the state this robot had before a :meth:`start_step` that raised."""
        if self._at_step_start is not None:  # the state it began this step with (before the call, if new)
            self.__dict__.update(self._state_copy(self._at_step_start[1]))
        self.cur, self.early, self._at_step_start = cur, early, at_step_start

    def _start_step(self, reading: SensorReading) -> list[Outgoing]:
        cur = self.cur
        if cur is not None and reading.step == cur.step:  # a later try of it (start_step checked)
            self._restore_step_start()
        else:
            if cur is not None and cur.result is None:
                log.warning("robot %d: step %d abandoned unfinished", self.id, cur.step)
            self._save_step_start(reading.step)
        self.cur = _StepState(step=reading.step, reading=reading, attempt=int(reading.attempt))
        self.pose_m = np.array(reading.pose_m, dtype=float)
        for j in sorted(int(j) for j in reading.retired):
            if j != self.id and j not in self.dead:
                self._retire(j)
        if not self._started:
            self.links = {int(j) for j in reading.radio_neighbours if int(j) != self.id} - self.dead
            self._started = True
            self.nusc_U = self._initial_nusc()
        self._integrate(np.asarray(reading.seen_cells, dtype=np.int64), np.asarray(reading.seen_states, dtype=np.int8))
        self.cur.links_at_start = tuple(sorted(self.links))
        for j in [j for j in self.mirrors if j not in self.links]:
            self.mirrors.pop(j)  # not linked this step: its own links hold its Checkpoint
        out = self._send_states()
        early, self.early = self.early, []
        now = (self.cur.step, self.cur.attempt)
        for msg in early:
            if _epoch(msg) >= now:  # (a message of an abandoned try is dropped)
                out += self.receive(msg)
        out += self._advance()
        return out

    def _save_step_start(self, step: int) -> None:
        """Keep the state this robot begins step ``step`` with, so that the step can be tried again."""
        self._at_step_start = (step, self._state_copy(self.__dict__), list(self.early))

    @staticmethod
    def _state_copy(state: dict) -> dict:
        return {k: v if k in _RESTORED_AS_IS else v.copy() if type(v) is np.ndarray else
                copy.copy(v) if k in _RESTORED_SHALLOW else copy.deepcopy(v)
                for k, v in state.items() if k not in _NOT_RESTORED}

    def _restore_step_start(self) -> None:
        """Back to the state this robot began its current step with (the step is tried again).

        What the step changed is undone; the messages of a later try that
        came early are kept (the others are of the abandoned try).
        """
        step, state, early = self._at_step_start
        assert step == self.cur.step, (step, self.cur.step)
        came = self.early
        self.__dict__.update(self._state_copy(state))
        self.early = early + came
        log.info("robot %d: tries step %d again", self.id, step)

    def receive(self, msg) -> list[Outgoing]:
        """A message addressed to this robot; bad or unexpected ones are ignored with a logged reason."""
        sender = getattr(msg, "sender", None)
        if not self.of_team(sender):
            return self._reject(msg, f"sender {sender} is not a robot of the team")
        cur = self.cur
        epoch = _epoch(msg)
        if cur is None or epoch > (cur.step, cur.attempt):
            # A neighbour already in the next step or try (or before our first step): keep it for then.
            if cur is not None and epoch[0] > cur.step + 1:
                return self._reject(msg, f"future step {epoch[0]} (now {cur.step})")
            if len(self.early) < 64 * max(1, len(self.links)):
                self.early.append(msg)
                return []
            return self._reject(msg, "too many early messages")
        if epoch != (cur.step, cur.attempt):
            return self._reject(msg, f"stale step {epoch[0]} try {epoch[1]} (now {cur.step} try {cur.attempt})")
        if isinstance(msg, Checkpoint):
            return self._checkpoint(msg)
        if isinstance(msg, Unlink):
            return self._unlinked(msg)
        if sender not in self.links:
            out = self._reject(msg, f"sender {sender} is not a linked neighbour")
            if isinstance(msg, RobotState) and sender not in self.dead:
                # It counts us as a link and we do not (links disagree only if a message was lost): release it.
                out.append((sender, Unlink(step=cur.step, sender=self.id, attempt=cur.attempt)))
            return out
        bad = self._check_content(msg)
        if bad:
            return self._reject(msg, bad)
        if isinstance(msg, PartialNormaliser):
            if msg.sensor != self.id or sender in cur.corrector.partials_in:
                return self._reject(msg, "duplicate or misaddressed partial normaliser")
            cur.corrector.partials_in[sender] = msg
        elif isinstance(msg, TotalNormaliser):
            if sender in cur.corrector.totals_in:
                return self._reject(msg, "duplicate total normaliser")
            cur.corrector.totals_in[sender] = msg
        else:
            key = (type(msg), sender)
            if key in cur.got:
                return self._reject(msg, f"duplicate {type(msg).KIND}")
            cur.got[key] = msg
        return self._advance()

    def _checkpoint(self, msg: Checkpoint) -> list[Outgoing]:
        """A link's mass as it begins step ``msg.step`` (sent in this step and try): its mirror."""
        if msg.sender == self.id or msg.sender in self.dead:
            return self._reject(msg, "checkpoint from itself or from a robot that died")
        bad = self._check_content(msg)
        if bad:
            return self._reject(msg, bad)
        self.mirrors[msg.sender] = _Mirror(msg.step, tuple(msg.link_ids.tolist()), msg.cells, msg.weights)
        if self.cur.phase is Phase.ESTIMATES:
            return self._advance()
        return []

    def _retire(self, dead: int) -> None:
        """Robot ``dead`` died before this step (the world retired it): it is never linked again, and if
        this robot is the lowest-id live robot of its links, it takes over the mass ``dead`` began the
        step with (its mirror: ``dead``'s Checkpoint of this step, which every link of the step has)."""
        self.dead.add(dead)
        if dead in self.links or dead in self.neighbours:
            log.warning("robot %d: neighbour %d lost", self.id, dead)
        self.links.discard(dead)
        self.neighbours.discard(dead)
        self.peers.pop(dead, None)
        m = self.mirrors.pop(dead, None)
        if m is None:
            return
        live = sorted(j for j in m.links if j != dead and j not in self.dead and self.of_team(j))
        if not live or live[0] != self.id:
            return
        log.info("robot %d: takes over the PHD mass %.3f of robot %d (its mirror of step %d)",
                 self.id, float(np.sum(m.weights)), dead, m.step)
        cells = np.asarray(m.cells, dtype=np.int64)
        np.add.at(self.weights, cells, np.asarray(m.weights))
        self.held[cells] = True
        self.mass_adopted += float(np.sum(m.weights))

    def _unlinked(self, msg: Unlink) -> list[Outgoing]:
        """Robot ``msg.sender`` is not linked to us this step: stop waiting for it (links stay symmetric)."""
        j, cur = msg.sender, self.cur
        if j not in self.links or (RobotState, j) in cur.got:
            return self._reject(msg, "unlink from a robot that is not a link, or that sent its state")
        log.info("robot %d: robot %d is not linked to it in step %d", self.id, j, cur.step)
        self.sent_seq[j] = cur.sent_seq_before.get(j, -1)  # it dropped our state: its map delta is still due
        if cur.phase >= Phase.ESTIMATES:  # (our links are those of the next step now: j is not one)
            cur.next_links = tuple(k for k in cur.next_links if k != j)
        self.links.discard(j)
        self.neighbours.discard(j)
        self.peers.pop(j, None)
        return self._advance()

    def not_linked(self, robot: int, step: int) -> list[Outgoing]:
        """Robot ``robot`` asks us to send again what we sent it in ``step``, but we do not count it as a
        link: tell it so (its RobotState to us was lost, so no Unlink went back yet).

        Not before this robot's corrector is done: until then it does not know
        its links of the next step, and the asker may be one of them, waiting
        for its Checkpoint (it asks again, and gets that or the Unlink).
        """
        cur = self.cur
        if (cur is None or step != cur.step or robot in self.links or robot in self.dead or robot == self.id
                or not self.of_team(robot)):
            return []
        if cur.phase < Phase.ESTIMATES:
            return []
        return [(robot, Unlink(step=cur.step, sender=self.id, attempt=cur.attempt))]

    def waiting_for(self) -> list[tuple[int, str]]:
        """What this robot waits for in its current step: ``(robot, message kind)`` pairs, sorted.

        Empty when the step is done (or not begun). For recovery (ask those
        robots to send again) and for reporting a stall.
        """
        cur = self.cur
        if cur is None or cur.result is not None:
            return []
        if cur.phase is Phase.ESTIMATES:
            return [(j, Checkpoint.KIND) for j in self._checkpoints_missing()]
        kind = STEP_PROTOCOL[cur.phase][0]
        if kind is not None:
            return sorted((j, kind.KIND) for j in self.links if (kind, j) not in cur.got)
        c = cur.corrector
        out = set()
        own = cur.sensors.get(self.id)
        if own is not None and len(own.Z) and c.own_eta is None:
            out |= {(j, PartialNormaliser.KIND) for j in self.links if j not in c.partials_in}
        for j in self.links:
            s = cur.sensors.get(j)
            if s is not None and len(s.Z) and self._touches(s) and j not in c.totals_in:
                out.add((j, TotalNormaliser.KIND))
        return sorted(out)

    def status(self, messages_sent: int, bytes_sent: int) -> RobotStatus:
        """The supervisor's report of the step just finished, with the shell's traffic counters."""
        r = self.result
        return RobotStatus(step=r.step, sender=self.id, pose_m=self.pose_m.copy(), goal_m=r.goal_m,
                           strategy=r.strategy, beta_m=r.beta_m if not math.isnan(r.beta_m) else math.inf,
                           nusc_U=r.nusc_U, links=np.array(r.links, dtype=np.int32),
                           neighbours=np.array(r.neighbours, dtype=np.int32),
                           next_links=np.array(r.next_links, dtype=np.int32),
                           messages_sent=messages_sent, bytes_sent=bytes_sent, phd_mass=self.phd_mass,
                           phd_mass_adopted=self.mass_adopted, attempt=self.cur.attempt)

    @property
    def phd_mass(self) -> float:
        """The PHD mass this robot holds (its expected number of targets, unknown cells included)."""
        return float(self.weights.sum())

    @property
    def phase(self) -> Phase | None:
        """Where the current step is in :data:`STEP_PROTOCOL` (None before the first step)."""
        return self.cur.phase if self.cur is not None else None

    @property
    def result(self) -> StepResult | None:
        return self.cur.result if self.cur is not None else None

    # --------------------------------------------------------------- checks
    def of_team(self, robot) -> bool:
        """Whether ``robot`` is a robot id of the run (any id >= 0 while the team is not known)."""
        return (isinstance(robot, (int, np.integer)) and 0 <= robot
                and (self.team_size is None or robot < self.team_size))

    def record_rejection(self, text: str) -> None:
        """Count an ignored input and keep its reason among the latest :data:`REJECTIONS_KEPT`."""
        self.rejections += 1
        self.rejected.append(text)

    def _reject(self, msg, reason: str) -> list[Outgoing]:
        text = f"robot {self.id}: ignored {getattr(type(msg), 'KIND', type(msg).__name__)} from " \
               f"{getattr(msg, 'sender', '?')}: {reason}"
        log.debug(text)  # the shell logs rejections, rate-limited (a flood of them must not flood the log)
        self.record_rejection(text)
        return []

    def _check_content(self, msg) -> str:
        n = self.geometry.size
        for name in ("map_cells", "handoff_cells", "fov_cells", "kept_cells", "cells"):
            cells = getattr(msg, name, None)
            if cells is not None and cells.size and int(cells.max()) >= n:
                return f"{name} outside the grid"
        if isinstance(msg, PartialNormaliser):
            mine = self.cur.sensors.get(self.id)
            if mine is not None and msg.eta_partial.size != len(mine.Z):
                return "partial normalisers do not match my measurements"
        if isinstance(msg, LinkUpdate):
            mine = self.cur.sensors.get(self.id)
            in_view = int(_in_sorted(msg.kept_cells, mine.fov).sum()) if mine is not None else 0
            if msg.kept_weights_in_view.size != in_view:
                return f"{msg.kept_weights_in_view.size} kept weights for {in_view} kept cells in my view"
        if isinstance(msg, TotalNormaliser):
            s = self.cur.sensors.get(msg.sender)
            if s is not None and msg.eta.size != len(s.Z):
                return "total normalisers do not match the sensor's measurements"
        return ""

    # ----------------------------------------------------------------- map
    def _integrate(self, cells: np.ndarray, states: np.ndarray) -> None:
        """Grow-only union: a cell once known stays known (occupied wins over free)."""
        if cells.size == 0:
            return
        flat = self.states.reshape(-1)
        old = flat[cells]
        new = np.where(old == UNKNOWN, states, np.maximum(old, states))
        changed = new != old
        if changed.any():
            flat[cells[changed]] = new[changed]
            self.seq += 1
            self.learned_seq[cells[changed]] = self.seq
            self._graph = None

    # -------------------------------------------------------------- phases
    def _send_states(self) -> list[Outgoing]:
        cur = self.cur
        out: list[Outgoing] = []
        nb = sorted(j for j in self.neighbours if j in self.peers)
        ids = np.array(nb, dtype=np.int32)
        poses = np.array([self.peers[j].pose_m for j in nb], dtype=float).reshape(-1, 2)
        us = np.array([self.peers[j].nusc_U for j in nb], dtype=float)
        flat = self.states.reshape(-1)
        r, g = cur.reading, self.geometry
        seen = np.asarray(r.seen_cells, dtype=np.int64)
        fov = np.sort(seen[np.asarray(r.seen_states) == FREE])
        Z = np.asarray(r.detections_m, dtype=float).reshape(-1, 2)
        cur.sensors[self.id] = _Sensor(fov, Z, fov.size * g.resolution_m**2)
        fov_wire = fov.astype(np.int32)
        digest, node, tree, field_m = self._own_field()
        payload = pack_payloads({"planner": self.planner_payload} if self.planner_payload is not None else {})

        def state(cells: np.ndarray) -> RobotState:
            return RobotState(
                step=cur.step, sender=self.id, pose_m=self.pose_m.copy(), nusc_U=float(self.nusc_U),
                beta_m=float(self.beta_m), strategy=int(self.strategy),
                sensor_range_m=float(cur.reading.sensor_range_m), neighbour_ids=ids, neighbour_poses_m=poses,
                neighbour_U=us, map_cells=cells.astype(np.int32), map_states=flat[cells].astype(np.int8),
                fov_cells=fov_wire, measurements_m=Z, map_digest=digest, field_node=node, field_tree=tree,
                field_m=field_m, attempt=cur.attempt, payload=payload)

        # One message per map-delta mark (peers often share one; every peer with nothing new shares the
        # empty delta's), so a process encodes it once for all of them.
        by_mark: dict[int, RobotState] = {}
        for j in sorted(self.links):
            # Everything learned since the last delta this peer got (all of the map for a new peer).
            mark = self.sent_seq.get(j, -1)
            if mark >= self.seq:
                mark = self.seq  # nothing new: the empty delta
            if mark not in by_mark:
                by_mark[mark] = state(np.flatnonzero(self.learned_seq > mark) if mark < self.seq else _NO_CELLS)
            cur.sent_seq_before[j] = self.sent_seq.get(j, -1)
            self.sent_seq[j] = self.seq
            out.append((j, by_mark[mark]))
        return out

    def _own_field(self) -> tuple[int, int, np.ndarray, np.ndarray]:
        """This robot's geodesic field for its links, when its known map is unchanged since the last diagram.

        ``(digest, node, tree, field)``: the digest of the graph of the last
        power diagram, this robot's node, and by ``field_format`` its
        shortest-path tree, compact (``FreeSpaceGraph.tree_code``, as uint8)
        or its field (the other one empty); or ``(0, -1, empty, empty)`` when
        this step's reading changed the map (the graph is rebuilt later;
        while exploring, maps change every step). The field is the one the
        power diagram of this step uses for this robot, so computing it here
        costs nothing extra unless a link's map delta changes the map again.
        """
        graph = self._graph
        if graph is None or graph.n_nodes == 0 or not self.config.share_fields:
            return 0, -1, _NO_TREE, _NO_FIELD
        node = int(graph.snap(self.pose_m)[0])
        if self.config.field_format == "full":
            return graph.digest, node, _NO_TREE, graph.own_field(node)
        return graph.digest, node, np.frombuffer(graph.tree_code(node), dtype=np.uint8), _NO_FIELD

    def _advance(self) -> list[Outgoing]:
        """Move through :data:`STEP_PROTOCOL` as far as what has arrived allows."""
        cur = self.cur
        out: list[Outgoing] = []
        while cur is not None and cur.phase is not Phase.DONE:
            after = STEP_PROTOCOL[cur.phase][1]
            if cur.phase is Phase.STATES:
                if not all((RobotState, j) in cur.got for j in self.links):
                    break
                out += self._after_states()
            elif cur.phase is Phase.HANDOFFS:
                if not all((LinkUpdate, j) in cur.got for j in self.links):
                    break
                self._after_handoffs()
            elif cur.phase is Phase.CORRECTOR:
                out += self._corrector()
                if not self._corrector_done():
                    break
                out += self._after_corrector()
            else:
                if self._checkpoints_missing():
                    break
                self._finish()
            cur.phase = after
        return out

    # ------------------------------------------------------ after STATES
    def _after_states(self) -> list[Outgoing]:
        """Every link's state is in: merge maps, power diagram, predict the PHD and route it (LinkUpdate)."""
        links = sorted(self.links)
        self._take_states(links)
        sites = plugins.Sites(
            ids=np.array([self.id] + links, dtype=np.int64),
            poses_m=np.array([self.pose_m] + [self.peers[j].pose_m for j in links]).reshape(-1, 2),
            nusc_U=np.array([self.nusc_U] + [self.peers[j].nusc_U for j in links]),
            strategies=np.array([self.strategy] + [self.peers[j].strategy for j in links], dtype=np.int64))
        radii = np.asarray(self.partition.radii_m(sites), dtype=float)
        if radii.shape != sites.ids.shape or not np.isfinite(radii).all():
            raise ValueError(f"partition {type(self.partition).__name__}: radii_m must be {len(sites.ids)} finite "
                             f"numbers [m], got {radii!r}")
        pairs = self._partition(links, sites, radii)
        introduce = self._introductions(links, sites.poses_m, pairs)
        new_w, new_held = self._predict()
        return self._route(links, new_w, new_held, introduce)

    def _take_states(self, links: list[int]) -> None:
        """Each link's pose, U, beta and strategy; its map delta into the known map; its sensor."""
        cur, g = self.cur, self.geometry
        for j in links:
            st: RobotState = cur.got[(RobotState, j)]
            self.peers[j] = Peer(np.array(st.pose_m), float(st.nusc_U), float(st.beta_m), int(st.strategy),
                                 self._planner_payload_of(j, st))
            self._integrate(np.asarray(st.map_cells, dtype=np.int64), np.asarray(st.map_states, dtype=np.int8))
            fov = _sorted_unique(np.asarray(st.fov_cells, dtype=np.int64))
            cur.sensors[j] = _Sensor(fov, np.asarray(st.measurements_m, dtype=float).reshape(-1, 2),
                                     fov.size * g.resolution_m**2)
        cur.corrector.order = sorted(cur.sensors)

    def _planner_payload_of(self, j: int, st: RobotState):
        """Link ``j``'s planner payload in its RobotState, validated by this robot's planner's payload type.

        None when it sends none, or sends one this robot cannot take (the
        reason is recorded): a bad payload never stops a step.
        """
        kind = self.planner.payload_type
        if not st.payload.size or kind is None:
            return None
        try:
            return unpack_payload(st.payload, "planner", kind)
        except ProtocolError as exc:
            self.record_rejection(f"robot {self.id}: refused robot {j}'s planner payload: {exc}")
            return None

    def _partition(self, links: list[int], sites: plugins.Sites, radii: np.ndarray) -> set:
        """The geodesic power diagram (Eq. 8) over self and links: ``owner``, cell neighbours ``N_i``.

        Returns the pairs ``(a, b)`` of robots whose cells share an edge.
        At step 0 the robot's initial holdings are its cell (module docstring).
        """
        cur, cfg, g = self.cur, self.config, self.geometry
        ids, poses = sites.ids, sites.poses_m
        graph = self._graph or self.graphs.graph(self.states, g)
        self._graph = graph
        # A link's own field, computed on the same known free space, is the one this robot would compute.
        link_nodes = graph.snap(poses[1:]).tolist() if cfg.share_fields and links else []  # one call for all
        for j, node in zip(links, link_nodes):
            st = cur.got[(RobotState, j)]
            if st.field_node < 0 or st.map_digest != graph.digest or node != st.field_node:
                continue
            if graph.has_field(st.field_node):
                cur.fields_kept.add(j)  # already here (the link did not move, or another link was there)
            elif graph.adopt_tree(st.field_node, st.field_tree.tobytes()) if st.field_tree.size else \
                    graph.adopt(st.field_node, st.field_m):
                cur.fields_from.add(j)
                self.fields_adopted += 1
        diagram = self.partition.diagram(graph, sites, radii)
        self._dist_self = diagram.own_field_m
        owner = diagram.owner.reshape(-1).copy()
        # Unknown cells (and known free cells no generator reaches): Euclidean power distance. After the
        # initial partition only the cells that can carry this robot's mass need an owner (free cells,
        # and the unknown cells it holds), so the cost follows its holdings, not the building.
        flat_states = self.states.reshape(-1)
        need = owner < 0
        if self.held.any():
            need &= (flat_states == FREE) | (self.held & (flat_states == UNKNOWN))
        else:
            need &= flat_states != OCCUPIED
        rest = np.flatnonzero(need)
        if rest.size:
            owner[rest] = ids[_euclidean_power_owner(g.cell_to_world(g.unflat(rest)), poses, radii)]
        self.owner = owner.reshape(g.shape)
        pairs = adjacent_pairs(diagram.owner)  # (a, b): cells of a and b share an edge
        self.neighbours = {b for a, b in pairs if a == self.id} & self.links
        if cur.step == 0 and not self.held.any():
            self.held[:] = owner == self.id  # the initial partition (module docstring)
            self.weights[:] = np.where(self.held, self.model.prior_per_cell, 0.0)
        return pairs

    def _introductions(self, links: list[int], poses: np.ndarray, pairs: set) -> dict[int, list[int]]:
        """Per link, the other links to introduce to it: cells that share an edge, or within link range."""
        nbr_list = sorted(self.neighbours)
        for a in nbr_list:  # two cell neighbours of one robot are often neighbours (a Delaunay triangle)
            for b in nbr_list:
                if a != b:
                    pairs.add((a, b))
        if len(links) > 1:
            lp = poses[1:]
            close = np.sum((lp[:, None] - lp[None]) ** 2, axis=-1) <= self.config.link_range_m**2
            for a, b in zip(*np.nonzero(close)):
                if a != b:
                    pairs.add((links[a], links[b]))
        introduce: dict[int, list[int]] = {j: [] for j in links}  # one pass over the pairs, not one per link
        for a, b in pairs:
            if a in introduce and b in self.links and b != self.id:
                introduce[a].append(b)
        return {j: sorted(bs) for j, bs in introduce.items()}

    def _predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Predict (Eq. 1, without birth) the mass this robot holds, in push form: K applied to its mass.

        Mass on unknown cells stays as it is. Returns the predicted mass
        per cell and where it is (which may now lie in other robots' cells).
        """
        g = self.geometry
        flat_states = self.states.reshape(-1)
        free = flat_states == FREE
        held_free = self.held & free
        w = np.where(held_free, self.weights, 0.0)
        pushed = self._kernels.push(self.model, free.reshape(g.shape), w, np.flatnonzero(held_free))
        unknown_held = self.held & (flat_states == UNKNOWN)
        return np.where(unknown_held, self.weights, 0.0) + pushed, unknown_held | (pushed > 0)

    def _route(self, links: list[int], new_w: np.ndarray, new_held: np.ndarray,
               introduce: dict[int, list[int]]) -> list[Outgoing]:
        """Keep what this robot owns (or nobody else does), hand the rest to its owner: one LinkUpdate per link."""
        cur, owner = self.cur, self.owner.reshape(-1)
        out: list[Outgoing] = []
        route = new_held & (owner != self.id) & (owner >= 0)
        keep = new_held & ~route
        kept = np.flatnonzero(keep)
        kept_cells = kept.astype(np.int32)
        routed = np.flatnonzero(route)
        routed_to = owner[routed]
        for j in links:
            cells = routed[routed_to == j]
            out.append((j, LinkUpdate(
                step=cur.step, sender=self.id, neighbour_ids=np.array(sorted(self.neighbours), dtype=np.int32),
                introduce_ids=np.array(introduce[j], dtype=np.int32),
                introduce_poses_m=np.array([self.peers[m].pose_m for m in introduce[j]], dtype=float).reshape(-1, 2),
                introduce_U=np.array([self.peers[m].nusc_U for m in introduce[j]], dtype=float),
                handoff_cells=cells.astype(np.int32), handoff_weights=new_w[cells],
                kept_cells=kept_cells, kept_weights_in_view=new_w[kept[_in_sorted(kept, cur.sensors[j].fov)]],
                attempt=cur.attempt)))
        self.held = keep
        cur.kept = keep
        self.weights = np.where(keep, new_w, 0.0)
        return out

    # ---------------------------------------------------- after HANDOFFS
    def _after_handoffs(self) -> None:
        """Merge the hand-offs (in sender order, so sums are reproducible), drop occupied cells, add birth."""
        cur = self.cur
        for j in sorted(self.links):
            h: LinkUpdate = cur.got[(LinkUpdate, j)]
            cells = np.asarray(h.handoff_cells, dtype=np.int64)
            np.add.at(self.weights, cells, np.asarray(h.handoff_weights))
            self.held[cells] = True
        occupied = self.states.reshape(-1) == OCCUPIED
        self.weights[occupied] = 0.0
        self.held[occupied] = False
        self.weights[self._birth_cells()] += self.model.birth_per_step

    def _birth_cells(self) -> np.ndarray:
        """Where this robot adds the birth b(x) of Eq. (1): once per cell across the team.

        A free cell it holds and owns in its own diagram, unless a link kept
        it too (while two diagrams disagree, two robots can own one cell)
        and the link's id is lower or this robot only received the cell. A
        cell it holds but does not own (routed to it by a diagram that
        disagrees with its own; it goes on next step) gets its birth from
        the robot that owns it.
        """
        cur = self.cur
        born = self.held & (self.states.reshape(-1) == FREE) & (self.owner.reshape(-1) == self.id)
        for j in sorted(self.links):
            theirs = np.asarray(cur.got[(LinkUpdate, j)].kept_cells, dtype=np.int64)
            # A cell kept by a link: its birth is the link's if the link's id is lower or this robot
            # only received the cell (a kept cell beats a received one).
            born[theirs[(j < self.id) | ~cur.kept[theirs]]] = False
        return born

    # ------------------------------------------------------------ corrector
    def _held_cells(self) -> np.ndarray:
        return np.flatnonzero(self.held & (self.states.reshape(-1) == FREE))

    def _touches(self, s: _Sensor) -> bool:
        return bool(s.fov.size) and bool(self.held[s.fov].any())

    def _corrector(self) -> list[Outgoing]:
        """Apply the sensors of the iterated corrector (Eq. 2) as far as the normalisers allow.

        The rules per sensor are the table of :class:`_CorrectorState`.
        """
        c = self.cur.corrector
        out: list[Outgoing] = []
        if c.held_cells is None:
            c.held_cells = self._held_cells()
        cells = c.held_cells
        while c.cursor < len(c.order):
            sid = c.order[c.cursor]
            s = self.cur.sensors[sid]
            if len(s.Z) == 0:
                eta = np.zeros(0)  # Eq. (2) is the factor 1 - p_d on F_s
            elif sid != self.id:  # a link's
                if sid not in c.partials_sent:
                    part = phdlib.partial_normalisers(self.model, cells, self.weights[cells], s.fov, s.Z)
                    out.append((sid, PartialNormaliser(step=self.cur.step, sender=self.id, sensor=sid,
                                                       eta_partial=part, holds_fov_cells=self._touches(s),
                                                       attempt=self.cur.attempt)))
                    c.partials_sent.add(sid)
                if not self._touches(s):
                    c.cursor += 1
                    continue
                if sid not in c.totals_in:
                    return out  # wait for the sensing robot's total
                eta = np.asarray(c.totals_in[sid].eta)
            else:  # its own
                if c.own_partial is None:
                    c.own_partial = phdlib.partial_normalisers(self.model, cells, self.weights[cells], s.fov, s.Z)
                if c.own_eta is None:
                    if not all(j in c.partials_in for j in self.links):
                        return out  # wait for every link's share
                    out += self._send_total(s)
                eta = c.own_eta
            if cells.size:
                self.weights[cells] = phdlib.apply_update(self.model, cells, self.weights[cells], s.fov, s.Z, eta)
            c.cursor += 1
        return out

    def _send_total(self, s: _Sensor) -> list[Outgoing]:
        """This robot's own sensor: sum every share (in id order), Eq. (2)'s total, to the links holding F_s."""
        c = self.cur.corrector
        summed = c.own_partial.copy()
        for j in sorted(self.links):
            summed = summed + np.asarray(c.partials_in[j].eta_partial)
        c.own_eta = phdlib.total_normalisers(self.model, s.area_m2, s.Z, summed)
        total = TotalNormaliser(step=self.cur.step, sender=self.id, eta=c.own_eta, attempt=self.cur.attempt)
        return [(j, total) for j in sorted(self.links) if c.partials_in[j].holds_fov_cells]

    def _corrector_done(self) -> bool:
        """Every sensor applied, and every normaliser of the step sent and received (none arrives late)."""
        cur = self.cur
        c = cur.corrector
        if c.cursor < len(c.order):
            return False
        own = cur.sensors.get(self.id)
        if own is not None and len(own.Z) and c.own_eta is None:
            return False
        return all(j in c.totals_in for j in self.links if len(cur.sensors[j].Z) and self._touches(cur.sensors[j]))

    # -------------------------------------------------------------- planner
    def _after_corrector(self) -> list[Outgoing]:
        """The corrector is done: NUSC, Algorithm 1, the links of the next step and their Checkpoint."""
        cur = self.cur
        self.nusc_U = self._nusc()
        cur.waypoint_m = self._plan()
        cur.neighbours = tuple(sorted(self.neighbours))
        self._update_links()
        # The mirror for the next step's links: the mass this robot begins the next step with.
        held = np.flatnonzero(self.held)
        cur.next_links = tuple(sorted(self.links))
        cp = Checkpoint(step=cur.step + 1, sender=self.id, link_ids=np.array(cur.next_links, dtype=np.int32),
                        cells=held.astype(np.int32), weights=self.weights[held], attempt=cur.attempt)
        return [(j, cp) for j in cur.next_links]

    def _checkpoints_missing(self) -> list[int]:
        """The links of the next step whose Checkpoint of it has not come (this step's try).

        The cell neighbours' are the PHD at the border (the estimates); every
        link's is its mirror, which a death in the next step may need.
        """
        nxt = self.cur.step + 1
        return [j for j in self.cur.next_links if not ((m := self.mirrors.get(j)) is not None and m.step == nxt)]

    def _finish(self) -> None:
        """Estimates, one per target across the team, and the step's result.

        Each robot extracts from the PHD it holds plus its cell neighbours'
        PHD near its cells (their Checkpoint: after this step's corrector),
        and reports only the peaks in its own cells. A target whose mass is
        split by a cell border thus gives one estimate, by the robot that
        holds its peak, with the mass of both sides.
        """
        cur, cfg, g = self.cur, self.config, self.geometry
        cells, weights, own_cells = self.estimate_input()
        pos, mass = phdlib.extract_estimates(g, cells, weights, min_mass=cfg.estimate_min_mass, owned_cells=own_cells)
        cur.result = StepResult(
            step=cur.step,
            command=MotionCommand(step=cur.step, robot=self.id, waypoint_m=np.asarray(cur.waypoint_m, dtype=float),
                                  attempt=cur.attempt),
            estimates=TargetEstimates(step=cur.step, sender=self.id, positions_m=pos.reshape(-1, 2),
                                      weights=np.asarray(mass, dtype=float), attempt=cur.attempt),
            strategy=self.strategy, goal_m=self.goal_m.copy(), beta_m=self.beta_m, nusc_U=float(self.nusc_U),
            links=cur.links_at_start, neighbours=cur.neighbours, next_links=cur.next_links,
            fields_used=tuple(sorted(cur.fields_from | cur.fields_kept)))

    def estimate_input(self, halo_m: float = _ESTIMATE_HALO_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the estimates are extracted from: ``(cells, weights, own_cells)``.

        The known free cells this robot holds, then its cell neighbours'
        (their Checkpoint of this step) within ``halo_m`` of them; the
        estimates are the peaks among ``own_cells``.
        """
        g = self.geometry
        free = self.states.reshape(-1) == FREE
        own = self.held & free
        own_cells = np.flatnonzero(own)
        near = _near(own_cells, g.shape, int(math.ceil(halo_m / g.resolution_m)))
        cells, weights = [own_cells], [self.weights[own]]
        for j in sorted(self.neighbours):
            m = self.mirrors[j]
            c = np.asarray(m.cells, dtype=np.int64)
            keep = free[c] & near(c) & ~self.held[c]
            cells.append(c[keep])
            weights.append(np.asarray(m.weights)[keep])
        return np.concatenate(cells), np.concatenate(weights), cells[0]

    def _nusc(self) -> float:
        """U_i, Eqs. (5)-(7), over the whole field of view F_i of this step.

        The cells of F_i this robot holds carry their updated PHD; the cells
        of F_i its links hold carry the PHD each link announced in its
        LinkUpdate of this step (predicted, before birth and the corrector:
        their update happens at the link, after the exchange).
        """
        cur, cfg = self.cur, self.config
        fov = cur.sensors[self.id].fov
        view = [self.weights[fov[self.held[fov]]]]
        for j in sorted(self.links):
            lu = cur.got.get((LinkUpdate, j))
            if lu is not None and lu.kept_weights_in_view.size:
                view.append(np.asarray(lu.kept_weights_in_view))  # (its kept cells in F_i, _check_content)
        return planner.nusc(np.concatenate(view), cfg.p_d, cfg.nusc_mu)[2]

    def _initial_nusc(self) -> float:
        """U_i before the first diagram (the initialisation of Algorithm 1): from the uniform prior over F_i
        updated by this robot's first measurements alone (Eq. 2 with one sensor), which any robot can
        compute by itself, so the step-0 power diagram is weighted by what each robot sees."""
        r, model = self.cur.reading, self.model
        seen = np.asarray(r.seen_cells, dtype=np.int64)
        fov = np.sort(seen[np.asarray(r.seen_states) == FREE])
        Z = np.asarray(r.detections_m, dtype=float).reshape(-1, 2)
        in_view = np.zeros(self.geometry.size, dtype=bool)
        in_view[fov] = True
        prior = np.where(in_view, model.prior_per_cell, 0.0).reshape(self.geometry.shape)
        w = phdlib.update_grid(model, in_view.reshape(self.geometry.shape), prior, fov, Z).reshape(-1)[fov]
        return planner.nusc(w, self.config.p_d, self.config.nusc_mu)[2]

    def _plan(self) -> np.ndarray:
        """The planner's goal (Algorithm 1 for the built-in, :mod:`agents.plugins`) and the next waypoint toward
        it along the geodesic path [m]; beta, the strategy and the payload it tells the links next step."""
        cfg, graph, dist_self = self.config, self._graph, self._dist_self
        view = plugins.PlanInput(
            step=self.cur.step, robot=self.id, pose_m=self.pose_m, geometry=self.geometry, states=self.states,
            cell=(self.owner == self.id) & (self.states == FREE), graph=graph, distance_m=dist_self,
            neighbours=tuple(plugins.NeighbourPlan(j, p.pose_m, p.beta_m, p.strategy, p.planner_payload)
                             for j in sorted(self.neighbours) for p in (self.peers[j],)),
            config=cfg, phd_source=self.phd_grid)
        plan = plugins.check_plan(self.planner.plan(view), self.planner, self.cur.step)
        self.beta_m, self.strategy, self.planner_payload = plan.beta_m, int(plan.strategy), plan.payload
        self.goal_m = np.asarray(plan.goal_m, dtype=float)
        return next_waypoint(graph, self.pose_m, self.goal_m, cfg.max_speed_mps * cfg.dt_s, dist_self)

    def _update_links(self) -> None:
        """Links for the next step (module docstring): keep cell neighbours either way, add introductions."""
        cur = self.cur
        keep = set()
        introduced = set()
        for j in sorted(self.links):
            lu: LinkUpdate = cur.got[(LinkUpdate, j)]
            close = np.linalg.norm(self.peers[j].pose_m - self.pose_m) <= self.config.link_range_m
            if close or j in self.neighbours or self.id in set(lu.neighbour_ids.tolist()):
                self.justified[j] = cur.step
            if cur.step - self.justified.get(j, -math.inf) <= self.config.link_hold_steps:
                keep.add(j)
            introduce_ids = lu.introduce_ids.tolist()
            strangers = [m for m in introduce_ids if not self.of_team(m)]
            if strangers:  # no process runs them: linked, this robot would wait for their messages for ever
                text = (f"robot {self.id}: ignored robot {j}'s introduction of {len(strangers)} robots not of the "
                        f"team: {strangers[:5]}")
                log.debug(text)
                self.record_rejection(text)
            for m, pose, u in zip(introduce_ids, lu.introduce_poses_m, lu.introduce_U):
                if strangers and not self.of_team(m):
                    continue
                # An introduction also keeps an existing link (no link that is dropped and re-introduced
                # every other step, during which the two diagrams would disagree).
                if m != self.id and m not in self.dead:
                    introduced.add(m)
                    self.justified[m] = cur.step
                    if m not in self.links:
                        self.peers[m] = Peer(np.array(pose), float(u), math.inf, 0)
        self.links = (keep | introduced) - self.dead
        for j in [j for j in self.justified if j not in self.links]:
            del self.justified[j]
        for j in list(self.peers):
            if j not in self.links:
                self.peers.pop(j)

    # ------------------------------------------------------------ accessors
    def layers(self) -> dict:
        """What this robot used in its last step, for the recording: P_i, l_i, F_i and its PHD."""
        own = (self.owner == self.id) & (self.states == FREE) if self.owner is not None \
            else np.zeros(self.geometry.shape, bool)
        frontier = np.flatnonzero((planner.frontier_mask(self.states) & own).ravel())
        cur = self.cur
        fov = cur.sensors[self.id].fov if cur is not None and self.id in cur.sensors else np.zeros(0, np.int64)
        return {"own": own, "frontier": frontier, "fov": fov, "phd": self.phd_grid()}

    def phd_grid(self) -> np.ndarray:
        """The PHD mass this robot holds on known free cells, as an (ny, nx) grid."""
        free_held = self.held & (self.states.reshape(-1) == FREE)
        return np.where(free_held, self.weights, 0.0).reshape(self.geometry.shape)


_EUCLIDEAN_BLOCK = 1 << 20  # powers [m^2] computed at once by _euclidean_power_owner (8 MB)


def _euclidean_power_owner(centres_m: np.ndarray, poses_m: np.ndarray, radii_m: np.ndarray) -> np.ndarray:
    """For each point ``(M, 2)`` [m], the index of the generator ``(k, 2)`` [m] of least Euclidean power
    ``|x - q|^2 - r^2``, the first in generator order among equal ones (``np.argmin`` of the ``(k, M)``
    powers). Past ``_EUCLIDEAN_BLOCK`` powers it is worked out one generator at a time, so that no
    ``(k, M)`` array is made: at step 0 the points are every unknown cell of the map and the generators
    every link (all N - 1 robots when the fleet starts together)."""
    if len(poses_m) * len(centres_m) <= _EUCLIDEAN_BLOCK:
        power = np.sum((centres_m[None] - poses_m[:, None]) ** 2, axis=-1) - (radii_m**2)[:, None]
        return np.argmin(power, axis=0)
    best = np.sum((centres_m - poses_m[0]) ** 2, axis=-1) - radii_m[0] ** 2
    first = np.zeros(len(centres_m), dtype=np.int64)
    for k in range(1, len(poses_m)):
        power = np.sum((centres_m - poses_m[k]) ** 2, axis=-1) - radii_m[k] ** 2
        better = power < best
        best[better] = power[better]
        first[better] = k
    return first


def _near(cells: np.ndarray, shape: tuple[int, int], reach: int):
    """``near(c)``: which flat cells ``c`` lie within ``reach`` cells (Chebyshev: the square of side
    ``2 reach + 1``) of one of ``cells``: the binary dilation of ``cells`` by a 3x3 square ``reach``
    times, computed on their bounding box grown by ``reach`` (no cell outside it is that near)."""
    ny, nx = shape
    if cells.size == 0:
        return lambda c: np.zeros(np.shape(c), dtype=bool)
    y, x = np.divmod(cells, nx)
    y0, x0 = max(int(y.min()) - reach, 0), max(int(x.min()) - reach, 0)
    y1, x1 = min(int(y.max()) + reach + 1, ny), min(int(x.max()) + reach + 1, nx)
    box = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    box[y - y0, x - x0] = True
    if reach > 0:
        box = ndimage.binary_dilation(box, iterations=reach, structure=np.ones((3, 3), bool))

    def near(c: np.ndarray) -> np.ndarray:
        cy, cx = np.divmod(c, nx)
        inside = (cy >= y0) & (cy < y1) & (cx >= x0) & (cx < x1)
        out = np.zeros(c.shape, dtype=bool)
        out[inside] = box[cy[inside] - y0, cx[inside] - x0]
        return out

    return near


def _sorted_unique(cells: np.ndarray) -> np.ndarray:
    """``np.unique(cells)``, without the sort when ``cells`` is already strictly increasing (as sent)."""
    if cells.size < 2 or bool(np.all(cells[1:] > cells[:-1])):
        return cells
    return np.unique(cells)


def _in_sorted(values: np.ndarray, sorted_cells: np.ndarray) -> np.ndarray:
    """``np.isin(values, sorted_cells)`` for an increasing ``sorted_cells`` (a sensor's view): one binary
    search per value instead of sorting both."""
    if sorted_cells.size == 0:
        return np.zeros(np.shape(values), dtype=bool)
    at = np.minimum(np.searchsorted(sorted_cells, values), sorted_cells.size - 1)
    return sorted_cells[at] == values
