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
  over (``docs/design.md``, "A robot that dies").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from agents import phd as phdlib
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from protocol.messages import LinkUpdate

#: How far beyond its own cells a robot looks at its neighbours' PHD when it extracts estimates [m]:
#: the ``region_radius_m`` (2 m) plus the ``merge_radius_m`` (1 m) of ``phd.extract_estimates``.
ESTIMATE_HALO_M = 3.0


@dataclass
class Mirror:
    """A link's PHD mass as it begins ``step`` (its Checkpoint), and its links of that step."""

    step: int
    links: tuple[int, ...]
    cells: np.ndarray
    weights: np.ndarray


@dataclass
class PhdHoldings:
    """The cells a robot holds (``held``) with their PHD mass (``weights``, flat), and its links' mirrors."""

    weights: np.ndarray
    held: np.ndarray
    mirrors: dict[int, Mirror] = field(default_factory=dict)  # link -> its latest Checkpoint
    mass_adopted: float = 0.0  # over the run: mass taken over from dead robots' mirrors

    @classmethod
    def empty(cls, n_cells: int) -> PhdHoldings:
        return cls(np.zeros(n_cells), np.zeros(n_cells, dtype=bool))

    def copy(self) -> PhdHoldings:
        # Mirrors are replaced, never changed in place: a copy of the dict keeps them as they are.
        return PhdHoldings(self.weights.copy(), self.held.copy(), dict(self.mirrors), self.mass_adopted)

    @property
    def mass(self) -> float:
        """The PHD mass held (the expected number of targets, unknown cells included)."""
        return float(self.weights.sum())

    def take_initial(self, owner_flat: np.ndarray, me: int, prior_per_cell: float) -> None:
        """The initial holdings: every cell this robot owns in its step-0 diagram, with the prior mass."""
        self.held[:] = owner_flat == me
        self.weights[:] = np.where(self.held, prior_per_cell, 0.0)

    def predict(self, model: phdlib.PhdModel, kernels: phdlib.KernelCache, states: np.ndarray):
        """Predict (Eq. 1, without birth) the mass held, in push form: K applied to its mass.

        Mass on unknown cells stays as it is. Returns the predicted mass
        per cell and where it is (which may now lie in other robots' cells).
        """
        flat_states = states.reshape(-1)
        free = flat_states == FREE
        held_free = self.held & free
        w = np.where(held_free, self.weights, 0.0)
        pushed = kernels.push(model, free.reshape(states.shape), w, np.flatnonzero(held_free))
        unknown_held = self.held & (flat_states == UNKNOWN)
        return np.where(unknown_held, self.weights, 0.0) + pushed, unknown_held | (pushed > 0)

    def route(self, owner_flat: np.ndarray, me: int, new_w: np.ndarray, new_held: np.ndarray):
        """Keep what this robot owns (or nobody else does); the rest goes to its owner.

        Returns ``(kept, routed, routed_to)``: the flat cells kept, those
        handed off and the robot each goes to. ``new_w`` keeps the mass of both.
        """
        route = new_held & (owner_flat != me) & (owner_flat >= 0)
        keep = new_held & ~route
        routed = np.flatnonzero(route)
        self.held = keep
        self.weights = np.where(keep, new_w, 0.0)
        return np.flatnonzero(keep), routed, owner_flat[routed]

    def merge_handoffs(self, updates: list[LinkUpdate], states: np.ndarray) -> None:
        """Add the hand-offs (in sender order, so sums are reproducible) and drop the occupied cells."""
        for h in updates:
            cells = np.asarray(h.handoff_cells, dtype=np.int64)
            np.add.at(self.weights, cells, np.asarray(h.handoff_weights))
            self.held[cells] = True
        occupied = states.reshape(-1) == OCCUPIED
        self.weights[occupied] = 0.0
        self.held[occupied] = False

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

    def adopt(self, dead: int, me: int, is_live) -> float | None:
        """Robot ``dead`` died: if this robot is the lowest-id live robot of its links, take over the mass
        ``dead`` began the step with (its mirror). Returns that mass, or None if it is not this robot's."""
        m = self.mirrors.pop(dead, None)
        if m is None:
            return None
        live = sorted(j for j in m.links if j != dead and is_live(j))
        if not live or live[0] != me:
            return None
        cells = np.asarray(m.cells, dtype=np.int64)
        np.add.at(self.weights, cells, np.asarray(m.weights))
        self.held[cells] = True
        mass = float(np.sum(m.weights))
        self.mass_adopted += mass
        return mass

    def estimate_input(self, states: np.ndarray, neighbours, geometry: GridGeometry,
                       halo_m: float = ESTIMATE_HALO_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the estimates are extracted from: ``(cells, weights, own_cells)``.

        The known free cells this robot holds, then its cell neighbours'
        (their Checkpoint of this step) within ``halo_m`` of them; the
        estimates are the peaks among ``own_cells``, so a target on a cell
        border is reported once, by the robot that holds its peak.
        """
        g = geometry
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

    def phd_grid(self, states: np.ndarray) -> np.ndarray:
        """The PHD mass held on known free cells, as an (ny, nx) grid."""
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
