"""Message kinds exchanged by the world, the robots and the monitors.

The system follows Chen, Ma and Dames, *Distributed multi-robot search and
tracking in unknown, non-convex spaces*: every robot runs one piece of a
distributed grid PHD (probability hypothesis density) filter over the cells
of its power cell (geodesic power diagram weighted by the NUSC, normalised
unused sensing capacity, ``U``), talks only to its links (its cell
neighbours and the robots whose fields of view can reach its cell), and
switches between three strategies: *explore* (the frontier-density peak,
Eqs. 9-10), *cover* (the cell's geodesic centre, Eq. 11) and *track* (the
PHD-weighted centroid, Eq. 12).

Every message kind is a frozen dataclass with:

- ``KIND``: the snake_case name that goes on the wire and in key expressions;
- typed fields, each declaring its *wire spec* in the dataclass field
  metadata (``wire(Int(min=0))``, ``wire(Arr("<f8", (None, 2), finite=True))``
  ...) so that :mod:`protocol.codec` validates every kind generically;
- an optional ``validate(self)`` hook for cross-field checks (equal lengths,
  ...) that the codec runs after the per-field checks, raising
  :class:`~protocol.errors.ProtocolError` that names the field.

Conventions: robot ids are ints ``>= 0``, steps are ints in ``[0, MAX_STEP]``
(and so are the tries of a step), positions
and poses are float64 ``(2,)`` arrays ``(x, y)`` in metres in the world frame,
cells are referenced by their flat index ``iy * nx + ix`` (int32, see
:mod:`protocol.grid`) and cell states are int8 (``0`` free, ``1`` occupied,
``-1`` unknown where allowed).

Messages are *not* validated at construction (that would slow the hot path
and make invalid messages impossible to test); :func:`protocol.codec.encode`
validates before anything goes on the wire and :func:`protocol.codec.decode`
validates everything it returns.

Messages carry numpy arrays, so the dataclasses use identity equality
(``eq=False``): compare their fields, or their encodings.

Adding a kind: write a frozen dataclass deriving from :class:`MessageBase`
with a unique ``KIND``, declare every field with :func:`wire`, decorate it
with :func:`register` and add it to the :data:`Message` union.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar, Union

import numpy as np

from protocol.errors import ProtocolError

# --------------------------------------------------------------------------
# Wire specs
# --------------------------------------------------------------------------

#: Metadata key under which a dataclass field stores its wire spec.
SPEC_KEY = "spec"

#: Bounds of a 64-bit signed integer (what every integer on the wire must fit).
INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1

#: Largest robot id: robot ids also travel in int32 arrays.
MAX_ROBOT_ID = 2**31 - 1

#: Largest step (and largest try of a step): a step count fits an int32, far beyond any mission, so a
#: message of an absurd step is refused by the codec instead of reaching code that keeps steps ahead.
MAX_STEP = 2**31 - 1

#: Array dtypes that may appear on the wire at all (``numpy.dtype.str`` form).
ALLOWED_DTYPES: frozenset[str] = frozenset(
    {"<f8", "<f4", "<i8", "<i4", "<i2", "|i1", "|u1", "|b1"}
)


@dataclass(frozen=True)
class Int:
    """An integer scalar (``bool`` is not an integer here), ``min <= v <= max``."""

    min: int = INT64_MIN
    max: int = INT64_MAX

    def __post_init__(self) -> None:
        if not (INT64_MIN <= self.min <= self.max <= INT64_MAX):
            raise ValueError(f"bad Int bounds [{self.min}, {self.max}]")


@dataclass(frozen=True)
class Float:
    """A float scalar; ints are accepted and converted to float.

    NaN is never accepted. ``finite=False`` allows infinities (subject to
    ``min``/``max``). ``min`` is exclusive when ``exclusive_min`` is set
    (``Float(min=0, exclusive_min=True)`` means ``> 0``).
    """

    min: float | None = None
    max: float | None = None
    finite: bool = True
    exclusive_min: bool = False


@dataclass(frozen=True)
class Str:
    """A text string of at most ``max_len`` characters."""

    max_len: int = 4096
    min_len: int = 0


@dataclass(frozen=True)
class Bool:
    """A boolean (integers are not booleans)."""


@dataclass(frozen=True)
class Arr:
    """A numpy array of exactly ``dtype`` and ``shape``.

    ``shape`` entries are fixed sizes or ``None`` (any size, including 0).
    ``min``/``max`` bound every element (inclusive; ``exclusive_min`` makes
    the lower bound strict); ``finite`` rejects NaN and infinities in float
    arrays. Float arrays without ``finite`` or bounds accept NaN.
    """

    dtype: str
    shape: tuple[int | None, ...]
    finite: bool = False
    min: float | None = None
    max: float | None = None
    exclusive_min: bool = False

    def __post_init__(self) -> None:
        dt = np.dtype(self.dtype)
        if dt.str not in ALLOWED_DTYPES:
            raise ValueError(f"dtype {self.dtype!r} is not allowed on the wire")
        object.__setattr__(self, "dtype", dt.str)  # canonical form, e.g. "<i1" -> "|i1"
        object.__setattr__(self, "shape", tuple(self.shape))
        if any(d is not None and (not isinstance(d, int) or d < 0) for d in self.shape):
            raise ValueError(f"bad shape {self.shape!r}")
        if self.finite and dt.kind != "f":
            raise ValueError("finite only applies to float arrays")

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)


Spec = Union[Int, Float, Str, Bool, Arr]


def wire(spec: Spec, *, default: Any = dataclasses.MISSING, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field whose wire spec is ``spec``.

    ``default`` (immutable scalars only) or ``default_factory`` only ease
    construction: on the wire every field is always present.
    """
    return field(default=default, default_factory=default_factory, metadata={SPEC_KEY: spec})


