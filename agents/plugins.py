"""The plug-in points of a robot: the goal rule, the partition and the target filter, the paper's built in.

A researcher who tries a new planner, partition or filter writes one class
and names it in the scenario, by a built-in name or as ``module:Class``::

    [robot]
    planner = "mypkg.plans:Greedy"      # built-in: "paper" (Algorithm 1)
    partition = "voronoi"               # built-ins: "power" (NUSC, Eq. 8), "voronoi"
    filter = "mypkg.filters:Tracks"     # built-ins: "phd" (the grid PHD, Dames 2020), "tomb" (agents.tomb_filter)

A planner or partition class is built once per robot with the robot's
:class:`RobotConfig` (``cls(config)``) and must keep no state between calls: a step that is tried
again (a robot died before the world moved) calls it again with the same
inputs, and must get the same answer. What it wants its links to know goes
in its :class:`Plan`'s ``payload``: a typed :class:`~protocol.messages.Payload`
the core sends in its next RobotState and its links receive, validated, in
their :class:`NeighbourPlan`. So a plug-in needs no new wire kind, and a bad
payload from a peer reaches it as ``None`` (the core records why).

A target filter is built with ``cls(config, geometry)`` and *is* state:
what the robot holds of the team's targets. The core calls it at fixed
points of the step (:class:`TargetFilter`) and keeps the copy a step that is
tried again starts from (:meth:`TargetFilter.copy`). What it exchanges
travels in the existing messages: the per-cell mass of the hand-offs, the
kept cells and the Checkpoints in their fields (the framework's common
currency: NUSC and the tracking goal are defined on a per-cell target
density), the per-measurement normalisers of the iterated corrector, and
anything else (tracks, labels) as its typed payload (``payload_type``) in
LinkUpdate and Checkpoint, and what its corrector shares cannot sum as
their payload (``share_payload_type``).

Every robot of a team runs the same plug-ins (the scenario's). The same
core runs them in a robot process and in memory, so a plug-in that works in
one works in the other (``tests/test_plugins.py`` runs an example through
both, with a robot killed).
"""

from __future__ import annotations

import importlib
import inspect
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np

from protocol.errors import ConfigError, ProtocolError
from protocol.grid import GridGeometry
from protocol.messages import STRATEGY_COVER, STRATEGY_EXPLORE, STRATEGY_TRACK, Payload

if TYPE_CHECKING:
    from agents.config import RobotConfig
    from agents.geodesic import FreeSpaceGraph
    from agents.partition import PowerDiagram

#: The strategies a plan may say it follows (the recording and the metrics count them).
STRATEGIES = (STRATEGY_EXPLORE, STRATEGY_COVER, STRATEGY_TRACK)


# ------------------------------------------------------------------ planner
class NeighbourPlan(NamedTuple):
    """What a cell neighbour ``j in N_i`` said of itself in its RobotState of this step."""

    robot: int
    pose_m: np.ndarray  # its position [m]
    beta_m: float  # its frontier distance beta_j [m] (inf: none known)
    strategy: int  # its strategy of the last step (0: none yet)
    payload: Payload | None  # its planner's payload of the last step (None: none, or refused)


@dataclass(frozen=True)
class PlanInput:
    """Everything a planner may use in step ``step``, after the corrector (Algorithm 1's inputs).

    Grids are ``(ny, nx)`` over the robot's own map (``geometry``), row
    ``iy``, column ``ix``. ``phd()`` is the PHD mass the robot holds after
    this step's corrector, per cell (computed when asked).
    """

    step: int
    robot: int
    pose_m: np.ndarray  # q_i [m]
    geometry: GridGeometry
    states: np.ndarray  # the explored map: protocol.grid UNKNOWN / FREE / OCCUPIED (int8)
    cell: np.ndarray  # P_i: the known free cells of its power cell (bool)
    graph: FreeSpaceGraph  # the known free space (8-connected, geodesic distances); inside its window only
    # when the partition names one (Partition.window: a cell horizon), which holds P_i and its searches
    distance_m: np.ndarray  # geodesic distance from q_i to every cell [m] (inf: not reachable)
    neighbours: tuple[NeighbourPlan, ...]  # N_i, in id order
    config: RobotConfig
    phd_source: Callable[[], np.ndarray]

    def phd(self) -> np.ndarray:
        """The PHD mass this robot holds per cell after this step's corrector [targets per cell]."""
        return self.phd_source()


