"""One robot's sans-I/O core: Algorithm 1 of the paper with the distributed PHD filter.

In go the robot's own :class:`SensorReading` and the messages its linked
neighbours address to it; out come messages addressed to linked neighbours,
its target estimates and its motion command. The core never touches a
clock, a socket or a random generator; the Zenoh process and the in-memory
router (``agents.router``) drive the same code.

The core binds the parts of a step, each a module that reads like the
paper's section it implements:

==========================  ===========================================================
:mod:`agents.step`          the step protocol: phases, what each waits for, tries
:mod:`agents.maprelay`      the explored map and the map deltas to each link
:mod:`agents.links`         who talks to whom (cell neighbours, link range, introductions)
:mod:`agents.partition`     the power diagram (Eq. 8), and the partition plug-ins
:mod:`agents.holdings`      the PHD a robot holds: prediction, hand-offs, birth, mirrors
:mod:`agents.corrector`     the distributed iterated corrector (Eq. 2)
:mod:`agents.planner`       NUSC (Eqs. 5-7) and Algorithm 1 (Eqs. 9-12), the planner plug-ins
==========================  ===========================================================

One step, in phases (:data:`agents.step.STEP_PROTOCOL`):

1. STATES, ``RobotState``: pose, NUSC U, beta, strategy, neighbour list, the
   map delta, this step's field of view and detections, its own geodesic
   field when the map did not change (a link with the same known free space
   takes it instead of computing it), and the plug-ins' payloads. Then the
   power diagram over self and links.
2. HANDOFFS, ``LinkUpdate``: the sender's cell neighbours and introductions,
   and the predicted PHD (Eq. 1) of every cell it held that the receiver
   now owns (the hand-off).
3. CORRECTOR, ``PartialNormaliser`` / ``TotalNormaliser``: the iterated
   corrector (Eq. 2) over the sensors of self and links in increasing id.
4. Locally: NUSC over the whole field of view (the links' part from their
   LinkUpdate), the plan, the next waypoint, the links of the next step;
   then the ``Checkpoint`` (the mass it holds now) to those links.
5. ESTIMATES, ``Checkpoint``: with the checkpoints of all its links of the
   next step in, the robot extracts its estimates from its own PHD plus
   theirs near its cells and reports only the peaks it holds.

Algorithm 1 starts from a power diagram weighted by each robot's C_max
over its field of view, from the uniform prior: a robot's step-0 U_i is
that of the prior over its F_i updated by its own first measurements alone
(which any robot can compute by itself). No beta has been relayed at step
0: a robot without a frontier in its cell takes the distance to the nearest
frontier of its own known map instead.

Tries, deaths mid-step and the mirrors that keep a dead robot's mass are
told once, in ``docs/design.md``: a step tried again starts from the
robot's :class:`Knowledge` as it began the step (:class:`agents.step.StepStart`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from agents import planner, plugins, step as protocol
from agents.config import RobotConfig
from agents.corrector import IteratedCorrector
from agents.geodesic import FreeSpaceGraph, GraphCache, next_waypoint, snap_window, widened, window_holds
from agents.holdings import ESTIMATE_HALO_M, Mirror, in_sorted, mirror_holders, sorted_unique
from agents.links import Links, Peer, introductions, update_links
from agents.maprelay import KnownMap
from agents.partition import adjacent_pairs, cell_owners
from agents.step import Outgoing, Phase, Sensor, StepResult, StepStart, StepState, epoch
from protocol.codec import pack_payloads, unpack_payload
from protocol.errors import ProtocolError
from protocol.grid import FREE, GridGeometry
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

__all__ = ["Knowledge", "Peer", "Phase", "RobotCore", "StepResult", "STEP_PROTOCOL", "REJECTIONS_KEPT"]

STEP_PROTOCOL = protocol.STEP_PROTOCOL

log = logging.getLogger("scout.robot")

_NO_FIELD = np.zeros(0)
_NO_FIELD.flags.writeable = False
_NO_TREE = np.zeros(0, dtype=np.uint8)
_NO_TREE.flags.writeable = False

#: How many of its latest rejections (ignored messages, with their reason) a robot keeps; it counts all.
REJECTIONS_KEPT = 100


@dataclass
class Knowledge:
    """Everything a step changes in a robot: what a step that is tried again is restored to.

    The rest of a :class:`RobotCore` is fixed for the run (its id, settings,
    plug-ins, caches of pure functions), belongs to the step itself
    (``cur``, ``early``) or to the run's record (its rejections).
    """

    map: KnownMap
    links: Links
    filter: plugins.TargetFilter  # the targets it holds (the grid PHD for the built-in) and its links' mirrors
    pose_m: np.ndarray
    nusc_U: float
    beta_m: float
    strategy: int
    goal_m: np.ndarray
    planner_payload: object  # what the planner tells the links in the next RobotState (None: nothing)
    planner_wire: np.ndarray  # the same, packed (checked when the planner made it)
    owner: np.ndarray | None  # the owner of every cell in the last diagram (flat ids, -1: none)
    graph: FreeSpaceGraph | None  # the known free space of the last diagram (None: the map changed since)
    dist_self: np.ndarray | None  # this robot's geodesic field in the last diagram [m]
    started: bool = False
    dist_self_limit_m: float = math.inf  # how far dist_self was searched (a cell horizon's; inf: everywhere)
    fields_adopted: int = 0  # over the run: links' distance fields used (a Dijkstra saved each)

    def copy(self) -> Knowledge:
        # Arrays that are only ever replaced (pose, goal, owner, field) and the graph (it only caches
        # distance fields in place, which are the same whoever computed them) are kept as they are.
        return dataclasses.replace(self, map=self.map.copy(), links=self.links.copy(), filter=self.filter.copy())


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
        flt = plugins.resolve("filter", cfg.filter)(cfg, geometry)
        self.k = Knowledge(
            map=KnownMap.unknown(geometry), links=Links(), filter=flt,
            pose_m=np.zeros(2), nusc_U=planner.nusc(np.array([flt.prior_view_mass]), cfg.p_d, cfg.nusc_mu)[2],
            beta_m=math.inf, strategy=0, goal_m=np.zeros(2), planner_payload=None, planner_wire=pack_payloads({}),
            owner=None, graph=None,
            dist_self=None)
        self.cur: StepState | None = None
        self.early: list = []  # messages of the next step that arrived before it began
        self.rejected: deque[str] = deque(maxlen=REJECTIONS_KEPT)  # the latest ignored messages, why (logged)
        self.rejections = 0  # every message ignored over the run
        self.graphs = graphs or GraphCache()  # shared with the other robots of this process, if it runs several
        self._at_step_start: StepStart | None = None  # what this robot began its current step with

    # ------------------------------------------------------- what it knows
    states = property(lambda self: self.k.map.states, doc="The explored map, (ny, nx) int8.")
    target_filter = property(lambda self: self.k.filter, doc="Its target filter (agents.plugins.TargetFilter).")
    weights = property(lambda self: self.k.filter.weights, doc="Target mass per cell (flat; only where held).")
    held = property(lambda self: self.k.filter.held, doc="The cells it holds (flat, bool).")
    mirrors = property(lambda self: self.k.filter.mirrors, doc="Each link's latest Checkpoint (Mirror).")
    mass_adopted = property(lambda self: self.k.filter.mass_adopted, doc="Mass taken over from dead robots.")
    model = property(lambda self: self.k.filter.model, doc="The grid PHD's model (the built-in filter).")
    links = property(lambda self: self.k.links.links, doc="The links L_i of the current step.")
    neighbours = property(lambda self: self.k.links.neighbours, doc="The cell neighbours N_i.")
    peers = property(lambda self: self.k.links.peers, doc="What each link last said of itself (Peer).")
    dead = property(lambda self: self.k.links.dead, doc="The robots the world retired.")
    sent_seq = property(lambda self: self.k.map.sent_seq, doc="Per link, the map changes already sent.")
    pose_m = property(lambda self: self.k.pose_m, doc="Its position [m].")
    goal_m = property(lambda self: self.k.goal_m, doc="The planner's last goal [m].")
    nusc_U = property(lambda self: self.k.nusc_U, doc="Its NUSC U (Eqs. 5-7).")
    beta_m = property(lambda self: self.k.beta_m, doc="Its frontier distance beta [m].")
    strategy = property(lambda self: self.k.strategy, doc="Its strategy of the last step (0: none yet).")
    planner_payload = property(lambda self: self.k.planner_payload, doc="The planner's payload for the links.")
    fields_adopted = property(lambda self: self.k.fields_adopted, doc="Links' fields used over the run.")

    @property
    def owner(self) -> np.ndarray | None:
        """The owner of every cell in the last diagram, (ny, nx) ids (-1: none; None before the first)."""
        return None if self.k.owner is None else self.k.owner.reshape(self.geometry.shape)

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
        k, early, start = self.k, list(self.early), self._at_step_start
        try:
            return self._start_step(reading)
        except Exception:
            made = self._at_step_start
            self.cur, self.early, self._at_step_start = cur, early, start
            if self.k is not k:  # a try again replaced it: the Knowledge of before the call is intact
                self.k = k
            elif made is not start:  # a new step changed it in place: back to the copy taken as it began
                self.k = made.knowledge.copy()
            raise

    def _start_step(self, reading: SensorReading) -> list[Outgoing]:
        cur = self.cur
        if cur is not None and reading.step == cur.step:  # a later try of it (start_step checked)
            start = self._at_step_start
            assert start.step == cur.step, (start.step, cur.step)
            self.k = start.knowledge.copy()
            self.early = start.early + self.early  # (the messages of a later try that came early are kept)
            log.info("robot %d: tries step %d again", self.id, start.step)
        else:
            if cur is not None and cur.result is None:
                log.warning("robot %d: step %d abandoned unfinished", self.id, cur.step)
            self._at_step_start = StepStart(reading.step, self.k.copy(), list(self.early))
        k = self.k
        self.cur = StepState(step=reading.step, reading=reading, attempt=int(reading.attempt),
                             corrector=IteratedCorrector(self.id, reading.step, int(reading.attempt)))
        k.pose_m = np.array(reading.pose_m, dtype=float)
        for j in sorted(int(j) for j in reading.retired):
            if j != self.id and j not in k.links.dead:
                self._retire(j)
        if not k.started:
            k.links.links = {int(j) for j in reading.radio_neighbours if int(j) != self.id} - k.links.dead
            k.started = True
            k.nusc_U = self._initial_nusc()
        elif self.config.link_discovery == "radio":  # (both ends hear the same symmetric list)
            k.links.links |= {int(j) for j in reading.radio_neighbours
                              if int(j) != self.id and self.of_team(int(j))} - k.links.dead
        self._integrate(np.asarray(reading.seen_cells, dtype=np.int64), np.asarray(reading.seen_states, dtype=np.int8))
        self.cur.links_at_start = tuple(sorted(k.links.links))
        for j in [j for j in k.filter.mirrors if j not in k.links.links]:
            k.filter.mirrors.pop(j)  # not linked this step: its own links hold its Checkpoint
        out = self._send_states()
        early, self.early = self.early, []
        now = (self.cur.step, self.cur.attempt)
        for msg in early:
            if epoch(msg) >= now:  # (a message of an abandoned try is dropped)
                out += self.receive(msg)
        out += protocol.advance(self)
        return out

    def receive(self, msg) -> list[Outgoing]:
        """A message addressed to this robot; bad or unexpected ones are ignored with a logged reason."""
        sender = getattr(msg, "sender", None)
        if not self.of_team(sender):
            return self._reject(msg, f"sender {sender} is not a robot of the team")
        cur = self.cur
        at = epoch(msg)
        if cur is None or at > (cur.step, cur.attempt):
            # A neighbour already in the next step or try (or before our first step): keep it for then.
            if cur is not None and at[0] > cur.step + 1:
                return self._reject(msg, f"future step {at[0]} (now {cur.step})")
            if len(self.early) < 64 * max(1, len(self.links)):
                self.early.append(msg)
                return []
            return self._reject(msg, "too many early messages")
        if at != (cur.step, cur.attempt):
            return self._reject(msg, f"stale step {at[0]} try {at[1]} (now {cur.step} try {cur.attempt})")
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
            bad = cur.corrector.take_partial(msg, self._share_payload_of(msg))
        elif isinstance(msg, TotalNormaliser):
            bad = cur.corrector.take_total(msg)
        elif (type(msg), sender) in cur.got:
            bad = f"duplicate {type(msg).KIND}"
        else:
            cur.got[(type(msg), sender)] = msg
        if bad:
            return self._reject(msg, bad)
        return protocol.advance(self)

    def _checkpoint(self, msg: Checkpoint) -> list[Outgoing]:
        """A link's mass as it begins step ``msg.step`` (sent in this step and try): its mirror."""
        if msg.sender == self.id or msg.sender in self.dead:
            return self._reject(msg, "checkpoint from itself or from a robot that died")
        bad = self._check_content(msg)
        if bad:
            return self._reject(msg, bad)
        payload = self._payload_of(msg, "filter", self.target_filter.payload_type)
        self.k.filter.mirrors[msg.sender] = Mirror(msg.step, tuple(msg.link_ids.tolist()), msg.cells, msg.weights,
                                                   payload)
        if self.cur.phase is Phase.ESTIMATES:
            return protocol.advance(self)
        return []

    def _retire(self, dead: int) -> None:
        """Robot ``dead`` died before this step (the world retired it): it is never linked again, and if
        this robot is the lowest-id live robot of its links, it takes over the mass ``dead`` began the
        step with (its mirror: ``dead``'s Checkpoint of this step, which every link of the step has)."""
        lk = self.k.links
        lk.dead.add(dead)
        if dead in lk.links or dead in lk.neighbours:
            log.warning("robot %d: neighbour %d lost", self.id, dead)
        lk.drop(dead)
        step = self.mirrors[dead].step if dead in self.mirrors else None
        mass = self.k.filter.adopt(dead, self.id, lambda j: j not in lk.dead and self.of_team(j))
        if mass is not None:
            log.info("robot %d: takes over the PHD mass %.3f of robot %d (its mirror of step %d)",
                     self.id, mass, dead, step)

    def _unlinked(self, msg: Unlink) -> list[Outgoing]:
        """Robot ``msg.sender`` is not linked to us this step: stop waiting for it (links stay symmetric)."""
        j, cur = msg.sender, self.cur
        if j not in self.links or (RobotState, j) in cur.got:
            return self._reject(msg, "unlink from a robot that is not a link, or that sent its state")
        log.info("robot %d: robot %d is not linked to it in step %d", self.id, j, cur.step)
        self.k.map.sent_seq[j] = cur.sent_seq_before.get(j, -1)  # it dropped our state: its delta is still due
        if cur.phase >= Phase.ESTIMATES:  # (our links are those of the next step now: j is not one)
            cur.next_links = tuple(k for k in cur.next_links if k != j)
        self.k.links.drop(j)
        return protocol.advance(self)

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
        return protocol.waiting_for(self)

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
        return self.k.filter.mass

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

    def _refuse(self, text: str) -> None:
        log.debug(text)  # the shell logs rejections, rate-limited (a flood of them must not flood the log)
        self.record_rejection(text)

    def _reject(self, msg, reason: str) -> list[Outgoing]:
        self._refuse(f"robot {self.id}: ignored {getattr(type(msg), 'KIND', type(msg).__name__)} from "
                     f"{getattr(msg, 'sender', '?')}: {reason}")
        return []

    def _check_content(self, msg) -> str:
        n = self.geometry.size
        for name in ("map_cells", "handoff_cells", "fov_cells", "kept_cells", "cells"):
            cells = getattr(msg, name, None)
            if cells is not None and cells.size and int(cells.max()) >= n:
                return f"{name} outside the grid"
        if isinstance(msg, PartialNormaliser):
            mine = self.cur.sensors.get(self.id)
            if mine is not None and msg.eta_partial.size != len(mine.Z) * self.k.filter.share_columns:
                return "partial normalisers do not match my measurements"
        if isinstance(msg, LinkUpdate):
            mine = self.cur.sensors.get(self.id)
            in_view = int(in_sorted(msg.kept_cells, mine.fov).sum()) if mine is not None else 0
            if msg.kept_weights_in_view.size != in_view:
                return f"{msg.kept_weights_in_view.size} kept weights for {in_view} kept cells in my view"
        if isinstance(msg, TotalNormaliser):
            s = self.cur.sensors.get(msg.sender)
            if s is not None and msg.eta.size != len(s.Z) * self.k.filter.total_columns:
                return "total normalisers do not match the sensor's measurements"
        return ""

    # ----------------------------------------------------------------- map
    def _integrate(self, cells: np.ndarray, states: np.ndarray) -> None:
        """Grow-only union into the known map; a cell that became (or stopped being) free inside the free-space
        graph's window drops the graph (rebuilt when needed)."""
        freed = self.k.map.integrate(cells, states)
        if freed.size and self.k.graph is not None and self.k.graph.touches(freed):
            self.k.graph = None

    # ------------------------------------------------- the step's phases
    def states_in(self) -> bool:
        return self.cur.all_in(RobotState, self.links)

    def states_missing(self) -> list[tuple[int, str]]:
        return self.cur.missing(RobotState, self.links)

    def handoffs_in(self) -> bool:
        return self.cur.all_in(LinkUpdate, self.links)

    def handoffs_missing(self) -> list[tuple[int, str]]:
        return self.cur.missing(LinkUpdate, self.links)

    def corrector(self) -> list[Outgoing]:
        return self.cur.corrector.run(self.k.filter, self.cur.sensors, self.links, self.states)

    def corrector_done(self) -> bool:
        return self.cur.corrector.done(self.cur.sensors, self.links, self.k.filter)

    def normalisers_missing(self) -> set[tuple[int, str]]:
        return self.cur.corrector.missing(self.cur.sensors, self.links, self.k.filter)

    def checkpoints_in(self) -> bool:
        return not self.checkpoints_missing()

    def checkpoints_missing(self) -> list[tuple[int, str]]:
        """The links of the next step whose Checkpoint of it has not come (this step's try).

        The cell neighbours' are the PHD at the border (the estimates); every
        link's is its mirror, which a death in the next step may need.
        """
        nxt = self.cur.step + 1
        return [(j, Checkpoint.KIND) for j in self.cur.next_links
                if not ((m := self.mirrors.get(j)) is not None and m.step == nxt)]

    # ------------------------------------------------------ STATES: send, then
    def _send_states(self) -> list[Outgoing]:
        """This robot's RobotState to each link: one message per map-delta mark (module docstring, 1)."""
        cur, k = self.cur, self.k
        out: list[Outgoing] = []
        nb = sorted(j for j in k.links.neighbours if j in k.links.peers)
        ids = np.array(nb, dtype=np.int32)
        poses = np.array([k.links.peers[j].pose_m for j in nb], dtype=float).reshape(-1, 2)
        us = np.array([k.links.peers[j].nusc_U for j in nb], dtype=float)
        flat = k.map.states.reshape(-1)
        r, g = cur.reading, self.geometry
        seen = np.asarray(r.seen_cells, dtype=np.int64)
        fov = np.sort(seen[np.asarray(r.seen_states) == FREE])
        Z = np.asarray(r.detections_m, dtype=float).reshape(-1, 2)
        cur.sensors[self.id] = Sensor(fov, Z, fov.size * g.resolution_m**2)
        fov_wire = fov.astype(np.int32)
        digest, node, tree, field_m = self._own_field()
        payload = k.planner_wire

        def state(cells: np.ndarray) -> RobotState:
            return RobotState(
                step=cur.step, sender=self.id, pose_m=k.pose_m.copy(), nusc_U=float(k.nusc_U),
                beta_m=float(k.beta_m), strategy=int(k.strategy),
                sensor_range_m=float(cur.reading.sensor_range_m), neighbour_ids=ids, neighbour_poses_m=poses,
                neighbour_U=us, map_cells=cells.astype(np.int32), map_states=flat[cells].astype(np.int8),
                fov_cells=fov_wire, measurements_m=Z, map_digest=digest, field_node=node, field_tree=tree,
                field_m=field_m, attempt=cur.attempt, payload=payload)

        # Peers often share a mark (every peer with nothing new shares the empty delta's), so a process
        # encodes the message once for all of them.
        by_mark: dict[int, RobotState] = {}
        for j in sorted(k.links.links):
            mark, cur.sent_seq_before[j] = k.map.send_to(j)
            if mark not in by_mark:
                by_mark[mark] = state(k.map.cells_since(mark))
            out.append((j, by_mark[mark]))
        return out

    def _own_field(self) -> tuple[int, int, np.ndarray, np.ndarray]:
        """This robot's geodesic field for its links, when its known map is unchanged since the last diagram.

        ``(digest, node, tree, field)``: the digest of the graph of the last
        power diagram, this robot's node, and by ``field_format`` its
        shortest-path tree, compact (``FreeSpaceGraph.tree_code``, as uint8)
        or its field (the other one empty); or ``(0, -1, empty, empty)`` when
        this step's reading made or unmade a free cell (the graph is rebuilt
        later; while exploring, that happens every step). The field is the one the
        power diagram of this step uses for this robot, so computing it here
        costs nothing extra unless a link's map delta changes the map again.
        """
        graph = self.k.graph
        if graph is None or graph.n_nodes == 0 or not self.config.fields_shared:
            return 0, -1, _NO_TREE, _NO_FIELD
        node = int(graph.snap(self.pose_m)[0])
        if self.config.field_format == "full":
            return graph.digest, node, _NO_TREE, graph.own_field(node)
        return graph.digest, node, np.frombuffer(graph.tree_code(node), dtype=np.uint8), _NO_FIELD

    def after_states(self) -> list[Outgoing]:
        """Every link's state is in: merge maps, power diagram, predict the PHD and route it (LinkUpdate)."""
        k = self.k
        links = sorted(k.links.links)
        self._take_states(links)
        sites = plugins.Sites(  # (new arrays: a partition may keep or change them)
            ids=np.array([self.id] + links, dtype=np.int64),
            poses_m=np.array([k.pose_m] + [k.links.peers[j].pose_m for j in links]).reshape(-1, 2),
            nusc_U=np.array([k.nusc_U] + [k.links.peers[j].nusc_U for j in links]),
            strategies=np.array([k.strategy] + [k.links.peers[j].strategy for j in links], dtype=np.int64))
        radii = np.asarray(self.partition.radii_m(sites), dtype=float)
        if radii.shape != sites.ids.shape or not np.isfinite(radii).all():
            raise ValueError(f"partition {type(self.partition).__name__}: radii_m must be {len(sites.ids)} finite "
                             f"numbers [m], got {radii!r}")
        pairs = self._partition(links, sites, radii)
        introduce = introductions(self.id, links, sites.poses_m, pairs, k.links.neighbours, self.config.link_range_m)
        prediction = k.filter.predict(k.map.states)
        return self._route(links, prediction, introduce)

    def _take_states(self, links: list[int]) -> None:
        """Each link's pose, U, beta, strategy and payload; its map delta into the known map; its sensor."""
        cur, g = self.cur, self.geometry
        for j in links:
            st: RobotState = cur.got[(RobotState, j)]
            self.peers[j] = Peer(np.array(st.pose_m), float(st.nusc_U), float(st.beta_m), int(st.strategy),
                                 self._payload_of(st, "planner", self.planner.payload_type))
            self._integrate(np.asarray(st.map_cells, dtype=np.int64), np.asarray(st.map_states, dtype=np.int8))
            fov = sorted_unique(np.asarray(st.fov_cells, dtype=np.int64))
            cur.sensors[j] = Sensor(fov, np.asarray(st.measurements_m, dtype=float).reshape(-1, 2),
                                    fov.size * g.resolution_m**2)
        cur.corrector.order = sorted(cur.sensors)

    def _payload_of(self, msg, role: str, kind):
        """The payload of plug-in ``role`` in ``msg``, validated by this robot's plug-in's payload type.

        None when it carries none, or one this robot cannot take (the reason
        is recorded): a bad payload never stops a step.
        """
        if not msg.payload.size or kind is None:
            return None
        try:
            return unpack_payload(msg.payload, role, kind)
        except ProtocolError as exc:
            self.record_rejection(f"robot {self.id}: refused robot {msg.sender}'s {role} payload: {exc}")
            return None

    def _share_payload_of(self, msg: PartialNormaliser):
        """The filter's payload of a link's share of this robot's sensor (None: none, or refused, the reason
        recorded, as :meth:`_payload_of`), checked against this robot's measurements."""
        flt = self.k.filter
        payload = self._payload_of(msg, "filter", flt.share_payload_type)
        if payload is None:
            return None
        why = flt.check_share(payload, self.cur.sensors[self.id].Z)
        if why:
            self.record_rejection(f"robot {self.id}: refused robot {msg.sender}'s share payload: {why}")
            return None
        return payload

    def _partition(self, links: list[int], sites: plugins.Sites, radii: np.ndarray) -> set:
        """The partition's diagram over self and links (Eq. 8 for the built-ins): owners, cell neighbours.

        Returns the pairs ``(a, b)`` of robots whose cells share an edge.
        At step 0 the robot's initial holdings are its cell (agents.holdings).
        """
        cur, cfg, k = self.cur, self.config, self.k
        window = self.partition.window(k.map.states, self.geometry, sites, radii) \
            if hasattr(self.partition, "window") else None  # (None: the whole known map)
        if k.graph is None or not window_holds(k.graph.window, window, self.geometry):
            k.graph = self.graphs.graph(k.map.states, self.geometry, widened(window, self.geometry))
        graph = k.graph
        # A link's own field, computed on the same known free space, is the one this robot would compute.
        link_nodes = graph.snap(sites.poses_m[1:]).tolist() if cfg.fields_shared and links else []  # one call
        for j, node in zip(links, link_nodes):
            st = cur.got[(RobotState, j)]
            if st.field_node < 0 or st.map_digest != graph.digest or node != st.field_node:
                continue
            if graph.has_field(st.field_node):
                cur.fields_kept.add(j)  # already here (the link did not move, or another link was there)
            elif graph.adopt_tree(st.field_node, st.field_tree.tobytes()) if st.field_tree.size else \
                    graph.adopt(st.field_node, st.field_m):
                cur.fields_from.add(j)
                k.fields_adopted += 1
        diagram = self.partition.diagram(graph, sites, radii)
        k.dist_self, k.dist_self_limit_m = diagram.own_field_m, diagram.own_limit_m
        k.owner = cell_owners(diagram, k.map.states, k.filter.held, self.geometry, sites.ids, sites.poses_m, radii,
                              cfg.cell_horizon_m)
        y0, y1, x0, x1 = graph.window  # (the diagram owns no cell outside its graph's window)
        pairs = adjacent_pairs(diagram.owner[y0:y1, x0:x1])  # (a, b): cells of a and b share an edge
        k.links.neighbours = {b for a, b in pairs if a == self.id} & k.links.links
        if cur.step == 0 and not k.filter.held.any():
            k.filter.take_initial(k.owner, self.id)
        return pairs

    def _route(self, links: list[int], prediction, introduce: dict[int, list[int]]) -> list[Outgoing]:
        """Keep what this robot owns (or nobody else does), hand the rest to its owner: one LinkUpdate per link."""
        cur, k = self.cur, self.k
        hand_offs = k.filter.hand_offs(prediction, k.owner, self.id, {j: cur.sensors[j].fov for j in links})
        neighbour_ids = np.array(sorted(k.links.neighbours), dtype=np.int32)
        out: list[Outgoing] = []
        for j in links:
            h = hand_offs[j]
            out.append((j, LinkUpdate(
                step=cur.step, sender=self.id, neighbour_ids=neighbour_ids,
                introduce_ids=np.array(introduce[j], dtype=np.int32),
                introduce_poses_m=np.array([self.peers[m].pose_m for m in introduce[j]], dtype=float).reshape(-1, 2),
                introduce_U=np.array([self.peers[m].nusc_U for m in introduce[j]], dtype=float),
                handoff_cells=h.handoff_cells, handoff_weights=h.handoff_weights, kept_cells=h.kept_cells,
                kept_weights_in_view=h.kept_weights_in_view, attempt=cur.attempt,
                payload=plugins.packed("filter", k.filter, h.payload))))
        return out

    # ---------------------------------------------------- HANDOFFS: then
    def after_handoffs(self) -> None:
        """Merge the hand-offs (in sender order), drop occupied cells, add birth once per cell (Eq. 1)."""
        cur, k, kind = self.cur, self.k, self.target_filter.payload_type
        updates = [(j, lu, self._payload_of(lu, "filter", kind))
                   for j in sorted(k.links.links) for lu in (cur.got[(LinkUpdate, j)],)]
        k.filter.merge(updates, k.map.states, k.owner, self.id)

    # --------------------------------------------------- CORRECTOR: then
    def after_corrector(self) -> list[Outgoing]:
        """The corrector is done: NUSC, the plan, the links of the next step and their Checkpoint."""
        cur, k = self.cur, self.k
        k.nusc_U = self._nusc()
        cur.waypoint_m = self._plan()
        cur.neighbours = tuple(sorted(k.links.neighbours))
        cells, weights, payload = k.filter.checkpoint()
        payload = plugins.packed("filter", k.filter, payload)  # (before the links change: nothing to undo)
        update_links(k.links, self.id, cur.step, k.pose_m, {j: cur.got[(LinkUpdate, j)] for j in k.links.links},
                     self.config.link_range_m, self.config.link_hold_steps, self.of_team, self._refuse)
        # The mirror for the next step's links: the mass this robot begins the next step with.
        cur.next_links = tuple(sorted(k.links.links))
        cp = Checkpoint(step=cur.step + 1, sender=self.id, link_ids=np.array(cur.next_links, dtype=np.int32),
                        cells=cells, weights=weights, attempt=cur.attempt, payload=payload)
        holders = mirror_holders(cur.next_links, getattr(k.filter, "mirror_copies", None))
        if len(holders) == len(cur.next_links):
            return [(j, cp) for j in cur.next_links]
        bare = dataclasses.replace(cp, cells=np.zeros(0, np.int32), weights=np.zeros(0), payload=pack_payloads({}))
        return [(j, cp if j in holders else bare) for j in cur.next_links]

    def _nusc(self) -> float:
        """U_i, Eqs. (5)-(7), over the whole field of view F_i of this step.

        The cells of F_i this robot holds carry their updated PHD; the cells
        of F_i its links hold carry the PHD each link announced in its
        LinkUpdate of this step (predicted, before birth and the corrector:
        their update happens at the link, after the exchange).
        """
        cur, cfg = self.cur, self.config
        fov = cur.sensors[self.id].fov
        view = [self.k.filter.view(fov)]
        for j in sorted(self.links):
            lu = cur.got.get((LinkUpdate, j))
            if lu is not None and lu.kept_weights_in_view.size:
                view.append(np.asarray(lu.kept_weights_in_view))  # (its kept cells in F_i, _check_content)
        return planner.nusc(np.concatenate(view), cfg.p_d, cfg.nusc_mu)[2]

    def _initial_nusc(self) -> float:
        """U_i before the first diagram (the initialisation of Algorithm 1): from the uniform prior over F_i
        updated by this robot's first measurements alone (Eq. 2 with one sensor), which any robot can
        compute by itself, so the step-0 power diagram is weighted by what each robot sees."""
        r = self.cur.reading
        seen = np.asarray(r.seen_cells, dtype=np.int64)
        fov = np.sort(seen[np.asarray(r.seen_states) == FREE])
        w = self.k.filter.initial_view(fov, np.asarray(r.detections_m, dtype=float).reshape(-1, 2))
        return planner.nusc(w, self.config.p_d, self.config.nusc_mu)[2]

    def _plan(self) -> np.ndarray:
        """The planner's goal (Algorithm 1 for the built-in, :mod:`agents.plugins`) and the next waypoint toward
        it along the geodesic path [m]; beta, the strategy and the payload it tells the links next step."""
        cfg, k = self.config, self.k
        view = plugins.PlanInput(
            step=self.cur.step, robot=self.id, pose_m=_read_only(k.pose_m), geometry=self.geometry,
            states=_read_only(k.map.states), cell=_read_only((self.owner == self.id) & (k.map.states == FREE)),
            graph=k.graph, distance_m=_read_only(k.dist_self),
            neighbours=tuple(plugins.NeighbourPlan(j, _read_only(p.pose_m), p.beta_m, p.strategy, p.planner_payload)
                             for j in sorted(k.links.neighbours) for p in (k.links.peers[j],)),
            config=cfg, phd_source=self.phd_grid)
        plan = plugins.check_plan(self.planner.plan(view), self.planner, self.cur.step)
        k.planner_wire = plugins.packed("planner", self.planner, plan.payload)
        k.beta_m, k.strategy, k.planner_payload = plan.beta_m, int(plan.strategy), plan.payload
        k.goal_m = np.asarray(plan.goal_m, dtype=float)
        graph = k.graph
        if not window_holds(graph.window, snap_window(k.map.states, self.geometry, k.goal_m), self.geometry):
            graph = self.graphs.graph(k.map.states, self.geometry)  # (a plug-in's goal far from its cell)
        return next_waypoint(graph, k.pose_m, k.goal_m, cfg.max_speed_mps * cfg.dt_s, k.dist_self,
                             k.dist_self_limit_m)

    # --------------------------------------------------- ESTIMATES: then
    def finish(self) -> None:
        """Estimates, one per target across the team, and the step's result.

        Each robot extracts from the PHD it holds plus its cell neighbours'
        PHD near its cells (their Checkpoint: after this step's corrector),
        and reports only the peaks in its own cells. A target whose mass is
        split by a cell border thus gives one estimate, by the robot that
        holds its peak, with the mass of both sides.
        """
        cur, cfg, k = self.cur, self.config, self.k
        pos, mass = k.filter.estimates(k.map.states, k.links.neighbours, cfg.estimate_min_mass)
        cur.result = StepResult(
            step=cur.step,
            command=MotionCommand(step=cur.step, robot=self.id, waypoint_m=np.asarray(cur.waypoint_m, dtype=float),
                                  attempt=cur.attempt),
            estimates=TargetEstimates(step=cur.step, sender=self.id, positions_m=pos.reshape(-1, 2),
                                      weights=np.asarray(mass, dtype=float), attempt=cur.attempt),
            strategy=k.strategy, goal_m=k.goal_m.copy(), beta_m=k.beta_m, nusc_U=float(k.nusc_U),
            links=cur.links_at_start, neighbours=cur.neighbours, next_links=cur.next_links,
            fields_used=tuple(sorted(cur.fields_from | cur.fields_kept)))

    def estimate_input(self, halo_m: float = ESTIMATE_HALO_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the estimates are extracted from: ``(cells, weights, own_cells)`` (agents.holdings)."""
        return self.k.filter.estimate_input(self.states, self.neighbours, halo_m)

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
        return self.k.filter.density(self.states)


def _read_only(a: np.ndarray) -> np.ndarray:
    """A view of ``a`` that a plug-in cannot write to (what it is given is the robot's own state)."""
    v = a.view()
    v.flags.writeable = False
    return v
