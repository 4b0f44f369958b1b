"""Track-oriented marginal multi-Bernoulli/Poisson filter (TOMB/P): Bernoulli tracks over the grid PHD.

The paper's grid PHD (:mod:`agents.phd`) loses a target it misses: with
``p_d = 0.8`` a missed target keeps 0.2 of its mass, two misses 0.04, and
its random-walk motion model lags a target that keeps its velocity. This
filter keeps the grid PHD for what it does well, the targets nobody has
seen yet, and follows every detected target as a Bernoulli track with a
constant-velocity Gaussian state:

- the **Poisson part** ``D_u`` is the intensity of the *undetected* targets
  on the grid cells: the paper's prior, birth and motion kernel (Eq. 1,
  :func:`agents.phd.predict_grid`), and after a scan the miss factor
  ``(1 - p_d)`` inside the field of view;
- the **multi-Bernoulli part** is the tracks: track ``i`` exists with
  probability ``r_i`` and, if it does, its state ``x = (x, y, vx, vy)`` is
  ``N(m_i, P_i)``. After a miss its existence falls from ``r`` to
  ``r (1 - p_d) / (1 - r p_d)`` (0.99 becomes 0.95), where the PHD keeps
  ``1 - p_d`` of the mass.

Each scan's measurements are associated by their *marginal* probabilities
(Williams 2015): every measurement is either a track's, a first detection of
an undetected target (weight ``lambda_u(z) = sum_c D_u(c) p_d g(z | c)``,
the PHD's own normaliser term) or clutter (``kappa = clutter_rate /
area(F)``). The marginals come from loopy belief propagation over that
association graph (Williams & Lau 2014), which converges, is exact on a
tree (one track, or one measurement), and needs only sums over tracks for
each measurement and sums over measurements for each track: the robot that
sensed the measurements runs the rounds over its links' tracks' rows, and
each holder replays them with the sums it sends back
(:func:`round_normalisers`, :func:`replayed_marginals`). Each track becomes the mixture of its miss and
of its detections weighted by those marginals, moment-matched to one
Gaussian; each measurement opens a new track whose existence is its
probability of being a first detection (:func:`new_tracks`). A track is
detectable where its cell (:func:`track_cells`) is in view, so a sensor that
can detect it always reaches the robot that holds it; a track that has
spread too far to locate its target (out of view it coasts) goes back into
the undetected intensity (:func:`recycle`).

Why this filter (issue 30's candidates: a labelled multi-Bernoulli filter, a
CPHD, Bernoulli tracks born from the PHD): a CPHD keeps the PHD's random
walk and loses a missed target's position; an LMB/GLMB update needs ranked
assignments (Murty) or Gibbs sampling over joint hypotheses of the whole
team's measurements, which a team cannot split by cells and whose sampling
would make the distributed filter differ from its centralised version. The
TOMB/P keeps one Bernoulli per track, needs only the per-measurement sums
the paper's distributed PHD already passes between neighbours, and keeps the
grid density that the NUSC (Eqs. 5-7) and the tracking goal are defined on.

References: J. L. Williams, "Marginal multi-Bernoulli filters: RFS
derivation of MHT, JIPDA, and association-based MeMBer", IEEE Trans.
Aerospace and Electronic Systems 51(3), 2015 (the TOMB/P, its Section V);
J. L. Williams and R. A. Lau, "Approximate evaluation of marginal
association probabilities with belief propagation", IEEE TAES 50(4), 2014
(the iteration of :func:`round_normalisers`); Y. Bar-Shalom, X. R. Li,
T. Kirubarajan, "Estimation with Applications to Tracking and Navigation",
2001, Sec. 6.3 (the constant-velocity model, the discretised continuous
white-noise acceleration).

Pure functions over numpy arrays, no I/O. Units: metres, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents import phd as phdlib
from protocol.errors import ConfigError

#: Acceleration spectral density of the constant-velocity model per axis [m^2/s^3]: the paper's targets
#: keep a random velocity (speed uniform below 1.5 m/s, E|v|^2 = 0.75 m^2/s^2) and draw a new one at
#: about 0.1 per second, so E|dv|^2 = 2 * 0.75 per change, 0.15 m^2/s^3 in all, 0.075 per axis.
DEFAULT_ACCEL_PSD_M2_S3 = 0.075


@dataclass(frozen=True)
class TombModel:
    """The TOMB/P's settings besides the grid PHD's (which :class:`agents.phd.PhdModel` holds).

    ``accel_psd_m2_s3``: the constant-velocity model's ``q``;
    ``track_survival``: a track's ``p_s`` per step (below 1 even where
    targets never vanish: a track that has lost its target must fade, and a
    track at ``r = 1`` would keep ``r = 1`` through any run of misses);
    ``recycle_sigma_m``: a track whose position's standard deviation (its
    covariance's larger axis) grows past this goes back into the undetected
    intensity (:func:`recycle`): out of view a track coasts and spreads, and
    its mean says no more than the PHD's diffuse mass would (2 m: the PHD
    estimates' region radius); ``recycle_below``: a track less likely than
    this goes back too (Williams 2015, Sec. VI: a Bernoulli of low existence
    is well approximated by Poisson intensity; most such tracks are a clutter
    measurement's, ``r = lambda_u / (kappa + lambda_u)`` where little
    undetected mass is left, and none is reported);
    ``new_speed_var_m2_s2``: the velocity variance per axis of a new track
    (speed uniform below ``v_max``: ``v_max^2 / 6``); ``gate_sigmas``: a
    measurement farther than this many sigmas (Mahalanobis) from a track
    is not its; ``prune_below``: tracks with a smaller existence are
    dropped; ``report_above``: tracks at least this likely are the
    estimates; ``lbp_rounds``: the rounds of belief propagation per scan
    (always all of them, so the team's rounds are the centralised filter's;
    on the paper mission's scans three rounds give the OSPA of rounds to
    convergence, one round 0.07 m more).
    """

    accel_psd_m2_s3: float = DEFAULT_ACCEL_PSD_M2_S3
    track_survival: float = 0.999
    recycle_sigma_m: float = 2.0
    recycle_below: float = 0.1
    new_speed_var_m2_s2: float = 1.5**2 / 6.0
    gate_sigmas: float = 4.0
    prune_below: float = 1e-4
    report_above: float = 0.5
    lbp_rounds: int = 3

    def __post_init__(self) -> None:
        for name in ("accel_psd_m2_s3", "new_speed_var_m2_s2", "gate_sigmas", "recycle_sigma_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"must be a finite number > 0, got {v!r}", f"tomb.{name}")
        if not (isinstance(self.track_survival, (int, float)) and 0.0 < self.track_survival <= 1.0):
            raise ConfigError(f"must be in (0, 1], got {self.track_survival!r}", "tomb.track_survival")
        for name in ("prune_below", "report_above", "recycle_below"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v < 1.0):
                raise ConfigError(f"must be in [0, 1), got {v!r}", f"tomb.{name}")
        if not (isinstance(self.lbp_rounds, int) and self.lbp_rounds >= 1):
            raise ConfigError(f"must be an integer >= 1, got {self.lbp_rounds!r}", "tomb.lbp_rounds")


@dataclass(frozen=True)
class Tracks:
    """The multi-Bernoulli part: ``n`` tracks, each with its existence, Gaussian state and label.

    ``r`` (n,) existence probabilities; ``m`` (n, 4) means ``(x, y, vx,
    vy)`` [m, m/s]; ``P`` (n, 4, 4) covariances; ``label`` (n, 3) int64,
    ``(step, sensor, index)`` of the measurement that opened the track
    (unique, so the order of tracks never depends on how they were computed).
    """

    r: np.ndarray
    m: np.ndarray
    P: np.ndarray
    label: np.ndarray

    @staticmethod
    def empty() -> Tracks:
        return Tracks(np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4, 4)), np.zeros((0, 3), np.int64))

    def __len__(self) -> int:
        return int(self.r.size)

    def select(self, keep: np.ndarray) -> Tracks:
        return Tracks(self.r[keep], self.m[keep], self.P[keep], self.label[keep])

    @staticmethod
    def concat(parts: list[Tracks]) -> Tracks:
        """The tracks of ``parts``, sorted by label."""
        if not parts:
            return Tracks.empty()
        t = Tracks(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("r", "m", "P", "label")))
        order = np.lexsort((t.label[:, 2], t.label[:, 1], t.label[:, 0]))
        return t.select(order)


def cv_matrices(dt_s: float, accel_psd_m2_s3: float) -> tuple[np.ndarray, np.ndarray]:
    """The constant-velocity model's ``F`` and ``Q`` (4, 4) for a step of ``dt_s`` (Bar-Shalom Eq. 6.3.2-4)::

        F = [[I, dt I], [0, I]]
        Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]
    """
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt_s
    q1 = accel_psd_m2_s3 * np.array([[dt_s**3 / 3.0, dt_s**2 / 2.0], [dt_s**2 / 2.0, dt_s]])
    Q = np.zeros((4, 4))
    Q[np.ix_([0, 2], [0, 2])] = q1
    Q[np.ix_([1, 3], [1, 3])] = q1
    return F, Q


def predict_tracks(tracks: Tracks, F: np.ndarray, Q: np.ndarray, p_s: float) -> Tracks:
    """Every track one step on: ``r p_s``, ``F m``, ``F P F^T + Q``."""
    m = tracks.m @ F.T
    P = F @ tracks.P @ F.T + Q
    return Tracks(tracks.r * p_s, m, 0.5 * (P + np.swapaxes(P, 1, 2)), tracks.label)


def recycle(tracks: Tracks, tomb: TombModel, geometry, free_flat_mask: np.ndarray) -> tuple[Tracks, np.ndarray]:
    """Tracks too spread to locate a target or too unlikely to be one, back into the undetected intensity
    (Williams 2015's recycling, Sec. VI): the tracks kept, and the mass to add per cell (flat).

    A track whose position covariance has an axis beyond ``recycle_sigma_m``,
    or whose existence is below ``recycle_below``, leaves its existence ``r``
    on the free cells within 3 sigmas of its mean,
    in proportion to its Gaussian at their centres (on its cell, if none).
    """
    add = np.zeros(geometry.size)
    if len(tracks) == 0:
        return tracks, add
    S = tracks.P[:, :2, :2]
    sigma_max = np.sqrt(np.linalg.eigvalsh(S)[:, -1])
    back = np.flatnonzero((sigma_max > tomb.recycle_sigma_m) | (tracks.r < tomb.recycle_below))
    nx, ny = geometry.nx, geometry.ny
    for i in back.tolist():
        mu, half = tracks.m[i, :2], 3.0 * sigma_max[i]
        lo = np.maximum(geometry.world_to_cell((mu - half)[None])[0], 0)
        hi = np.minimum(geometry.world_to_cell((mu + half)[None])[0], [nx - 1, ny - 1])
        ix, iy = np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1)
        flat = (iy[:, None] * nx + ix[None, :]).ravel()
        flat = flat[free_flat_mask[flat]] if flat.size else flat
        if flat.size:
            d = geometry.cell_to_world(geometry.unflat(flat)) - mu
            w = np.exp(-0.5 * np.einsum("ki,ij,kj->k", d, np.linalg.inv(S[i]), d))
        if flat.size and w.sum() > 0:
            add[flat] += tracks.r[i] * w / w.sum()
        else:
            add[track_cells(tracks.select([i]), geometry, free_flat_mask)[0]] += tracks.r[i]
    keep = np.ones(len(tracks), bool)
    keep[back] = False
    return tracks.select(keep), add


#: How far [cells] from its mean's cell a track's cell is looked for (:func:`track_cells`).
TRACK_CELL_REACH = 3
#: The offsets ``(dx, dy)`` looked at, nearest first (ties: by ``dy``, then ``dx``).
_NEAR = tuple(sorted(((dx, dy) for dy in range(-TRACK_CELL_REACH, TRACK_CELL_REACH + 1)
                      for dx in range(-TRACK_CELL_REACH, TRACK_CELL_REACH + 1)),
                     key=lambda o: (o[0] ** 2 + o[1] ** 2, o[1], o[0])))


def track_cells(tracks: Tracks, geometry, free_flat_mask: np.ndarray) -> np.ndarray:
    """The cell of each track (n,), flat: the cell of its mean if free, else the nearest free cell within
    :data:`TRACK_CELL_REACH` cells (:data:`_NEAR`; a constant-velocity mean can stray into a wall by the
    target it follows), else the mean's cell. Who holds the track (the owner of this cell) and whether a sensor can detect it (this
    cell in view) both follow it, so a sensor that can detect a track always reaches its holder: its field
    of view meets the holder's cell, as the links of the PHD's corrector require."""
    n = len(tracks)
    if n == 0:
        return np.zeros(0, np.int64)
    nx, ny = geometry.nx, geometry.ny
    base = geometry.world_to_cell(tracks.m[:, :2])  # (n, 2) as (ix, iy)
    off = np.array(_NEAR)
    cand = base[:, None, :] + off[None, :, :]  # (n, len(_NEAR), 2)
    inside = (cand[..., 0] >= 0) & (cand[..., 0] < nx) & (cand[..., 1] >= 0) & (cand[..., 1] < ny)
    flat = np.where(inside, cand[..., 1] * nx + cand[..., 0], 0)
    ok = inside & free_flat_mask[flat]
    first = np.argmax(ok, axis=1)
    clipped = np.clip(base, 0, [nx - 1, ny - 1])
    own = clipped[:, 1] * nx + clipped[:, 0]
    return np.where(ok.any(axis=1), flat[np.arange(n), first], own).astype(np.int64)


def detection_probabilities(tracks: Tracks, p_d: float, geometry, free_flat_mask: np.ndarray,
                            fov_flat_mask: np.ndarray) -> np.ndarray:
    """Each track's ``p_d`` (n,): ``p_d`` if its cell (:func:`track_cells`) is in the field of view, else 0."""
    cells = track_cells(tracks, geometry, free_flat_mask)
    return np.where(fov_flat_mask[cells], p_d, 0.0) if cells.size else np.zeros(0)


