"""The PHD a robot holds: its cells with their mass, the hand-offs between cells, birth, and mirrors.

The distributed PHD filter of Dames (2020), on the paper's power cells.
Each robot *holds* a set of cells with their PHD mass. Cells only ever move
between robots by hand-off, so mass is never duplicated or lost:

- the whole grid is held from the start: the initial, uniform PHD
  (``prior_per_cell``) sits on unknown cells too, where it is neither
  predicted nor updated, and unknown cells are owned by the Euclidean power
  distance (:func:`agents.partition.cell_owners`). So a newly explored cell
  carries the prior density without any robot creating mass, and a cell
  found to be occupied drops its mass. The initial holdings are the cells
  each robot owns in its step-0 diagram;
- each step a robot predicts the mass it holds (Eq. 1, push form: the
  motion kernel applied to its mass), keeps what lands in its own cell and
  hands the rest to the owner (LinkUpdate), then adds the hand-offs it got
  and the birth b(x) of Eq. (1) on its cells, once per cell across the team;
- after the corrector it sends its links of the next step a Checkpoint of
  all it holds: their *mirror* of it. A robot that dies leaves its mass in
  its links' mirrors, and the lowest-id live robot of its links takes it
  over (``docs/design.md``, "Checkpoints keep a dead robot's mass").
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from agents import phd as phdlib
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry

#: How far beyond its own cells a robot looks at its neighbours' PHD when it extracts estimates [m]:
#: the ``region_radius_m`` (2 m) plus the ``merge_radius_m`` (1 m) of ``phd.extract_estimates``.
ESTIMATE_HALO_M = 3.0


@dataclass
class Mirror:
    """A link's target filter as it begins ``step`` (its Checkpoint), and its links of that step."""

    step: int
    links: tuple[int, ...]
    cells: np.ndarray
    weights: np.ndarray
    payload: object = None  # the filter's own payload in the Checkpoint (None for the grid PHD)


class HandOff(NamedTuple):
    """What a robot's filter tells one link in its LinkUpdate (the fields of that name)."""

    handoff_cells: np.ndarray  # the cells that left this robot's cell for the link's, with their mass
    handoff_weights: np.ndarray
    kept_cells: np.ndarray  # every cell this robot keeps (the same array for every link)
    kept_weights_in_view: np.ndarray  # their mass in the link's field of view, in kept_cells order (its NUSC)
    payload: object = None  # the filter's own payload (None for the grid PHD)


def mirror_holders(link_ids, copies: int | None) -> tuple[int, ...]:
    """The links (sorted ids) that get a robot's whole Checkpoint when its filter keeps ``copies`` mirrors.

    All of them for ``copies`` None or at least their number; else ``copies``
    of them spread evenly over the sorted ids, the lowest and the highest
    among them, so that robots started together (a process, a host: they
    hold consecutive ids) are not all of the copies. The others get the
    Checkpoint without cells, weights or payload (it still tells them the
    step and the sender's links). Should the sender die, the lowest-id live
    holder takes its mass over.
    """
    ids = tuple(sorted(int(j) for j in link_ids))
    if copies is None or len(ids) <= copies:
        return ids
    return tuple(ids[i] for i in sorted(set(np.round(np.linspace(0, len(ids) - 1, copies)).astype(int).tolist())))