# Specs shared by many kinds.
STEP = Int(min=0, max=MAX_STEP)
#: Which try of its step a message belongs to: a step is tried again (its attempt + 1) when a robot dies
#: before it commands it, and every message of an earlier try is stale (``docs/design.md``, "A death inside a step").
ATTEMPT = Int(min=0, max=MAX_STEP)
ROBOT_ID = Int(min=0, max=MAX_ROBOT_ID)
POSITION_M = Arr("<f8", (2,), finite=True)
RANGE_M = Float(min=0.0, exclusive_min=True)
CELLS = Arr("<i4", (None,), min=0)
CELL_STATES = Arr("|i1", (None,), min=0, max=1)
WEIGHTS = Arr("<f8", (None,), finite=True, min=0.0)
POINTS_M = Arr("<f8", (None, 2), finite=True)
ROBOT_IDS = Arr("<i4", (None,), min=0)
DISTANCES_M = Arr("<f8", (None,), min=0.0)  # >= 0, inf allowed, NaN never
FIELD_TREE = Arr("|u1", (None,))  # a deflated shortest-path tree (agents.geodesic.FreeSpaceGraph.tree_code)
#: The plug-ins' typed payloads of a message (:class:`Payload`, packed by ``protocol.codec.pack_payloads``).
PAYLOADS = Arr("|u1", (None,))


def no_payloads() -> np.ndarray:
    """The ``payload`` of a message that carries none (an empty byte array)."""
    return np.zeros(0, dtype=np.uint8)

# Strategy codes carried by RobotState.strategy.
STRATEGY_NONE = 0
STRATEGY_EXPLORE = 1
STRATEGY_COVER = 2
STRATEGY_TRACK = 3


def _same_length(msg: Any, first: str, *others: str) -> None:
    """Raise ProtocolError (naming the field) unless all arrays have equal ``len``."""
    n = len(getattr(msg, first))
    for name in others:
        m = len(getattr(msg, name))
        if m != n:
            raise ProtocolError(f"has length {m} but {first} has length {n}", name)


