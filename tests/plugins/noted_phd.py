"""A target filter plug-in: the paper's grid PHD that also notes, in typed payloads, the mass it sends.

An example of a filter plug-in (:class:`agents.plugins.TargetFilter`):
``robot.filter = "plugins.noted_phd:NotedPhd"``. Each hand-off and each
Checkpoint carries a :class:`MassNote` with the mass of its cells, and the
receiver checks the note against the cells before it uses them (a note
missing or wrong fails the step, so the run stalls and a test sees it). Its
targets are the grid PHD's, to the bit: only the payloads are new, which is
what ``tests/test_plugins.py`` checks through both engines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from agents.holdings import GridPhd
from protocol.messages import Float, Payload, wire


@dataclass(frozen=True, eq=False)
class MassNote(Payload):
    """The PHD mass of the cells a message carries [targets]."""

    KIND: ClassVar[str] = "mass_note"
    mass: float = wire(Float(min=0.0))


class NotedPhd(GridPhd):
    """The grid PHD, with a :class:`MassNote` on every hand-off and Checkpoint (checked on arrival)."""

    payload_type = MassNote

    def __init__(self, config, geometry) -> None:
        super().__init__(config, geometry)
        self.notes_checked = 0  # hand-off notes that matched their cells (over the run)

    def hand_offs(self, prediction, owner_flat, me, views) -> dict:
        return {j: h._replace(payload=MassNote(mass=float(h.handoff_weights.sum())))
                for j, h in super().hand_offs(prediction, owner_flat, me, views).items()}

    def merge(self, updates, states, owner_flat, me) -> None:
        for j, lu, note in updates:
            if note is None or not math.isclose(note.mass, float(lu.handoff_weights.sum()), rel_tol=1e-12,
                                                 abs_tol=1e-300):
                raise ValueError(f"robot {me}: robot {j}'s hand-off note {note} does not match its cells")
            self.notes_checked += 1
        super().merge(updates, states, owner_flat, me)

    def checkpoint(self):
        cells, weights, _ = super().checkpoint()
        return cells, weights, MassNote(mass=float(weights.sum()))