@dataclass(frozen=True)
class Plan:
    """A planner's answer: its goal, the strategy it counts as, the beta it relays, and its payload."""

    goal_m: np.ndarray  # where the robot heads [m]; the core moves it one step along the geodesic path
    strategy: int  # one of STRATEGIES
    beta_m: float  # the frontier distance it tells its links [m] (inf: none); >= 0
    payload: Payload | None = None  # what it tells its links next step (its class: the planner's payload_type)


@runtime_checkable
class Planner(Protocol):
    """The goal rule: from the robot's knowledge after the corrector, its goal (Algorithm 1, Eqs. 9-12)."""

    #: The class of this planner's payload (None: it sends none).
    payload_type: ClassVar[type[Payload] | None]

    def plan(self, view: PlanInput) -> Plan: ...


# ---------------------------------------------------------------- partition
@dataclass(frozen=True)
class Sites:
    """The generators of a robot's diagram: itself (row 0) and its links, in id order after it."""

    ids: np.ndarray  # (k,) robot ids
    poses_m: np.ndarray  # (k, 2) [m]
    nusc_U: np.ndarray  # (k,) the NUSC U of each (Eqs. 5-7), as each last said
    strategies: np.ndarray  # (k,) each one's strategy of the last step (0: none yet)


@runtime_checkable
class Partition(Protocol):
    """How the explored space is split among the robots: each robot's cell, and its neighbours.

    ``radii_m`` gives the power radius of every site; ``diagram`` the owner
    of every known free cell by geodesic distance (unknown cells go to the
    least Euclidean power with the same radii, so that the PHD mass on them
    has an owner). :class:`agents.partition.PowerPartition` implements
    ``diagram`` as Eq. (8); a subclass need only set the radii. A diagram's
    ``owner`` holds ``sites.ids`` (or -1) on the grid, and its
    ``own_field_m`` is the geodesic distance from site 0 (the robot) on
    ``graph``, which the planner and the path to the goal use.

    A partition may also define ``window(states, geometry, sites, radii_m)``:
    the cells (``(y0, y1, x0, x1)``, :class:`agents.geodesic.FreeSpaceGraph`)
    its diagram searches and owns, or None for the whole known map; the core
    then builds the graph over that window only (and looks for cell
    neighbours inside it). Without it the graph covers the whole known map.
    """

    def radii_m(self, sites: Sites) -> np.ndarray: ...

    def diagram(self, graph: FreeSpaceGraph, sites: Sites, radii_m: np.ndarray) -> PowerDiagram: ...