# --------------------------------------------------------------------------
# Base class and registry
# --------------------------------------------------------------------------


class MessageBase:
    """Common base of every message kind (no fields of its own)."""

    KIND: ClassVar[str]
    __slots__ = ()

    def validate(self) -> None:
        """Cross-field checks; raise ProtocolError naming the field. Default: none."""


class Payload(MessageBase):
    """Base of a plug-in's typed payload: what a planner or a target filter sends its links.

    A payload is a frozen dataclass like a message kind (a ``KIND``, every
    field declared with :func:`wire`, an optional ``validate``), but it is
    not a message: it travels inside the ``payload`` field of a message
    under the name of the plug-in's role (a planner's, ``"planner"``, in
    RobotState; a filter's, ``"filter"``, in LinkUpdate and Checkpoint), so a
    plug-in needs no wire kind of its own. The receiver decodes it with its own plug-in's payload
    class, and the codec checks every field as it checks a message's.
    """


#: Every message kind by its wire name.
MESSAGE_TYPES: dict[str, type] = {}

_KIND_RE = re.compile(r"[a-z][a-z0-9]*(?:_[a-z0-9]+)*")
_M = TypeVar("_M", bound=type)


def register(cls: _M) -> _M:
    """Class decorator: check a message dataclass and add it to :data:`MESSAGE_TYPES`."""
    kind = cls.__dict__.get("KIND")
    if not isinstance(kind, str) or not _KIND_RE.fullmatch(kind):
        raise TypeError(f"{cls.__name__}.KIND must be a snake_case string, got {kind!r}")
    if kind in MESSAGE_TYPES:
        raise TypeError(f"duplicate message kind {kind!r}")
    if not (dataclasses.is_dataclass(cls) and issubclass(cls, MessageBase)):
        raise TypeError(f"{cls.__name__} must be a dataclass deriving from MessageBase")
    for f in dataclasses.fields(cls):
        if not isinstance(f.metadata.get(SPEC_KEY), (Int, Float, Str, Bool, Arr)):
            raise TypeError(f"{cls.__name__}.{f.name} has no wire spec (use wire(...))")
    MESSAGE_TYPES[kind] = cls
    return cls


# --------------------------------------------------------------------------
# World clock and sensing
# --------------------------------------------------------------------------


@register
@dataclass(frozen=True, eq=False)
class ClockTick(MessageBase):
    """The world announces that simulation step ``step`` began at ``time_s``.

    Robots sense, exchange with their neighbours and move once per step; the
    tick is the common time base of the otherwise asynchronous fleet.
    ``final`` marks the last tick of a run (robots stop after it).
    ``attempt`` counts the tries of the step: a robot that dies before it
    commands the step makes the world tick the same step again, one attempt
    higher and without it, and the robots start it over from its beginning.
    """

    KIND: ClassVar[str] = "clock_tick"
    step: int = wire(STEP)
    time_s: float = wire(Float(min=0.0))
    final: bool = wire(Bool(), default=False)
    attempt: int = wire(ATTEMPT, default=0)


@register
@dataclass(frozen=True, eq=False)
class SensorQuery(MessageBase):
    """Robot ``robot`` asks the world for its sensor reading of step ``step``."""

    KIND: ClassVar[str] = "sensor_query"
    robot: int = wire(ROBOT_ID)
    step: int = wire(STEP)


