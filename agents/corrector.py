"""The distributed iterated corrector of the PHD (Eq. 2), sensor by sensor in increasing id.

For each sensor ``s`` of the step (the robot's own and its links'), a
robot needs ``eta_s``, the total normalisers of ``s``'s measurements, then
updates the cells it holds:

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
before ``s`` that touches its cells, so the result equals the centralised
iterated corrector (``tests/test_distributed_phd.py``). A sensor with no
detection needs no normaliser, so none is exchanged for it, and the sensing
robot sends its total only to the links that hold cells of its field of
view (each partial says whether its sender does). The corrector is done
when every sensor is applied (or skipped) and every normaliser of the step
is sent and received, so none arrives after the step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents import plugins
from agents.step import Outgoing, Sensor
from protocol.messages import PartialNormaliser, TotalNormaliser


@dataclass
class IteratedCorrector:
    """Where one robot is in its step's iterated corrector (module docstring)."""

    me: int
    step: int
    attempt: int
    order: list[int] = field(default_factory=list)  # sensor ids, increasing
    cursor: int = 0  # order[cursor] is the next sensor to apply
    partials_sent: dict = field(default_factory=dict)  # links' sensors it sent its share of -> it touched them
    partials_in: dict[int, PartialNormaliser] = field(default_factory=dict)  # links' shares of its own
    share_payloads: dict = field(default_factory=dict)  # link -> its share's filter payload (decoded), if any
    own_partial: np.ndarray | None = None  # its own share of its own sensor
    own_eta: np.ndarray | None = None  # its own sensor's total, once computed (and sent)
    totals_in: dict[int, TotalNormaliser] = field(default_factory=dict)  # links' totals
    held_cells: np.ndarray | None = None  # the known free cells it holds (fixed through the corrector)

    def take_partial(self, msg: PartialNormaliser, payload=None) -> str:
        """Keep a link's share of this robot's sensor and its decoded filter payload; why not (``""``: kept)."""
        if msg.sensor != self.me or msg.sender in self.partials_in:
            return "duplicate or misaddressed partial normaliser"
        self.partials_in[msg.sender] = msg
        if payload is not None:
            self.share_payloads[msg.sender] = payload
        return ""

    def take_total(self, msg: TotalNormaliser) -> str:
        """Keep a link's total of its own sensor; why not (``""``: kept)."""
        if msg.sender in self.totals_in:
            return "duplicate total normaliser"
        self.totals_in[msg.sender] = msg
        return ""

    def run(self, flt, sensors: dict[int, Sensor], links: set[int], states: np.ndarray) -> list[Outgoing]:
        """Apply the sensors as far as the normalisers that have come allow (the module's table).

        ``flt`` is the robot's target filter (:class:`agents.plugins.TargetFilter`),
        which computes its shares and applies the update to what it holds.
        """
        out: list[Outgoing] = []
        if self.held_cells is None:
            self.held_cells = flt.corrector_cells(states)
        cells = self.held_cells
        while self.cursor < len(self.order):
            sid = self.order[self.cursor]
            s = sensors[sid]
            if len(s.Z) == 0:
                eta = np.zeros(0)  # Eq. (2) is the factor 1 - p_d on F_s
            elif sid != self.me:  # a link's
                if sid not in self.partials_sent:
                    # Whether it touches F_s is decided once, with its share: what it holds changes as it
                    # applies sensors (a filter's tracks), and the sensing robot answers by the share's word.
                    touches = self.partials_sent[sid] = flt.touches(s.fov)
                    share, payload = flt.partial(cells, s.fov, s.Z)
                    out.append((sid, PartialNormaliser(step=self.step, sender=self.me, sensor=sid,
                                                       eta_partial=share, holds_fov_cells=touches,
                                                       attempt=self.attempt,
                                                       payload=plugins.packed("filter", flt, payload,
                                                                              "share_payload_type"))))
                touches = self.partials_sent[sid]
                if not touches:
                    self.cursor += 1
                    continue
                if sid not in self.totals_in:
                    return out  # wait for the sensing robot's total
                eta = np.asarray(self.totals_in[sid].eta)
            else:  # its own
                if self.own_partial is None:
                    self.own_partial, _ = flt.partial(cells, s.fov, s.Z)  # (its own payload stays with it)
                if self.own_eta is None:
                    if not all(j in self.partials_in for j in links):
                        return out  # wait for every link's share
                    out += self._send_total(flt, s, links)
                eta = self.own_eta
            flt.apply(cells, s.fov, s.Z, eta)
            self.cursor += 1
        return out

    def _send_total(self, flt, s: Sensor, links: set[int]) -> list[Outgoing]:
        """This robot's own sensor: sum every share (in id order), Eq. (2)'s total, to the links holding F_s."""
        summed = self.own_partial.copy()
        for j in sorted(links):
            summed = summed + np.asarray(self.partials_in[j].eta_partial)
        payloads = [self.share_payloads[j] for j in sorted(links) if j in self.share_payloads]
        self.own_eta = flt.total(s.area_m2, s.Z, summed, payloads)
        total = TotalNormaliser(step=self.step, sender=self.me, eta=self.own_eta, attempt=self.attempt)
        return [(j, total) for j in sorted(links) if self.partials_in[j].holds_fov_cells]

    def done(self, sensors: dict[int, Sensor], links: set[int], flt) -> bool:
        """Every sensor applied, and every normaliser of the step sent and received (none arrives late)."""
        return self.cursor >= len(self.order) and not self.missing(sensors, links, flt)

    def missing(self, sensors: dict[int, Sensor], links: set[int], flt) -> set[tuple[int, str]]:
        """The normalisers this robot still waits for: ``(robot, kind)``."""
        out = set()
        own = sensors.get(self.me)
        if own is not None and len(own.Z) and self.own_eta is None:
            out |= {(j, PartialNormaliser.KIND) for j in links if j not in self.partials_in}
        for j in links:
            s = sensors.get(j)
            if s is None or not len(s.Z) or j in self.totals_in:
                continue
            touches = self.partials_sent.get(j)  # (as its share said, once sent)
            if touches if touches is not None else flt.touches(s.fov):
                out.add((j, TotalNormaliser.KIND))
        return out