# ------------------------------------------------------------------ filter
@runtime_checkable
class TargetFilter(Protocol):
    """A distributed target filter over the robots' cells; the built-in is :class:`agents.holdings.GridPhd`.

    Its state is what this robot holds: ``held`` (flat bool, the cells it
    holds), ``weights`` (flat, its target mass per cell), ``mirrors`` (link
    -> :class:`agents.holdings.Mirror`, the links' latest Checkpoints, kept
    so that a dead robot's mass is taken over) and ``mass_adopted``. The
    core calls, in the order of a step (``docs/design.md``):

    - at step 0: ``initial_view(fov, Z)`` (its density over F_i after its own
      first measurements, for the first NUSC), ``take_initial(owner, me)``
      (it holds its step-0 cell);
    - STATES done: ``predict(states)``, then ``hand_offs(prediction, owner,
      me, views)`` -> link -> :class:`agents.holdings.HandOff` (what leaves
      its cell for each link's, what it keeps, its mass in the link's view);
    - HANDOFFS done: ``merge([(link, LinkUpdate, payload)], states, owner, me)``
      (in link order; birth, if any, here);
    - CORRECTOR (:mod:`agents.corrector`, Eq. 2 sensor by sensor):
      ``corrector_cells(states)``, ``touches(fov)``, ``partial(cells, fov, Z)``
      -> ``(share, payload)``: per-measurement shares (``share_columns``
      numbers each, flat; the sensing robot sums them over its links) and a
      ``share_payload_type`` payload or None (what a sum cannot carry);
      ``check_share(payload, Z)`` -> why a link's share payload does not fit
      this robot's measurements ``Z`` (``""``: it fits); ``total(area_m2, Z,
      summed, payloads)`` (the links' share payloads in id order, None
      left out) -> normalisers (``total_columns`` per measurement, flat),
      ``apply(cells, fov, Z, eta)``;
    - after it: ``view(fov)`` (its mass on its field of view, for NUSC),
      ``checkpoint()`` -> ``(cells, weights, payload)``, which goes whole
      to the links :func:`agents.holdings.mirror_holders` picks by the
      filter's optional ``mirror_copies`` (absent or None: every link of
      the next step) and bare (no cells, weights or payload) to the others;
    - ESTIMATES done: ``estimates(states, neighbours, min_mass)`` ->
      ``(positions (K, 2) [m], weights (K,))``, the targets it reports (once
      across the team);
    - a death: ``adopt(dead, me, is_live)``; the planner and recording:
      ``density(states)`` (ny, nx), ``mass``, ``prior_view_mass``.

    Contracts the core relies on: ``held`` is a flat bool array of the
    grid's size (the partition gives an owner to every unknown cell it
    holds); the core writes each link's Checkpoint into ``mirrors`` as an
    :class:`agents.holdings.Mirror` (its payload decoded, or None); a
    HandOff's ``kept_weights_in_view`` follows ``kept_cells`` order, on the
    receiver's field of view only (the receiver refuses any other count).
    ``GridPhd.model`` and ``GridPhd.estimate_input`` are the grid PHD's own
    (benchmarks use them), not part of this interface.
    """

    payload_type: ClassVar[type[Payload] | None]
    share_columns: ClassVar[int]  # numbers per measurement in ``partial``'s share (the grid PHD: 1)
    share_payload_type: ClassVar[type[Payload] | None]  # the class of ``partial``'s payload (None: none)
    total_columns: ClassVar[int]  # numbers per measurement in ``total``'s normalisers (the grid PHD: 1)
    held: np.ndarray
    weights: np.ndarray
    mirrors: dict
    mass_adopted: float
    mass: float
    prior_view_mass: float

    def copy(self) -> TargetFilter: ...

    def initial_view(self, fov: np.ndarray, Z: np.ndarray) -> np.ndarray: ...

    def take_initial(self, owner_flat: np.ndarray, me: int) -> None: ...

    def predict(self, states: np.ndarray) -> object: ...

    def hand_offs(self, prediction: object, owner_flat: np.ndarray, me: int, views: dict) -> dict: ...

    def merge(self, updates: list, states: np.ndarray, owner_flat: np.ndarray, me: int) -> None: ...

    def corrector_cells(self, states: np.ndarray) -> np.ndarray: ...

    def touches(self, fov: np.ndarray) -> bool: ...

    def partial(self, cells: np.ndarray, fov: np.ndarray, Z: np.ndarray) -> tuple: ...

    def check_share(self, payload: Payload, Z: np.ndarray) -> str: ...

    def total(self, area_m2: float, Z: np.ndarray, summed: np.ndarray, payloads: list) -> np.ndarray: ...

    def apply(self, cells: np.ndarray, fov: np.ndarray, Z: np.ndarray, eta: np.ndarray) -> None: ...

    def view(self, fov: np.ndarray) -> np.ndarray: ...

    def checkpoint(self) -> tuple: ...

    def adopt(self, dead: int, me: int, is_live) -> float | None: ...

    def estimates(self, states: np.ndarray, neighbours, min_mass: float) -> tuple: ...

    def density(self, states: np.ndarray) -> np.ndarray: ...


# ------------------------------------------------------------------ loading
#: The built-ins of each role, by the names a scenario uses.
BUILT_IN: dict[str, dict[str, str]] = {
    "planner": {"paper": "agents.planner:PaperPlanner"},
    "partition": {"power": "agents.partition:NuscPowerPartition", "voronoi": "agents.partition:VoronoiPartition"},
    "filter": {"phd": "agents.holdings:GridPhd", "tomb": "agents.tomb_filter:TombFilter"},
}
_INTERFACES: dict[str, type] = {"planner": Planner, "partition": Partition, "filter": TargetFilter}