@register
@dataclass(frozen=True, eq=False)
class SensorReading(MessageBase):
    """What robot ``robot`` perceives at step ``step`` (the world's answer to a SensorQuery).

    - ``pose_m``: the robot's position ``(x, y)`` [m].
    - ``seen_cells``/``seen_states``: the cells inside its sensor footprint
      (range-limited, occluded by walls) with their observed state, 0 free
      or 1 occupied; this grows the robot's map of the unknown environment.
    - ``detections_m``: noisy target detections ``(M, 2)`` [m] (may include
      clutter, may miss targets), the measurement set of the PHD update.
    - ``radio_neighbours``: ids of the robots within communication range.
    - ``sensor_range_m``: the sensing radius [m].
    - ``retired``: every robot the world has retired so far (it died), sorted;
      the robot drops these links at the start of the step.
    - ``attempt``: the try of the step this reading belongs to (see ClockTick).
    """

    KIND: ClassVar[str] = "sensor_reading"
    step: int = wire(STEP)
    robot: int = wire(ROBOT_ID)
    pose_m: np.ndarray = wire(POSITION_M)
    seen_cells: np.ndarray = wire(CELLS)
    seen_states: np.ndarray = wire(CELL_STATES)
    detections_m: np.ndarray = wire(POINTS_M)
    radio_neighbours: np.ndarray = wire(ROBOT_IDS)
    sensor_range_m: float = wire(RANGE_M)
    retired: np.ndarray = wire(ROBOT_IDS)  # every robot the world has retired (died) so far, sorted
    attempt: int = wire(ATTEMPT, default=0)

    def validate(self) -> None:
        _same_length(self, "seen_cells", "seen_states")


@register
@dataclass(frozen=True, eq=False)
class ErrorReply(MessageBase):
    """What a queryable (e.g. the world's sensor) answers to a query it rejects."""

    KIND: ClassVar[str] = "error_reply"
    reason: str = wire(Str(max_len=4096))


@register
@dataclass(frozen=True, eq=False)
class MotionCommand(MessageBase):
    """Robot ``robot`` asks the world to move it towards ``waypoint_m`` [m] during ``step``.

    The world enforces the motion model (maximum speed, walls); the
    waypoint is the goal chosen by the robot's current strategy.
    """

    KIND: ClassVar[str] = "motion_command"
    step: int = wire(STEP)
    robot: int = wire(ROBOT_ID)
    waypoint_m: np.ndarray = wire(POSITION_M)
    attempt: int = wire(ATTEMPT, default=0)


# --------------------------------------------------------------------------
# Robot-to-robot coordination
# --------------------------------------------------------------------------