class GridPhd:
    """The paper's target filter (``robot.filter = "phd"``): the grid PHD of the cells a robot holds.

    ``held`` (flat, bool) are the cells it holds, ``weights`` their PHD mass,
    ``mirrors`` its links' latest Checkpoints. Built once per robot from its
    settings (:meth:`agents.config.RobotConfig.phd_model`); a step tried
    again starts from a :meth:`copy` (the model and the kernel cache, which
    never change a result, are shared).
    """

    payload_type = None
    #: Numbers per measurement in its share of a sensor's normalisers (``partial``): one, Eq. (2)'s sum;
    #: its share carries no payload; the total is one number per measurement.
    share_columns = 1
    share_payload_type = None
    total_columns = 1
    #: How many links of the next step get its whole Checkpoint (:func:`mirror_holders`); None: all of them,
    #: since its cell neighbours extract their estimates with it (:meth:`estimate_input`).
    mirror_copies: int | None = None

    def __init__(self, config, geometry: GridGeometry) -> None:
        self.model = config.phd_model(geometry)
        self.kernels = phdlib.KernelCache(max_entries=2)
        self.geometry = geometry
        self.weights = np.zeros(geometry.size)
        self.held = np.zeros(geometry.size, dtype=bool)
        self.mirrors: dict[int, Mirror] = {}  # link -> its latest Checkpoint
        self.mass_adopted = 0.0  # over the run: mass taken over from dead robots' mirrors
        self._kept: np.ndarray | None = None  # this step's kept cells (the held array itself, see hand_offs)

    def copy(self) -> GridPhd:
        """The state a step tried again starts from. A subclass copies here what it changes in place."""
        other = copy.copy(self)  # (the model and the kernel cache are shared: they never change a result)
        # Mirrors are replaced, never changed in place: a copy of the dict keeps them as they are.
        other.weights, other.held, other.mirrors = self.weights.copy(), self.held.copy(), dict(self.mirrors)
        other._kept = None
        return other

    @property
    def mass(self) -> float:
        """The PHD mass held (the expected number of targets, unknown cells included)."""
        return float(self.weights.sum())

    @property
    def prior_view_mass(self) -> float:
        """The prior PHD mass of one cell (what NUSC starts from before any step)."""
        return self.model.prior_per_cell

    def initial_view(self, fov: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """The PHD over the field of view ``fov`` before the first diagram: the uniform prior updated by this
        robot's first measurements alone (Eq. 2 with one sensor), which any robot can compute by itself."""
        model, g = self.model, self.geometry
        in_view = np.zeros(g.size, dtype=bool)
        in_view[fov] = True
        prior = np.where(in_view, model.prior_per_cell, 0.0).reshape(g.shape)
        return phdlib.update_grid(model, in_view.reshape(g.shape), prior, fov, Z).reshape(-1)[fov]

    def take_initial(self, owner_flat: np.ndarray, me: int) -> None:
        """The initial holdings: every cell this robot owns in its step-0 diagram, with the prior mass."""
        self.held[:] = owner_flat == me
        self.weights[:] = np.where(self.held, self.model.prior_per_cell, 0.0)

    def predict(self, states: np.ndarray):
        """Predict (Eq. 1, without birth) the mass held, in push form: K applied to its mass.

        Mass on unknown cells stays as it is. Returns the predicted mass
        per cell and where it is (which may now lie in other robots' cells).
        """
        flat_states = states.reshape(-1)
        free = flat_states == FREE
        held_free = self.held & free
        w = np.where(held_free, self.weights, 0.0)
        pushed = self.kernels.push(self.model, free.reshape(states.shape), w, np.flatnonzero(held_free))
        unknown_held = self.held & (flat_states == UNKNOWN)
        return np.where(unknown_held, self.weights, 0.0) + pushed, unknown_held | (pushed > 0)

    def hand_offs(self, prediction, owner_flat: np.ndarray, me: int, views: dict[int, np.ndarray]) -> dict:
        """Keep what this robot owns (or nobody else does); the rest goes to its owner: a HandOff per link.

        ``prediction``: :meth:`predict`'s; ``views``: each link's field of
        view of this step (sorted flat cells), for its NUSC.
        """
        new_w, new_held = prediction
        route = new_held & (owner_flat != me) & (owner_flat >= 0)
        keep = new_held & ~route
        routed = np.flatnonzero(route)
        routed_to = owner_flat[routed]
        self.held = keep
        # The same array: the hand-offs merged into it later count as kept for the birth rule.
        self._kept = self.held
        self.weights = np.where(keep, new_w, 0.0)
        kept = np.flatnonzero(keep)
        kept_cells = kept.astype(np.int32)
        out = {}
        for j, fov in views.items():
            cells = routed[routed_to == j]
            out[j] = HandOff(cells.astype(np.int32), new_w[cells], kept_cells, new_w[kept[in_sorted(kept, fov)]])
        return out

    def merge(self, updates: list, states: np.ndarray, owner_flat: np.ndarray, me: int) -> None:
        """The links' hand-offs ``[(link, LinkUpdate, payload)]`` in link order: their mass added (so sums are
        reproducible), occupied cells dropped, then the birth b(x) of Eq. (1) once per cell across the team."""
        for _j, h, _payload in updates:
            cells = np.asarray(h.handoff_cells, dtype=np.int64)
            np.add.at(self.weights, cells, np.asarray(h.handoff_weights))
            self.held[cells] = True
        # Occupied cells drop their mass: looked for among the cells with mass or held (elsewhere there is
        # nothing to drop), not over the map, whose walls are a fifth of its cells.
        carry = np.flatnonzero(self.held | (self.weights != 0.0))
        occupied = carry[states.reshape(-1)[carry] == OCCUPIED]
        self.weights[occupied] = 0.0
        self.held[occupied] = False
        born = self.birth_cells(states, owner_flat, me, {j: h.kept_cells for j, h, _ in updates}, self._kept)
        self.weights[born] += self.model.birth_per_step

    def birth_cells(self, states: np.ndarray, owner_flat: np.ndarray, me: int, kept_by_link: dict,
                    kept: np.ndarray) -> np.ndarray:
        """Where this robot adds the birth b(x) of Eq. (1): once per cell across the team.

        A free cell it holds and owns in its own diagram, unless a link kept
        it too (while two diagrams disagree, two robots can own one cell)
        and the link's id is lower or this robot only received the cell. A
        cell it holds but does not own (routed to it by a diagram that
        disagrees with its own; it goes on next step) gets its birth from
        the robot that owns it. ``kept_by_link``: link -> the cells it kept;
        ``kept``: which cells this robot kept (a boolean grid, flat).
        """
        born = self.held & (states.reshape(-1) == FREE) & (owner_flat == me)
        for j in sorted(kept_by_link):
            theirs = np.asarray(kept_by_link[j], dtype=np.int64)
            # A cell kept by a link: its birth is the link's if the link's id is lower or this robot
            # only received the cell (a kept cell beats a received one).
            born[theirs[(j < me) | ~kept[theirs]]] = False
        return born

    # The iterated corrector's share (agents.corrector), Eq. (2), over the cells it holds.
    def corrector_cells(self, states: np.ndarray) -> np.ndarray:
        """The cells the corrector updates: the known free cells held (fixed through the corrector)."""
        return np.flatnonzero(self.held & (states.reshape(-1) == FREE))

    def partial(self, cells: np.ndarray, fov: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, None]:
        return phdlib.partial_normalisers(self.model, cells, self.weights[cells], fov, Z), None

    def check_share(self, payload, Z: np.ndarray) -> str:
        return "the grid PHD's shares carry no payload"

    def total(self, area_m2: float, Z: np.ndarray, summed: np.ndarray, payloads: list) -> np.ndarray:
        return phdlib.total_normalisers(self.model, area_m2, Z, summed)

    def apply(self, cells: np.ndarray, fov: np.ndarray, Z: np.ndarray, eta: np.ndarray) -> None:
        if cells.size:
            self.weights[cells] = phdlib.apply_update(self.model, cells, self.weights[cells], fov, Z, eta)

    def touches(self, fov: np.ndarray) -> bool:
        """Whether this robot holds a cell of a field of view ``fov``."""
        return bool(fov.size) and bool(self.held[fov].any())

    def view(self, fov: np.ndarray) -> np.ndarray:
        """The mass it holds on the cells of its field of view ``fov`` (its part of NUSC, Eqs. 5-7)."""
        return self.weights[fov[self.held[fov]]]

    def checkpoint(self) -> tuple[np.ndarray, np.ndarray, object]:
        """``(cells, weights, payload)`` of its Checkpoint: all it holds (its links' mirror of it)."""
        held = np.flatnonzero(self.held)
        return held.astype(np.int32), self.weights[held], None

    def adopt(self, dead: int, me: int, is_live) -> float | None:
        """Robot ``dead`` died: if this robot is the lowest-id live robot of its links that hold its whole
        Checkpoint (:func:`mirror_holders`), take over the mass ``dead`` began the step with (its mirror).
        Returns that mass, or None if it is not this robot's."""
        m = self.mirrors.pop(dead, None)
        if m is None:
            return None
        live = sorted(j for j in mirror_holders(m.links, self.mirror_copies) if j != dead and is_live(j))
        if not live or live[0] != me:
            return None
        cells = np.asarray(m.cells, dtype=np.int64)
        np.add.at(self.weights, cells, np.asarray(m.weights))
        self.held[cells] = True
        mass = float(np.sum(m.weights))
        self.mass_adopted += mass
        return mass

    def estimates(self, states: np.ndarray, neighbours, min_mass: float) -> tuple[np.ndarray, np.ndarray]:
        """The targets it reports: the peaks of the PHD it holds plus its cell neighbours' near its cells
        (their Checkpoint of this step), among its own cells (:func:`agents.phd.extract_estimates`)."""
        cells, weights, own_cells = self.estimate_input(states, neighbours)
        return phdlib.extract_estimates(self.geometry, cells, weights, min_mass=min_mass, owned_cells=own_cells)

    def estimate_input(self, states: np.ndarray, neighbours,
                       halo_m: float = ESTIMATE_HALO_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the estimates are extracted from: ``(cells, weights, own_cells)``.

        The known free cells this robot holds, then its cell neighbours'
        (their Checkpoint of this step) within ``halo_m`` of them; the
        estimates are the peaks among ``own_cells``, so a target on a cell
        border is reported once, by the robot that holds its peak.
        """
        g = self.geometry
        free = states.reshape(-1) == FREE
        own = self.held & free
        own_cells = np.flatnonzero(own)
        near = near_cells(own_cells, g.shape, int(math.ceil(halo_m / g.resolution_m)))
        cells, weights = [own_cells], [self.weights[own]]
        for j in sorted(neighbours):
            m = self.mirrors[j]
            c = np.asarray(m.cells, dtype=np.int64)
            keep = free[c] & near(c) & ~self.held[c]
            cells.append(c[keep])
            weights.append(np.asarray(m.weights)[keep])
        return np.concatenate(cells), np.concatenate(weights), cells[0]

    def density(self, states: np.ndarray) -> np.ndarray:
        """The PHD mass held on known free cells, as an (ny, nx) grid (the planner's, the recording's)."""
        free_held = self.held & (states.reshape(-1) == FREE)
        return np.where(free_held, self.weights, 0.0).reshape(states.shape)


def near_cells(cells: np.ndarray, shape: tuple[int, int], reach: int):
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


def sorted_unique(cells: np.ndarray) -> np.ndarray:
    """``np.unique(cells)``, without the sort when ``cells`` is already strictly increasing (as sent)."""
    if cells.size < 2 or bool(np.all(cells[1:] > cells[:-1])):
        return cells
    return np.unique(cells)


def in_sorted(values: np.ndarray, sorted_cells: np.ndarray) -> np.ndarray:
    """``np.isin(values, sorted_cells)`` for an increasing ``sorted_cells`` (a sensor's view): one binary
    search per value instead of sorting both."""
    if sorted_cells.size == 0:
        return np.zeros(np.shape(values), dtype=bool)
    at = np.minimum(np.searchsorted(sorted_cells, values), sorted_cells.size - 1)
    return sorted_cells[at] == values