def track_likelihoods(tracks: Tracks, Z: np.ndarray, noise_var_m2: float,
                      gate_sigmas: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``g(z_j | track i)`` (n, M): the Gaussian ``N(z_j; H m_i, S_i)`` with ``S_i = H P_i H^T + R``, 0 beyond
    the gate; and each track's innovation covariance ``S`` (n, 2, 2) and gain ``K`` (n, 4, 2)."""
    n, M = len(tracks), len(Z)
    R = noise_var_m2 * np.eye(2)
    S = tracks.P[:, :2, :2] + R
    Sinv = np.linalg.inv(S) if n else np.zeros((0, 2, 2))
    K = tracks.P[:, :, :2] @ Sinv
    if n == 0 or M == 0:
        return np.zeros((n, M)), S, K
    d = Z[None, :, :] - tracks.m[:, None, :2]  # (n, M, 2)
    d2 = np.einsum("nmi,nij,nmj->nm", d, Sinv, d)
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    g = np.exp(-0.5 * d2) / (2.0 * math.pi * np.sqrt(det))[:, None]
    g[d2 > gate_sigmas**2] = 0.0
    return g, S, K


def association_weights(tracks: Tracks, pd: np.ndarray, lik: np.ndarray) -> np.ndarray:
    """``psi`` (n, M): track ``i``'s weight for measurement ``j`` relative to its miss,
    ``r_i p_d,i g(z_j | i) / (1 - r_i p_d,i)`` (Williams 2015, Eq. 47)."""
    r = tracks.r
    miss = 1.0 - r * pd
    return np.divide((r * pd)[:, None] * lik, miss[:, None], out=np.zeros_like(lik), where=miss[:, None] > 0)


def track_messages(psi: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Williams & Lau 2014, Eq. (30): ``nu_ij = psi_ij / (1 + sum_{j' != j} psi_ij' mu_ij')`` (n, M).

    Each track's own measurements only: a robot computes it for the tracks it holds."""
    pm = psi * mu
    return psi / (1.0 + pm.sum(axis=1, keepdims=True) - pm)


def measurement_messages(eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Williams & Lau 2014, Eq. (31): ``mu_ij = 1 / (c_j + sum_{i' != i} nu_i'j) = 1 / (eta_j - nu_ij)`` (n, M).

    ``eta_j = c_j + sum_i nu_ij`` (M,) is a sum over every track of the team:
    the one number per measurement the robots exchange in each round."""
    return 1.0 / np.maximum(eta[None, :] - nu, 1e-300)


def marginals(psi: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """``p`` (n, M + 1): column 0 the probability that track ``i`` took no measurement, column ``j + 1`` that it
    took ``z_j``: ``psi_ij mu_ij / (1 + sum_j' psi_ij' mu_ij')`` (rows sum to 1)."""
    pm = psi * mu
    denom = 1.0 + pm.sum(axis=1, keepdims=True)
    return np.concatenate([1.0 / denom, pm / denom], axis=1)


def round_normalisers(psi: np.ndarray, c: np.ndarray, rounds: int) -> np.ndarray:
    """Loopy belief propagation over the association graph (Williams & Lau 2014, Eqs. 30-31): ``eta`` (rounds,
    M) of each round from ``mu = 1``, ``eta_j = c_j + sum_i nu_ij``.

    ``psi`` (n, M): :func:`association_weights` of every track that may have
    taken a measurement (a row of zeros adds nothing); ``c`` (M,):
    measurement ``j``'s weight of being no track's (a first detection or
    clutter, ``lambda_u(z_j) + kappa``). ``c_j / eta_j`` of the last round
    is the probability that ``z_j`` is no track's. The sensing robot stacks
    its own and its links' rows and runs the rounds; with these ``eta`` each
    holder gets its tracks' marginals (:func:`replayed_marginals`).
    """
    psi = np.asarray(psi, float)
    c = np.maximum(np.asarray(c, float), 1e-300)  # (a measurement nothing else can explain: c = 0)
    etas = np.empty((rounds, c.size))
    mu = np.ones_like(psi)
    for k in range(rounds):
        nu = track_messages(psi, mu)
        etas[k] = c + nu.sum(axis=0)
        mu = measurement_messages(etas[k], nu)
    return etas


def replayed_marginals(psi: np.ndarray, etas: np.ndarray) -> np.ndarray:
    """The marginals ``p`` (n, M + 1) of the tracks whose rows are ``psi`` (n, M), from the team's ``eta`` of
    each round (:func:`round_normalisers`): the rounds replayed row by row, then :func:`marginals`."""
    mu = np.ones_like(psi)
    for eta in np.asarray(etas, float):
        mu = measurement_messages(eta, track_messages(psi, mu))
    return marginals(psi, mu)


def update_tracks(tracks: Tracks, pd: np.ndarray, Z: np.ndarray, p: np.ndarray, K: np.ndarray,
                  noise_var_m2: float) -> Tracks:
    """Each track after the scan: the mixture of its miss and its detections, moment-matched (Williams 2015).

    The miss keeps the prediction with existence ``r (1 - p_d) / (1 - r
    p_d)``; a detection ``z_j`` (existence 1) is the Kalman update
    ``m + K (z_j - H m)``, ``(I - K H) P (I - K H)^T + K R K^T`` (Joseph
    form). The track's existence is ``p_0 r_miss + sum_j p_j`` and its state
    the moments of the mixture with those weights.
    """
    n, M = len(tracks), len(Z)
    if n == 0:
        return tracks
    r = tracks.r
    denom = 1.0 - r * pd
    r_miss = np.divide(r * (1.0 - pd), denom, out=np.zeros(n), where=denom > 0)
    w0 = p[:, 0] * r_miss
    wj = p[:, 1:]
    r_new = w0 + wj.sum(axis=1)
    H = np.eye(2, 4)
    R = noise_var_m2 * np.eye(2)
    I_KH = np.eye(4)[None] - K @ H  # (n, 4, 4)
    P_upd = I_KH @ tracks.P @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
    if M:
        innov = Z[None, :, :] - tracks.m[:, None, :2]  # (n, M, 2)
        m_upd = tracks.m[:, None, :] + np.einsum("nij,nmj->nmi", K, innov)  # (n, M, 4)
    else:
        m_upd = np.zeros((n, 0, 4))
    a0 = np.divide(w0, r_new, out=np.zeros(n), where=r_new > 0)
    aj = np.divide(wj, r_new[:, None], out=np.zeros((n, M)), where=r_new[:, None] > 0)
    m = a0[:, None] * tracks.m + np.einsum("nm,nmi->ni", aj, m_upd)
    d0 = tracks.m - m
    dj = m_upd - m[:, None, :]
    P = (a0[:, None, None] * (tracks.P + np.einsum("ni,nj->nij", d0, d0))
         + aj.sum(axis=1)[:, None, None] * P_upd + np.einsum("nm,nmi,nmj->nij", aj, dj, dj))
    return Tracks(np.minimum(r_new, 1.0), m, 0.5 * (P + np.swapaxes(P, 1, 2)), tracks.label)


#: The columns of :func:`undetected_moments`: ``lambda_u(z)`` and the first and second moments of its cells
#: about ``z`` [m, m^2].
MOMENTS = ("lambda", "dx", "dy", "dxx", "dxy", "dyy")


def undetected_moments(model: phdlib.PhdModel, cells: np.ndarray, undetected: np.ndarray, Z: np.ndarray,
                       psi: np.ndarray | None = None, about: np.ndarray | None = None) -> np.ndarray:
    """For each measurement (M, 6): ``lambda_u(z_j) = sum_c w_jc`` with ``w_jc = D_u(c) p_d g(z_j | c)``, and
    ``sum_c w_jc d``, ``sum_c w_jc d d^T`` (xx, xy, yy) of the offsets ``d = centre(c) - a_j`` from ``about``
    (M, 2), ``Z`` itself by default (:data:`MOMENTS`).

    Sums over cells: the parts of robots that hold different cells add up
    to those of the whole. About ``Z - gate_radius_m`` every term is ``>= 0``
    (``g`` is 0 beyond the gate), as the normalisers on the wire must be.
    ``psi`` (M, F): ``p_d g(z_j | c)`` if the caller has it.
    """
    M = len(Z)
    out = np.zeros((M, 6))
    if M == 0 or cells.size == 0:
        return out
    if psi is None:
        psi = phdlib._psi(model, cells, Z)
    w = psi * undetected[None, :]
    origin = Z if about is None else about
    d = model.geometry.cell_to_world(model.geometry.unflat(cells))[None, :, :] - origin[:, None, :]  # (M, F, 2)
    out[:, 0] = w.sum(axis=1)
    out[:, 1:3] = np.einsum("mc,mci->mi", w, d)
    out[:, 3] = np.einsum("mc,mc->m", w, d[..., 0] ** 2)
    out[:, 4] = np.einsum("mc,mc->m", w, d[..., 0] * d[..., 1])
    out[:, 5] = np.einsum("mc,mc->m", w, d[..., 1] ** 2)
    return out


def new_tracks(model: phdlib.PhdModel, tomb: TombModel, Z: np.ndarray, moments: np.ndarray, eta: np.ndarray,
               step: int, sensor: int = 0, about: np.ndarray | None = None) -> Tracks:
    """The tracks a scan opens: one per measurement, existing with its probability of being a first detection
    (Williams 2015, Sec. V).

    ``moments`` (M, 6): :func:`undetected_moments` over all the undetected
    intensity in view, about ``about`` (``Z`` by default); ``eta`` (M,): the last round's ``kappa + lambda_u +
    sum_i nu_ij``. The track from ``z_j`` exists with ``lambda_u(z_j) /
    eta_j`` (its probability of being no track's, ``c_j / eta_j``, times that
    of a first detection rather than clutter, ``lambda_u / c_j``); its position
    is the mean and covariance of ``D_u(c) g(z_j | c)`` over the cells'
    centres (plus a cell's own ``res^2 / 12`` per axis), its velocity 0 with
    ``new_speed_var_m2_s2`` per axis. Labels ``(step, sensor, j)``.
    """
    M = len(Z)
    lam = moments[:, 0] if M else np.zeros(0)
    r = np.divide(lam, eta, out=np.zeros(M), where=eta > 0)
    keep = np.flatnonzero((r >= tomb.prune_below) & (lam > 0))
    if keep.size == 0:
        return Tracks.empty()
    mo = moments[keep] / lam[keep, None]
    mean_d = mo[:, 1:3]
    cov = np.empty((keep.size, 2, 2))
    cov[:, 0, 0] = mo[:, 3] - mean_d[:, 0] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = mo[:, 4] - mean_d[:, 0] * mean_d[:, 1]
    cov[:, 1, 1] = mo[:, 5] - mean_d[:, 1] ** 2
    cov += (model.geometry.resolution_m**2 / 12.0) * np.eye(2)
    m = np.zeros((keep.size, 4))
    m[:, :2] = (Z if about is None else about)[keep] + mean_d
    P = np.zeros((keep.size, 4, 4))
    P[:, :2, :2] = cov
    P[:, 2, 2] = P[:, 3, 3] = tomb.new_speed_var_m2_s2
    label = np.stack([np.full(keep.size, step, np.int64), np.full(keep.size, sensor, np.int64),
                      keep.astype(np.int64)], axis=1)
    return Tracks(r[keep], m, P, label)


def predict(model: phdlib.PhdModel, tomb: TombModel, tracks: Tracks, undetected_flat: np.ndarray,
            free_mask: np.ndarray, kernel, F: np.ndarray, Q: np.ndarray) -> tuple[Tracks, np.ndarray]:
    """One step's prediction, centralised: ``D_u`` by Eq. (1) (:func:`agents.phd.predict_grid`, with birth),
    the tracks by the constant-velocity model, and the tracks too spread back into ``D_u`` (:func:`recycle`)."""
    g = model.geometry
    undetected = phdlib.predict_grid(model, free_mask, undetected_flat.reshape(g.shape), kernel=kernel).ravel()
    tracks, add = recycle(predict_tracks(tracks, F, Q, tomb.track_survival), tomb, g, free_mask.ravel())
    return tracks, undetected + add


def scan_update(model: phdlib.PhdModel, tomb: TombModel, tracks: Tracks, undetected_flat: np.ndarray,
                free_flat_mask: np.ndarray, fov_cells: np.ndarray, Z: np.ndarray,
                step: int, sensor: int = 0) -> tuple[Tracks, np.ndarray]:
    """One sensor's scan, centralised: the tracks and the undetected intensity after it.

    ``undetected_flat`` is ``D_u`` on the whole grid (flat); ``fov_cells``
    the scan's field of view (flat indices, any state: only the free ones
    count); ``sensor`` names the scan in the labels of the tracks it opens. The undetected intensity keeps ``1 - p_d`` inside the field of
    view; the tracks it opens are appended (sorted by label), and tracks
    less likely than ``prune_below`` are dropped.
    """
    g = model.geometry
    Z = np.asarray(Z, float).reshape(-1, 2)
    fov = np.asarray(fov_cells, np.int64)
    fov = np.unique(fov[free_flat_mask[fov]])
    fov_mask = np.zeros(free_flat_mask.size, bool)
    fov_mask[fov] = True
    area = fov.size * model.cell_area_m2
    kappa = model.clutter_rate / area if area > 0 else 0.0
    pd = detection_probabilities(tracks, model.p_d, g, free_flat_mask, fov_mask)
    lik, _, K = track_likelihoods(tracks, Z, model.noise_var_m2, tomb.gate_sigmas)
    psi = association_weights(tracks, pd, lik)
    D = undetected_flat[fov]
    moments = undetected_moments(model, fov, D, Z)
    etas = round_normalisers(psi, moments[:, 0] + kappa, tomb.lbp_rounds)
    updated = update_tracks(tracks, pd, Z, replayed_marginals(psi, etas), K, model.noise_var_m2)
    born = new_tracks(model, tomb, Z, moments, etas[-1], step, sensor)
    out = Tracks.concat([updated, born])
    out = out.select(out.r >= tomb.prune_below)
    undetected = undetected_flat.copy()
    undetected[fov] = D * (1.0 - model.p_d)
    return out, undetected


def estimates(tracks: Tracks, tomb: TombModel) -> np.ndarray:
    """The targets the filter reports (K, 2) [m]: the positions of the tracks with ``r >= report_above``."""
    return tracks.m[tracks.r >= tomb.report_above, :2].copy()