@register
@dataclass(frozen=True, eq=False)
class RobotState(MessageBase):
    """A robot's state of the step, sent to each of its links.

    Neighbours use it to build their power cells (positions and NUSC
    weights) and to agree on a strategy:

    - ``pose_m``: sender position [m].
    - ``nusc_U``: the sender's NUSC value ``U`` (any sign), the weight of its
      power cell and the quantity the fleet balances.
    - ``beta_m``: distance [m] from the sender to its nearest frontier,
      ``+inf`` while no frontier is known (NaN is never allowed).
    - ``strategy``: 0 none yet, 1 explore, 2 cover, 3 track.
    - ``sensor_range_m``: sender's sensing radius [m].
    - ``neighbour_ids``/``neighbour_poses_m``/``neighbour_U``: the sender's
      own current view of its neighbours (equal lengths), which lets
      receivers reason about two-hop neighbourhoods.
    - ``map_cells``/``map_states``: the map delta for this receiver, the
      cells whose state the sender learned since the last delta it sent
      there (0 free, 1 occupied; equal lengths), merged into the receiver's
      map.
    - ``fov_cells``/``measurements_m``: this step's sensor, the free cells
      of the sender's field of view and its detections [m] (from
      ``pose_m``), for the distributed PHD update: every robot holding cells
      in the field of view computes its share of the normalisers
      (PartialNormaliser).
    - ``map_digest``/``field_node``/``field_tree``/``field_m``: the sender's
      geodesic distance field (Sec. III-A) from its own cell, when it has one
      for this step: the digest of the known free space it was computed on
      (``FreeSpaceGraph.digest``), the graph node of the sender's cell, and
      either its shortest-path tree, compact (``field_tree``,
      ``FreeSpaceGraph.tree_code``: the direction of every node's
      predecessor, deflated; about 300 bytes on the paper map), or the field
      itself (``field_m``, the distance [m] to every node, ``inf`` where
      unreachable; 68 KB on the paper map), by the sender's
      ``field_format``. A receiver whose own known free space has the same
      digest uses it (a tree it rebuilds, bit-identical to its own Dijkstra)
      instead of running that Dijkstra. No field: ``field_node = -1``, both
      empty, ``map_digest`` 0.

    - ``payload``: the plug-ins' typed payloads (:class:`Payload`), e.g. a
      planner's claim on a goal; empty for the paper's built-ins.

    One message per link per step carries all of this.
    """

    KIND: ClassVar[str] = "robot_state"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    pose_m: np.ndarray = wire(POSITION_M)
    nusc_U: float = wire(Float())
    beta_m: float = wire(Float(min=0.0, finite=False))
    strategy: int = wire(Int(min=STRATEGY_NONE, max=STRATEGY_TRACK))
    sensor_range_m: float = wire(RANGE_M)
    neighbour_ids: np.ndarray = wire(ROBOT_IDS)
    neighbour_poses_m: np.ndarray = wire(POINTS_M)
    neighbour_U: np.ndarray = wire(Arr("<f8", (None,), finite=True))
    map_cells: np.ndarray = wire(CELLS)
    map_states: np.ndarray = wire(CELL_STATES)
    fov_cells: np.ndarray = wire(CELLS)
    measurements_m: np.ndarray = wire(POINTS_M)
    map_digest: int = wire(Int(min=0))
    field_node: int = wire(Int(min=-1, max=2**31 - 1))
    field_tree: np.ndarray = wire(FIELD_TREE)
    field_m: np.ndarray = wire(DISTANCES_M)
    attempt: int = wire(ATTEMPT, default=0)
    payload: np.ndarray = wire(PAYLOADS, default_factory=no_payloads)  # the plug-ins' (Payload)

    def validate(self) -> None:
        _same_length(self, "neighbour_ids", "neighbour_poses_m", "neighbour_U")
        _same_length(self, "map_cells", "map_states")
        if self.field_node < 0:
            for name in ("field_tree", "field_m"):
                if getattr(self, name).size:
                    raise ProtocolError("has values but field_node is -1", name)
        elif bool(self.field_tree.size) == bool(self.field_m.size):
            raise ProtocolError(f"field_node {self.field_node} needs its tree or its field, not both or none",
                                "field_tree")
        elif self.field_m.size and not (self.field_node < self.field_m.size and self.field_m[self.field_node] == 0.0):
            raise ProtocolError(f"is not a distance field from node {self.field_node}", "field_m")


@register
@dataclass(frozen=True, eq=False)
class LinkUpdate(MessageBase):
    """After computing its power cell, the sender tells a linked robot who its cell neighbours are.

    Links (who talks to whom) must be symmetric so that each robot knows
    whose messages to wait for. Both ends of a link see both neighbour
    lists, so both decide alike whether to keep the link next step.

    - ``neighbour_ids``: the robots whose power cells share an edge with the
      sender's, in the sender's diagram (Sec. III-A.1, N_i).
    - ``introduce_ids``/``introduce_poses_m``/``introduce_U``: robots the
      sender links with whose cells touch the *receiver's* cell in the
      sender's diagram (neighbours of neighbours), with their pose and NUSC
      value; the sender introduces each such pair to both of its members,
      so the new link is symmetric too.
    - ``handoff_cells``/``handoff_weights``: the PHD hand-off to this
      receiver, the predicted mass (expected number of targets per cell) of
      the cells that left the sender's power cell for the receiver's; the
      receiver adds it to its own PHD, so no mass is lost when cells move.
    - ``kept_cells``: every cell the sender keeps after the hand-offs (a link
      needs them to add each cell's birth once);
      ``kept_weights_in_view``: the predicted mass of those of them that lie
      in the receiver's field of view of this step (its RobotState's
      ``fov_cells``), in ``kept_cells`` order: the receiver's NUSC over its
      field of view needs no other (the rest would cost 8 bytes a cell).
    """

    KIND: ClassVar[str] = "link_update"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    neighbour_ids: np.ndarray = wire(ROBOT_IDS)
    introduce_ids: np.ndarray = wire(ROBOT_IDS)
    introduce_poses_m: np.ndarray = wire(POINTS_M)
    introduce_U: np.ndarray = wire(Arr("<f8", (None,), finite=True))
    handoff_cells: np.ndarray = wire(CELLS)
    handoff_weights: np.ndarray = wire(WEIGHTS)
    kept_cells: np.ndarray = wire(CELLS)
    kept_weights_in_view: np.ndarray = wire(WEIGHTS)
    attempt: int = wire(ATTEMPT, default=0)
    payload: np.ndarray = wire(PAYLOADS, default_factory=no_payloads)  # the plug-ins' (Payload)

    def validate(self) -> None:
        _same_length(self, "introduce_ids", "introduce_poses_m", "introduce_U")
        _same_length(self, "handoff_cells", "handoff_weights")
        if self.kept_weights_in_view.size > self.kept_cells.size:
            raise ProtocolError(f"has {self.kept_weights_in_view.size} values for {self.kept_cells.size} kept cells",
                                "kept_weights_in_view")