def resolve(role: str, spec: str) -> type:
    """The class that ``spec`` (a built-in name of ``role``, or ``module:Class``) names.

    Raises ConfigError naming ``robot.<role>`` when it names nothing
    importable, or a class that lacks the interface's methods.
    """
    setting = f"robot.{role}"
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"must be a built-in name {sorted(BUILT_IN[role])} or 'module:Class', got {spec!r}",
                          setting)
    target = BUILT_IN[role].get(spec, spec)
    module_name, colon, class_name = target.partition(":")
    if not colon or not module_name or not class_name:
        raise ConfigError(f"must be a built-in name {sorted(BUILT_IN[role])} or 'module:Class', got {spec!r}",
                          setting)
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # the user's module may raise anything on import
        raise ConfigError(f"cannot import module {module_name!r} ({type(exc).__name__}: {exc})", setting) from None
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise ConfigError(f"module {module_name!r} has no class {class_name!r}", setting)
    interface = _INTERFACES[role]
    missing = [name for name in _members(interface) if not hasattr(cls, name)]
    if missing:
        raise ConfigError(f"{target} is no {interface.__name__}: it has no {', '.join(missing)}", setting)
    _check_payload_type(cls, target, setting)
    try:
        inspect.signature(cls).bind(*(("config", "geometry") if role == "filter" else ("config",)))
    except (TypeError, ValueError):
        args = "(config, geometry)" if role == "filter" else "(config)"
        raise ConfigError(f"{target} cannot be built as {class_name}{args}", setting) from None
    return cls


def _check_payload_type(cls: type, target: str, setting: str) -> None:
    """``cls.payload_type`` is None or a Payload class that the codec can pack (else a ConfigError)."""
    from protocol.codec import payload_kind

    kind = getattr(cls, "payload_type", None)
    if kind is None:
        return
    try:
        payload_kind(kind)
    except (TypeError, AttributeError) as exc:
        raise ConfigError(f"{target}.payload_type: {exc}", setting) from None


def _members(interface: type) -> list[str]:
    """The methods and class attributes an implementation of ``interface`` must have (its instance
    attributes are set by its constructor, so a class cannot be checked for them)."""
    notes = getattr(interface, "__annotations__", {})
    class_vars = [n for n, t in notes.items() if str(t).startswith("ClassVar")]
    return sorted(n for n in (*vars(interface), *class_vars) if not n.startswith("_") and n not in notes
                  or n in class_vars)


def check_plan(plan: object, planner: object, step: int) -> Plan:
    """``plan`` if it is a valid :class:`Plan` of ``planner``; else a ValueError naming what is wrong."""
    name = type(planner).__name__
    if not isinstance(plan, Plan):
        raise ValueError(f"planner {name} returned {type(plan).__name__}, not a Plan (step {step})")
    goal = np.asarray(plan.goal_m, dtype=float)
    if goal.shape != (2,) or not np.isfinite(goal).all():
        raise ValueError(f"planner {name}: goal_m must be 2 finite numbers [m], got {plan.goal_m!r}")
    if plan.strategy not in STRATEGIES:
        raise ValueError(f"planner {name}: strategy must be one of {STRATEGIES}, got {plan.strategy!r}")
    try:
        beta = float(plan.beta_m)
    except (TypeError, ValueError):
        beta = math.nan
    if math.isnan(beta) or beta < 0:
        raise ValueError(f"planner {name}: beta_m must be >= 0 (inf allowed), got {plan.beta_m!r}")
    kind = getattr(planner, "payload_type", None)
    if plan.payload is not None and (kind is None or type(plan.payload) is not kind):
        raise ValueError(f"planner {name}: payload must be a {getattr(kind, '__name__', 'None')}, "
                         f"got {type(plan.payload).__name__}")
    return plan


def packed(role: str, plugin: object, payload: Payload | None, attr: str = "payload_type") -> np.ndarray:
    """The ``payload`` field carrying ``plugin``'s ``payload`` for ``role``, checked now (not when a peer
    decodes it) against the class the plug-in names in ``attr``: a ValueError names the plug-in and what is
    wrong."""
    from protocol.codec import pack_payloads

    if payload is None:
        return pack_payloads({})
    kind = getattr(plugin, attr, None)
    if kind is None or type(payload) is not kind:
        raise ValueError(f"{role} {type(plugin).__name__}: payload must be a {getattr(kind, '__name__', 'None')}, "
                         f"got {type(payload).__name__}")
    try:
        return pack_payloads({role: payload})
    except ProtocolError as exc:
        raise ValueError(f"{role} {type(plugin).__name__}: its payload is refused: {exc}") from None
