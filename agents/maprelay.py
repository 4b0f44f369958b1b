"""A robot's explored map and the map relay: the cells each link has not had yet (Sec. III-A, E_known).

A robot's map only grows: a cell once known stays known, and occupied
wins over free. Each step it sends each link, in its RobotState, every cell
it learned since the last delta that link got (all of its known map to a
link never linked before), so that linked robots partition the same known
space. ``learned_seq`` counts the changes of the map (not a clock): a cell's
entry is the count at which it became known or changed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.grid import FREE, UNKNOWN, GridGeometry

_NO_CELLS = np.zeros(0, dtype=np.int64)
_NO_CELLS.flags.writeable = False


@dataclass
class KnownMap:
    """The explored map (``states``, ``(ny, nx)`` int8) and, per cell and per link, what was relayed."""

    states: np.ndarray
    learned_seq: np.ndarray  # (n,) the change count at which each cell became known (-1: unknown)
    seq: int = 0  # changes so far
    sent_seq: dict[int, int] = field(default_factory=dict)  # link -> the change count already sent to it

    @classmethod
    def unknown(cls, geometry: GridGeometry) -> KnownMap:
        return cls(np.full(geometry.shape, UNKNOWN, dtype=np.int8), np.full(geometry.size, -1, dtype=np.int64))

    def copy(self) -> KnownMap:
        return KnownMap(self.states.copy(), self.learned_seq.copy(), self.seq, dict(self.sent_seq))

    def integrate(self, cells: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Grow-only union with cells ``cells`` (flat) in ``states``. Returns the flat cells that became free or
        stopped being free (what a free-space graph depends on; an unknown cell found occupied is not one)."""
        if cells.size == 0:
            return _NO_CELLS
        flat = self.states.reshape(-1)
        old = flat[cells]
        new = np.where(old == UNKNOWN, states, np.maximum(old, states))
        changed = new != old
        if not changed.any():
            return _NO_CELLS
        flat[cells[changed]] = new[changed]
        self.seq += 1
        self.learned_seq[cells[changed]] = self.seq
        return cells[changed & ((new == FREE) | (old == FREE))]

    def send_to(self, link: int) -> tuple[int, int]:
        """``(mark, before)``: the delta for ``link`` is every cell learned after ``mark`` (``mark == seq``:
        nothing new, the empty delta); ``before`` is what it had been sent until now, which an Unlink restores."""
        before = self.sent_seq.get(link, -1)
        self.sent_seq[link] = self.seq
        return min(before, self.seq), before

    def cells_since(self, mark: int) -> np.ndarray:
        """The flat cells learned after change ``mark``, increasing."""
        return np.flatnonzero(self.learned_seq > mark) if mark < self.seq else _NO_CELLS