@register
@dataclass(frozen=True, eq=False)
class Checkpoint(MessageBase):
    """The PHD mass the sender holds as it begins step ``step`` (it has finished ``step - 1``).

    Sent when the sender finishes a step to each of its links for the next
    one (``link_ids``), and every one of them waits for it before it
    finishes that step: the cell neighbours extract their estimates with it
    (the PHD at the border), and a link keeps it as the sender's mirror:
    should the sender die, the lowest-id live robot of ``link_ids`` takes the
    mass over (``docs/design.md``, "Checkpoints keep a dead robot's mass"). ``cells`` are sorted
    flat cell indices, ``weights`` the mass (expected targets) on each.
    """

    KIND: ClassVar[str] = "checkpoint"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    link_ids: np.ndarray = wire(ROBOT_IDS)
    cells: np.ndarray = wire(CELLS)
    weights: np.ndarray = wire(WEIGHTS)
    attempt: int = wire(ATTEMPT, default=0)  # of step ``step - 1``, the step that produced it
    payload: np.ndarray = wire(PAYLOADS, default_factory=no_payloads)  # the plug-ins' (Payload)

    def validate(self) -> None:
        _same_length(self, "cells", "weights")


@register
@dataclass(frozen=True, eq=False)
class PartialNormaliser(MessageBase):
    """The sender's share of the PHD update normaliser for the measurements of robot ``sensor``.

    ``eta_partial[j]`` sums detection-likelihood times PHD weight over the
    sender's cells for measurement ``j`` of the sensing robot (the grid PHD;
    a filter with ``share_columns = k``, ``agents.plugins``, sends ``k``
    numbers per measurement, row by row, which the sensing robot checks and
    sums the same way). ``holds_fov_cells``: whether the sender holds
    anything of the sensor's field of view; only then does it need the
    TotalNormaliser back. ``payload``: what the filter's share carries
    besides sums (``share_payload_type``; none for the grid PHD).
    """

    KIND: ClassVar[str] = "partial_normaliser"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    sensor: int = wire(ROBOT_ID)
    eta_partial: np.ndarray = wire(WEIGHTS)
    holds_fov_cells: bool = wire(Bool())
    attempt: int = wire(ATTEMPT, default=0)
    payload: np.ndarray = wire(PAYLOADS, default_factory=no_payloads)  # the filter's (Payload)


@register
@dataclass(frozen=True, eq=False)
class TotalNormaliser(MessageBase):
    """The sensing robot's total normaliser per measurement, sent back to the cell owners.

    With it each owner completes the PHD update of its cells. ``eta[j]``
    includes the clutter term, so it is normally ``> 0``; ``>= 0`` is
    accepted. A filter with ``total_columns = k`` (``agents.plugins``) sends
    ``k`` numbers per measurement.
    """

    KIND: ClassVar[str] = "total_normaliser"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    eta: np.ndarray = wire(WEIGHTS)
    attempt: int = wire(ATTEMPT, default=0)


