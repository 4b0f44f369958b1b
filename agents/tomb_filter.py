"""The TOMB/P as a robot's target filter (``robot.filter = "tomb"``): Bernoulli tracks over the grid PHD.

The equations are :mod:`agents.tomb`'s; this is how a robot holds them in
the paper's distributed way (:class:`agents.plugins.TargetFilter`):

- the **undetected intensity** ``D_u`` is held exactly as the grid PHD is
  (:class:`agents.holdings.GridPhd`: cells with their mass, hand-offs,
  birth once per cell, mirrors), except that a scan multiplies it by
  ``1 - p_d`` in view: a detection moves that mass into a track;
- each **track** is held by one robot, the owner of the cell of its mean: it
  is handed to that link in the LinkUpdate's payload when its mean crosses a
  cell border, kept in the Checkpoint's payload (so a dead robot's tracks
  are taken over with its mass), and reported by its holder alone;
- the whole **Checkpoint** (``D_u`` and the tracks) goes to
  ``MIRROR_COPIES`` of the robot's links, the others get it bare: no link
  extracts estimates from a mirror, as the grid PHD's cell neighbours do,
  so a mirror only keeps the mass of a robot that dies;
- a scan of sensor ``s`` is one exchange of the corrector: each robot's
  share of each measurement is the moments of its undetected intensity
  about the measurement (``lambda_u`` first), and its payload
  (:class:`TombRows`) the association rows ``psi`` of its tracks that may
  have taken one; the sensing robot sums the moments, runs
  ``LBP_ROUNDS`` rounds of belief propagation over all the rows
  (:func:`agents.tomb.round_normalisers`) and sends each round's ``eta``
  back; each holder replays the rounds for its own tracks
  (:func:`agents.tomb.replayed_marginals`) and updates them and its cells,
  and the sensing robot opens the tracks of first detections (labels
  ``(step, s, j)``). So the team computes the centralised filter's rounds
  with one exchange per sensor.

The per-cell density the planner and NUSC use is ``D_u`` plus each track's
existence at the cell of its mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from agents import tomb as tb
from agents.holdings import GridPhd, in_sorted
from protocol.errors import ProtocolError
from protocol.grid import FREE, GridGeometry
from protocol.messages import Arr, Payload, wire

#: Columns of a robot's share of one measurement: the moments of its ``D_u`` (``lambda_u`` first).
SHARE_COLUMNS = len(tb.MOMENTS)
#: Rounds of belief propagation per scan: the sensing robot runs them all and sends each round's ``eta``.
LBP_ROUNDS = 3
#: Links of the next step that get a robot's whole Checkpoint (:func:`agents.holdings.mirror_holders`): its
#: estimates are its own tracks, so a mirror serves only to take a dead robot's mass over, and three copies
#: keep it unless the robot and all three holders die in the same step.
MIRROR_COPIES = 3


#: The upper triangle of a track's 4 x 4 covariance, row by row: the 10 numbers a symmetric P needs.
_TRIU = np.triu_indices(4)


@dataclass(frozen=True, eq=False)
class TombTracks(Payload):
    """Tracks on the wire: what a hand-off moves to a link, or what a robot holds (its Checkpoint).

    ``P_triu`` is each covariance's upper triangle (row by row, 10 numbers): the
    filter keeps every ``P`` exactly symmetric, so the receiver rebuilds it
    bit for bit. ``label`` as int32 (a step count and robot ids fit).
    """

    KIND: ClassVar[str] = "tomb_tracks"
    r: np.ndarray = wire(Arr("<f8", (None,), finite=True, min=0.0, max=1.0))
    m: np.ndarray = wire(Arr("<f8", (None, 4), finite=True))
    P_triu: np.ndarray = wire(Arr("<f8", (None, 10), finite=True))
    label: np.ndarray = wire(Arr("<i4", (None, 3), min=0))

    def validate(self) -> None:
        n = len(self.r)
        for name in ("m", "P_triu", "label"):
            if len(getattr(self, name)) != n:
                raise ProtocolError(f"has {len(getattr(self, name))} rows for {n} tracks", name)

    @staticmethod
    def of(t: tb.Tracks) -> TombTracks:
        return TombTracks(r=t.r, m=t.m, P_triu=t.P[:, _TRIU[0], _TRIU[1]], label=t.label.astype(np.int32))

    def tracks(self) -> tb.Tracks:
        n = len(self.r)
        P = np.zeros((n, 4, 4))
        P[:, _TRIU[0], _TRIU[1]] = np.asarray(self.P_triu)
        P[:, _TRIU[1], _TRIU[0]] = np.asarray(self.P_triu)
        return tb.Tracks(np.asarray(self.r, float), np.asarray(self.m, float), P, np.asarray(self.label, np.int64))


@dataclass(frozen=True, eq=False)
class TombRows(Payload):
    """A share's association weights: ``psi`` (n, M), the row of each of the sender's tracks that may have
    taken one of the sensor's M measurements (:func:`agents.tomb.association_weights`; rows of zeros are
    not sent)."""

    KIND: ClassVar[str] = "tomb_rows"
    psi: np.ndarray = wire(Arr("<f8", (None, None), finite=True, min=0.0))


class TombFilter(GridPhd):
    """The TOMB/P held by one robot: ``D_u`` as :class:`GridPhd`'s cells and weights, and its tracks."""

    payload_type = TombTracks
    share_columns = SHARE_COLUMNS
    share_payload_type = TombRows
    total_columns = LBP_ROUNDS
    mirror_copies = MIRROR_COPIES

    def __init__(self, config, geometry: GridGeometry) -> None:
        super().__init__(config, geometry)
        self.tomb = tb.TombModel(lbp_rounds=LBP_ROUNDS, track_survival=config.track_survival,
                                 recycle_sigma_m=config.track_recycle_sigma_m)
        self.F, self.Q = tb.cv_matrices(self.model.dt_s, self.tomb.accel_psd_m2_s3)
        self.tracks = tb.Tracks.empty()
        self.step = -1  # the step being run (counted by predict)
        self.me = -1
        self._free = np.zeros(geometry.size, bool)  # the known free cells of this step's map (flat)
        self._scan: dict | None = None  # the sensor whose share was computed last (partial, then apply)
        self._sums: np.ndarray | None = None  # its own sensor's summed shares (total, then apply)

    def copy(self) -> TombFilter:
        other = super().copy()  # (tracks are never changed in place: sharing them is safe)
        other._scan = other._sums = None
        return other

    @property
    def mass(self) -> float:
        return float(self.weights.sum() + self.tracks.r.sum())

    def _track_cells(self, tracks: tb.Tracks) -> np.ndarray:
        """The cell of each track (:func:`agents.tomb.track_cells`, on this robot's map)."""
        return tb.track_cells(tracks, self.geometry, self._free)

    def _track_mass(self) -> np.ndarray:
        """Each cell's existence mass of the tracks whose cell it is (flat)."""
        return np.bincount(self._track_cells(self.tracks), weights=self.tracks.r, minlength=self.geometry.size)

    def take_initial(self, owner_flat: np.ndarray, me: int) -> None:
        super().take_initial(owner_flat, me)
        self.me = me

    def predict(self, states: np.ndarray):
        """``GridPhd``'s prediction of ``D_u`` (Eq. 1, push form) and the tracks'; the tracks too spread to
        locate a target go back into the predicted ``D_u`` (:func:`agents.tomb.recycle`)."""
        self.step += 1
        self._free = states.reshape(-1) == FREE
        self.tracks, add = tb.recycle(tb.predict_tracks(self.tracks, self.F, self.Q, self.tomb.track_survival),
                                      self.tomb, self.geometry, self._free)
        w, held = super().predict(states)
        return w + add, held | (add > 0)

    def hand_offs(self, prediction, owner_flat: np.ndarray, me: int, views: dict[int, np.ndarray]) -> dict:
        """``GridPhd``'s hand-offs of ``D_u``, and each track to the link that owns its cell (the rest it
        keeps); the mass a link sees in its view counts the tracks kept there."""
        self.me = me
        out = super().hand_offs(prediction, owner_flat, me, views)
        owner = owner_flat[self._track_cells(self.tracks)]
        handed = {j: self.tracks.select(owner == j) for j in views}
        self.tracks = self.tracks.select(~np.isin(owner, np.fromiter(views, dtype=np.int64, count=len(views))))
        kept_mass = self._track_mass() if len(self.tracks) else None  # (the same for every link)
        for j, h in out.items():
            cells = np.asarray(h.kept_cells, dtype=np.int64)
            in_view = in_sorted(cells, views[j])
            extra = kept_mass[cells[in_view]] if kept_mass is not None else 0.0
            out[j] = h._replace(kept_weights_in_view=h.kept_weights_in_view + extra,
                                payload=TombTracks.of(handed[j]) if len(handed[j]) else None)  # (no bytes for none)
        return out

    def merge(self, updates: list, states: np.ndarray, owner_flat: np.ndarray, me: int) -> None:
        super().merge(updates, states, owner_flat, me)
        self._free = states.reshape(-1) == FREE
        got = [payload.tracks() for _j, _h, payload in updates if payload is not None]
        self.tracks = tb.Tracks.concat([self.tracks, *got])

    # -- the corrector: one exchange per sensor, every round of belief propagation at the sensing robot
    def touches(self, fov: np.ndarray) -> bool:
        return super().touches(fov) or bool(self._pd(fov).any())

    def _fov_mask(self, fov: np.ndarray) -> np.ndarray:
        mask = np.zeros(self.geometry.size, bool)
        mask[fov] = True
        return mask & self._free

    def _pd(self, fov: np.ndarray) -> np.ndarray:
        return tb.detection_probabilities(self.tracks, self.model.p_d, self.geometry, self._free, self._fov_mask(fov))

    def partial(self, cells: np.ndarray, fov: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, TombRows | None]:
        """This robot's share of each measurement: the moments of its ``D_u`` in view about ``z - gate``
        (M, SHARE_COLUMNS, flat), and the association rows of its tracks that may have taken one."""
        model = self.model
        Z = np.asarray(Z, float).reshape(-1, 2)
        pd = self._pd(fov)
        lik, _, K = tb.track_likelihoods(self.tracks, Z, model.noise_var_m2, self.tomb.gate_sigmas)
        psi = tb.association_weights(self.tracks, pd, lik)
        own = cells[in_sorted(cells, fov)]
        about = Z - model.gate_radius_m
        moments = tb.undetected_moments(model, own, self.weights[own], Z, about=about)
        rows = psi[psi.any(axis=1)]
        self._scan = dict(Z=Z, pd=pd, K=K, psi=psi, rows=rows, about=about)
        return moments.reshape(-1), TombRows(psi=rows) if len(rows) else None

    def check_share(self, payload: TombRows, Z: np.ndarray) -> str:
        M = len(np.asarray(Z).reshape(-1, 2))
        psi = np.asarray(payload.psi)
        return "" if psi.shape[1] == M else f"{psi.shape[1]} association columns for {M} measurements"

    def total(self, area_m2: float, Z: np.ndarray, summed: np.ndarray, payloads: list) -> np.ndarray:
        """Each round's ``eta`` (LBP_ROUNDS, M), flat (:func:`agents.tomb.round_normalisers`), from ``c =
        kappa + lambda_u`` and every track's row (its own, then its links' in id order); the summed moments
        are kept for this robot's apply."""
        M = len(np.asarray(Z).reshape(-1, 2))
        sums = np.asarray(summed, float).reshape(M, SHARE_COLUMNS)
        self._sums = sums
        kappa = self.model.clutter_rate / area_m2 if area_m2 > 0 else 0.0
        rows = np.concatenate([self._scan["rows"], *(np.asarray(p.psi) for p in payloads)]).reshape(-1, M)
        return tb.round_normalisers(rows, kappa + sums[:, 0], LBP_ROUNDS).reshape(-1)

    def apply(self, cells: np.ndarray, fov: np.ndarray, Z: np.ndarray, eta: np.ndarray) -> None:
        model = self.model
        Z = np.asarray(Z, float).reshape(-1, 2)
        own = cells[in_sorted(cells, fov)]
        self.weights[own] *= 1.0 - model.p_d
        scan, sums = self._scan, self._sums
        self._scan = self._sums = None
        if len(Z) == 0:
            pd = self._pd(fov)
            p = np.ones((len(self.tracks), 1))
            updated = tb.update_tracks(self.tracks, pd, Z, p, np.zeros((len(self.tracks), 4, 2)), model.noise_var_m2)
            born = tb.Tracks.empty()
        else:
            etas = np.asarray(eta, float).reshape(LBP_ROUNDS, len(Z))
            p = tb.replayed_marginals(scan["psi"], etas)
            updated = tb.update_tracks(self.tracks, scan["pd"], Z, p, scan["K"], model.noise_var_m2)
            born = tb.Tracks.empty()
            if sums is not None:  # its own sensor: it opens the first detections' tracks
                born = tb.new_tracks(model, self.tomb, Z, sums, etas[-1], self.step, self.me, about=scan["about"])
        t = tb.Tracks.concat([updated, born])
        self.tracks = t.select(t.r >= self.tomb.prune_below)

    # -- what the rest of the robot sees
    def view(self, fov: np.ndarray) -> np.ndarray:
        held = fov[self.held[fov]]
        return self.weights[held] + self._track_mass()[held]

    def checkpoint(self) -> tuple[np.ndarray, np.ndarray, object]:
        cells, weights, _ = super().checkpoint()
        return cells, weights, TombTracks.of(self.tracks) if len(self.tracks) else None  # (no bytes for none)

    def adopt(self, dead: int, me: int, is_live) -> float | None:
        m = self.mirrors.get(dead)
        mass = super().adopt(dead, me, is_live)
        if mass is None or m is None or m.payload is None:
            return mass
        theirs = m.payload.tracks()
        self.tracks = tb.Tracks.concat([self.tracks, theirs])
        self.mass_adopted += float(theirs.r.sum())
        return mass + float(theirs.r.sum())

    def estimates(self, states: np.ndarray, neighbours, min_mass: float) -> tuple[np.ndarray, np.ndarray]:
        """The tracks it holds with ``r >= report_above``: their positions and existences."""
        keep = self.tracks.r >= self.tomb.report_above
        return self.tracks.m[keep, :2].copy(), self.tracks.r[keep].copy()

    def density(self, states: np.ndarray) -> np.ndarray:
        return super().density(states) + self._track_mass().reshape(states.shape)