@register
@dataclass(frozen=True, eq=False)
class Unlink(MessageBase):
    """The sender is not linked to the receiver in step ``step``: do not wait for it this step.

    Links are symmetric by construction (a step whose introducer dies before
    it commands the step is tried again without it), so this is a safeguard
    for a lost message: a robot that gets a RobotState from a robot it is
    not linked to answers with this (also to a Resend from it, if its
    RobotState was lost), so the other stops waiting for it (``agents.core``).
    """

    KIND: ClassVar[str] = "unlink"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    attempt: int = wire(ATTEMPT, default=0)


@register
@dataclass(frozen=True, eq=False)
class Resend(MessageBase):
    """The sender still waits for messages of step ``step``: send again what you sent it in that step.

    Recovery of lost or corrupted neighbour messages: the receiver of a
    message never decides a step by a timeout, it asks again (duplicates
    are ignored), so a lost message costs time, never a different result.
    """

    KIND: ClassVar[str] = "resend"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    attempt: int = wire(ATTEMPT, default=0)


# --------------------------------------------------------------------------
# Evaluation and monitoring
# --------------------------------------------------------------------------


@register
@dataclass(frozen=True, eq=False)
class RobotStatus(MessageBase):
    """What a robot decided in one step, for monitors and the recording (not for other robots).

    ``strategy`` (1 explore, 2 cover, 3 track), its temporary goal, its frontier
    distance ``beta_m`` (may be +inf), NUSC ``U``, the robots it exchanged
    messages with this step (``links``), its power-cell neighbours, and its
    links for the next step (``next_links``, where its Checkpoint went).
    """

    KIND: ClassVar[str] = "robot_status"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    pose_m: np.ndarray = wire(POSITION_M)
    goal_m: np.ndarray = wire(POSITION_M)
    strategy: int = wire(Int(min=STRATEGY_NONE, max=STRATEGY_TRACK))
    beta_m: float = wire(Float(min=0.0, finite=False))
    nusc_U: float = wire(Float())
    links: np.ndarray = wire(ROBOT_IDS)
    neighbours: np.ndarray = wire(ROBOT_IDS)
    next_links: np.ndarray = wire(ROBOT_IDS)
    messages_sent: int = wire(Int(min=0))
    bytes_sent: int = wire(Int(min=0))
    phd_mass: float = wire(Float(min=0.0), default=0.0)  # PHD mass it holds after the step (expected targets)
    phd_mass_adopted: float = wire(Float(min=0.0), default=0.0)  # over the run: taken over from dead robots
    attempt: int = wire(ATTEMPT, default=0)



@register
@dataclass(frozen=True, eq=False)
class TargetEstimates(MessageBase):
    """The sender's target estimates (PHD peaks) ``positions_m`` [m] with their weights.

    Published for evaluation (e.g. OSPA against GroundTruth) and monitors.
    """

    KIND: ClassVar[str] = "target_estimates"
    step: int = wire(STEP)
    sender: int = wire(ROBOT_ID)
    positions_m: np.ndarray = wire(POINTS_M)
    weights: np.ndarray = wire(WEIGHTS)
    attempt: int = wire(ATTEMPT, default=0)

    def validate(self) -> None:
        _same_length(self, "positions_m", "weights")


@register
@dataclass(frozen=True, eq=False)
class GroundTruth(MessageBase):
    """The world's true state at a step, for evaluation and monitors only (never for robots).

    Target ids and positions [m], robot ids and poses [m], and the fraction
    of the free space explored so far by the fleet.
    """

    KIND: ClassVar[str] = "ground_truth"
    step: int = wire(STEP)
    time_s: float = wire(Float(min=0.0))
    target_ids: np.ndarray = wire(Arr("<i8", (None,), min=0))
    target_positions_m: np.ndarray = wire(POINTS_M)
    robot_ids: np.ndarray = wire(ROBOT_IDS)
    robot_poses_m: np.ndarray = wire(POINTS_M)
    explored_fraction: float = wire(Float(min=0.0, max=1.0))
    attempt: int = wire(ATTEMPT, default=0)

    def validate(self) -> None:
        _same_length(self, "target_ids", "target_positions_m")
        _same_length(self, "robot_ids", "robot_poses_m")


@register
@dataclass(frozen=True, eq=False)
class WorldMap(MessageBase):
    """The ground-truth occupancy map, for monitors and evaluation (robots must map for themselves).

    ``cells[iy, ix]`` is -1 unknown, 0 free or 1 occupied; the grid's
    lower-left corner is ``origin_m`` and its cells are ``resolution_m``
    wide (see :class:`protocol.grid.GridGeometry`). ``start_m`` is where the
    fleet starts, ``(nan, nan)`` when the map defines no start.
    """

    KIND: ClassVar[str] = "world_map"
    resolution_m: float = wire(RANGE_M)
    origin_m: np.ndarray = wire(POSITION_M)
    cells: np.ndarray = wire(Arr("|i1", (None, None), min=-1, max=1))
    start_m: np.ndarray = wire(Arr("<f8", (2,)))

    def validate(self) -> None:
        if min(self.cells.shape) < 1:
            raise ProtocolError(f"must have at least one row and column, got shape {self.cells.shape}", "cells")


@register
@dataclass(frozen=True, eq=False)
class WaitReport(MessageBase):
    """A process (``role`` ``id``) has been waiting in step ``step``; ``waiting_for`` says for what.

    Published by robots and the world while a step makes no progress, so
    that a supervisor whose watchdog fires can name who waits for what.
    """

    KIND: ClassVar[str] = "wait_report"
    step: int = wire(STEP)
    role: str = wire(Str(max_len=32, min_len=1))
    id: int = wire(ROBOT_ID)
    waiting_for: str = wire(Str(max_len=4096))


@register
@dataclass(frozen=True, eq=False)
class FaultsDone(MessageBase):
    """The supervisor has carried out every process fault (kill, freeze) planned for step ``step``.

    A world started by a supervisor ends a step with planned process faults
    only once this has come (or the supervisor is gone), so a fault acts
    inside its step however late a busy supervisor sees the step begin.
    """

    KIND: ClassVar[str] = "faults_done"
    step: int = wire(STEP)


#: Any message kind.
Message = Union[
    RobotStatus,
    LinkUpdate,
    Checkpoint,
    ClockTick,
    SensorQuery,
    SensorReading,
    ErrorReply,
    MotionCommand,
    RobotState,
    PartialNormaliser,
    TotalNormaliser,
    Unlink,
    Resend,
    TargetEstimates,
    GroundTruth,
    WorldMap,
    WaitReport,
    FaultsDone,
]


__all__ = [
    "ALLOWED_DTYPES",
    "Arr",
    "Bool",
    "Checkpoint",
    "ClockTick",
    "ErrorReply",
    "FaultsDone",
    "Float",
    "GroundTruth",
    "Int",
    "MESSAGE_TYPES",
    "MAX_ROBOT_ID",
    "MAX_STEP",
    "Message",
    "MessageBase",
    "MotionCommand",
    "PartialNormaliser",
    "RobotState",
    "SPEC_KEY",
    "STRATEGY_COVER",
    "STRATEGY_EXPLORE",
    "STRATEGY_NONE",
    "STRATEGY_TRACK",
    "SensorQuery",
    "SensorReading",
    "Spec",
    "Str",
    "TargetEstimates",
    "TotalNormaliser",
    "Resend",
    "Unlink",
    "WaitReport",
    "WorldMap",
    "register",
    "wire",
]
