"""Grid PHD filter, centralised or distributed (Dames 2020; paper Eqs. 1-2, 5-7).

The PHD ``nu`` is a weight per map cell: the expected number of targets in
that cell (an SMC-PHD filter with one fixed particle at every cell centre,
as in Chen & Dames, IROS 2020). It lives only on the *known free* cells;
unknown and occupied cells carry nothing. A PHD held by one robot is a pair
``(cells, weights)``: ``cells`` are sorted, unique int64 flat indices
``iy * nx + ix`` (see :mod:`protocol.grid`), ``weights`` are float64 of the
same length. The centralised reference holds one ``(ny, nx)`` array instead
(zero outside the free cells).

Everything here is a pure function (or a small frozen value) over numpy
arrays: no I/O, no clock, no global state. The memos are
:class:`KernelCache`, which the caller owns, and a small table of the
motion kernel's offset weights (a pure function of the weighting, the
radius and the resolution, about 10 ms to compute; kept so that a robot
whose map changes every step does not recompute them).

Model (:class:`PhdModel`)
-------------------------
Prediction, Eq. (1): ``nu_bar(x) = b(x) + sum_xi K(x | xi) p_s nu(xi)``.

- Survival ``p_s`` (``survival_prob``, default 1: targets never vanish).
- Motion kernel ``K`` (random walk bounded by the target speed): the mass of
  source cell ``xi`` spreads over ``R(xi)``, the known free cells
  whose centres lie within ``r = max_speed_mps * dt_s`` of the centre of
  ``xi`` (1.5 m by default) *and* that are reachable from ``xi`` by a chain
  of 8-neighbour steps through known free cells of that same disc. A
  diagonal step is allowed when at least one of the two cells it cuts past
  is free (no squeezing between two blocked corners). So mass never jumps a
  wall (at 0.5 m cells the built-in 1 m walls are thinner than the 1.5 m
  disc), never enters unknown space, and is conserved:
  ``sum_x K(x | xi) = 1`` (``xi`` itself is always in ``R(xi)``).
  ``K(x | xi) = a(x - xi) / sum_{R(xi)} a`` with offset weights ``a``
  (``kernel_weighting``):

  * ``"speed"`` (default): ``a(o)`` is the probability that a target at a
    uniformly random point of a cell, moving for ``dt_s`` in a uniformly
    random direction at a speed uniform in ``[0, max_speed_mps)`` (the
    paper's "random velocities below 1.5 m/s in random directions"), ends in
    the cell at offset ``o`` (:func:`displacement_weights`). Such a
    displacement is concentrated near 0 (its density falls as
    ``1 / |d|``): at 1 m cells and 1.5 m/s the source cell keeps 0.32 of
    the mass, each edge neighbour 0.11, each diagonal one 0.05, and the 5 %
    that would land beyond the disc is spread over ``R(xi)`` by the
    normalisation (so are the shares of blocked cells: a blocked target
    picks another velocity);
  * ``"uniform"``: ``a = 1`` on the disc, i.e. ``K = 1 / |R(xi)|`` (the
    flattest kernel with this support). At 1 m cells and 1.5 m/s its mean
    squared step is 1.33 m^2 against 0.88 m^2 for ``"speed"`` (the motion
    itself: ``r^2 / 3 = 0.75`` m^2, plus the cells' quantisation), and it
    leaves the source cell 1/9 of the mass instead of 0.33.
- Birth ``b(x) = birth_per_step`` on every known free cell (uniform).
  Default ``1e-5`` per m^2 per step times the cell area, a tenth of
  TempleRAIL's ``1e-4`` per step per 1 m grid point (see
  ``DEFAULT_BIRTH_DENSITY_M2``).
- A cell that becomes known free gets ``prior_per_cell`` (the initial,
  uniform PHD). Default ``0.002`` per m^2 times the cell area: the paper's
  20 targets over its 100 m x 100 m map. A known free cell that turns out to
  be occupied loses its mass (it cannot hold a target).

Update, Eq. (2), for sensor ``i`` with field of view ``F_i`` (flat indices;
non-free cells in it are ignored) and measurements ``Z`` (positions [m])::

    nu(x) = (1 - p_d(x)) nu_bar(x) + sum_z p_d(x) g(z | x) nu_bar(x) / eta_z
    eta_z = kappa + sum_x p_d(x) g(z | x) nu_bar(x)

- ``p_d(x) = p_d`` (0.8) on the free cells of ``F_i``, 0 elsewhere.
- ``g(z | x) = N(z; c(x), sigma^2 I)`` [1/m^2] at the cell centre ``c(x)``,
  ``sigma^2 = noise_var_m2`` (0.25 m^2), truncated to 0 beyond
  ``gate_sigmas * sigma`` (4 sigma = 2 m; the 2-D Gaussian mass beyond it is
  ``exp(-8) = 3.4e-4``), so a measurement's *support* is a small set of cells.
- ``kappa = clutter_rate / area(free F_i)`` [1/m^2]: ``clutter_rate``
  (0.1) false alarms per scan, uniform over the free part of the FOV.
- Several sensors in one step: iterated corrector, sensors applied one after
  another in increasing robot id.

Distributed decomposition (Dames 2020; the robot is ``agents.core``)
-------------------------------------------------------------------
Each robot holds the mass of a set of cells (its power cell, and the
unknown cells it was given at the start).

Prediction, in push form: each robot applies ``K`` (:class:`MotionKernel`
of its known map, from its :class:`KernelCache`) to the mass it holds and
sends the mass that lands in another robot's cell to that robot (the
hand-off of ``LinkUpdate``). ``K`` is linear, so the sum over robots of what
lands in a cell equals :func:`predict_grid` there: no halo of neighbours'
weights is needed, and mass is never duplicated (``sum_x K(x | xi) = 1``).

Update of sensor ``i``:

1. every robot linked to the sensing robot knows ``(F_i, Z)`` from its
   ``RobotState``;
2. each returns ``eta_z^j`` (:func:`partial_normalisers`) over the cells it
   holds (zeros when it holds none of the measurements' support: the cells
   within ``gate_radius_m`` of a measurement);
3. the sensing robot sums them and adds the clutter term
   (:func:`total_normalisers`) and sends ``eta`` to every robot whose cells
   meet ``F_i`` (they need it even without support cells: their
   ``(1 - p_d)`` factor still applies);
4. each applies :func:`apply_update` to the cells it holds.

Sensors are processed in increasing robot id; sensor ``k``'s partial
normalisers are computed on the weights after sensors ``< k``.
:func:`centralised_step` is the reference the distributed filter is tested
against (``tests/test_distributed_phd.py``).

Estimates (:func:`extract_estimates`) are described in its docstring; NUSC
(Eqs. 5-7) is ``agents.planner.nusc``.
"""

from __future__ import annotations

import hashlib
import math
import numbers
from collections import OrderedDict
from dataclasses import dataclass
from typing import Iterable

import numpy as np
from scipy import sparse

from protocol import paper
from protocol.errors import ConfigError
from protocol.grid import GridGeometry

__all__ = [
    "DEFAULT_BIRTH_DENSITY_M2",
    "DEFAULT_PRIOR_DENSITY_M2",
    "KERNEL_WEIGHTINGS",
    "KernelCache",
    "MotionKernel",
    "PhdModel",
    "apply_update",
    "centralised_step",
    "displacement_weights",
    "extract_estimates",
    "motion_kernel",
    "partial_normalisers",
    "predict_grid",
    "prior_grid",
    "total_normalisers",
    "update_grid",
]

#: Default initial PHD density [targets / m^2]: 0.2 targets per 100 m^2 of the map, a team's guess
#: before it enters (the paper's 20 targets in 100 m x 100 m), never the true count of a run.
DEFAULT_PRIOR_DENSITY_M2 = 0.002
#: Default birth density [targets / m^2 / step]. Lower than TempleRAIL's 1e-4 per 1 m cell: in
#: Strategy 3 a robot heads for the PHD-weighted centroid of its cell, and too much birth mass in its
#: unobserved part pulls trackers off their targets. Tuned on the tuning seeds 100-104 (the
#: figures are in docs/benchmarks.md). At 1e-5 a cell left unobserved reaches the estimator's peak density 0.02 per
#: m^2 after about 1800 steps, if the motion model did not spread its mass to observed cells.
DEFAULT_BIRTH_DENSITY_M2 = 1e-5
#: Weightings of the motion kernel over R(xi) (see the module docstring).
KERNEL_WEIGHTINGS = ("speed", "uniform")

# 8-neighbour moves (dx, dy).
_MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


# -- model ------------------------------------------------------------------------


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


@dataclass(frozen=True)
class PhdModel:
    """Every setting of the grid PHD filter (units in the names).

    ``birth_per_step`` and ``prior_per_cell`` are per *cell*; left at
    ``None`` they are derived from :data:`DEFAULT_BIRTH_DENSITY_M2` and
    :data:`DEFAULT_PRIOR_DENSITY_M2` times the cell area, so the defaults do
    not depend on the resolution.
    """

    geometry: GridGeometry
    survival_prob: float = 1.0  # p_s per step
    max_speed_mps: float = paper.TARGET_MAX_SPEED_MPS  # target speed bound [m/s]; kernel radius = max_speed_mps * dt_s
    dt_s: float = paper.DT_S  # prediction step [s]
    birth_per_step: float | None = None  # b(x): expected new targets per known free cell per step
    prior_per_cell: float | None = None  # PHD given to a cell when it becomes known free
    p_d: float = paper.P_D  # detection probability inside the field of view
    noise_var_m2: float = paper.NOISE_VAR_M2  # sigma^2 of g(z|x) per axis [m^2]
    clutter_rate: float = paper.CLUTTER_RATE  # expected false alarms per scan
    gate_sigmas: float = 4.0  # g(z|x) is 0 beyond gate_sigmas * sigma
    kernel_weighting: str = "speed"  # motion kernel weights on R(xi): "speed" or "uniform" (module docstring)

    def __post_init__(self) -> None:
        if not isinstance(self.geometry, GridGeometry):
            raise ConfigError(f"must be a GridGeometry, got {type(self.geometry).__name__}", "phd.geometry")
        area = self.geometry.resolution_m**2
        if self.birth_per_step is None:
            object.__setattr__(self, "birth_per_step", DEFAULT_BIRTH_DENSITY_M2 * area)
        if self.prior_per_cell is None:
            object.__setattr__(self, "prior_per_cell", DEFAULT_PRIOR_DENSITY_M2 * area)
        for name in ("survival_prob", "p_d"):
            v = getattr(self, name)
            if not (_is_real(v) and 0.0 <= v <= 1.0):
                raise ConfigError(f"must be in [0, 1], got {v!r}", f"phd.{name}")
        for name in ("max_speed_mps", "dt_s", "birth_per_step", "prior_per_cell", "clutter_rate"):
            v = getattr(self, name)
            if not (_is_real(v) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"must be a finite number >= 0, got {v!r}", f"phd.{name}")
        for name in ("noise_var_m2", "gate_sigmas"):
            v = getattr(self, name)
            if not (_is_real(v) and math.isfinite(v) and v > 0):
                raise ConfigError(f"must be a finite number > 0, got {v!r}", f"phd.{name}")
        if self.kernel_weighting not in KERNEL_WEIGHTINGS:
            raise ConfigError(f"must be one of {KERNEL_WEIGHTINGS}, got {self.kernel_weighting!r}",
                              "phd.kernel_weighting")
        for name in ("survival_prob", "max_speed_mps", "dt_s", "birth_per_step", "prior_per_cell",
                     "p_d", "noise_var_m2", "clutter_rate", "gate_sigmas"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def cell_area_m2(self) -> float:
        return self.geometry.resolution_m**2

    @property
    def motion_radius_m(self) -> float:
        """Farthest a target moves in one step [m]: ``max_speed_mps * dt_s``."""
        return self.max_speed_mps * self.dt_s

    @property
    def motion_radius_cells(self) -> int:
        """The kernel's half-width in whole cells."""
        return int(math.floor(self.motion_radius_m / self.geometry.resolution_m + 1e-9))

    @property
    def gate_radius_m(self) -> float:
        """Radius [m] beyond which g(z|x) is truncated to 0."""
        return self.gate_sigmas * math.sqrt(self.noise_var_m2)


# -- input checks -----------------------------------------------------------------


def _free_mask(model: PhdModel, free_mask) -> np.ndarray:
    m = np.asarray(free_mask)
    if m.shape != model.geometry.shape:
        raise ConfigError(f"has shape {m.shape}, the grid is {model.geometry.shape}", "free_mask")
    return m.astype(bool, copy=False)


def _cells(cells, name: str) -> np.ndarray:
    c = np.asarray(cells, dtype=np.int64).reshape(-1)
    if c.size > 1 and not np.all(c[1:] > c[:-1]):
        raise ConfigError("must be sorted, unique flat cell indices", name)
    return c


def _fov(fov) -> np.ndarray:
    """The FOV as sorted unique int64 flat indices (sorted input is kept as is)."""
    f = np.asarray(fov, dtype=np.int64).reshape(-1)
    if f.size > 1 and not np.all(f[1:] > f[:-1]):
        f = np.unique(f)
    return f


def _weights(weights, n: int, name: str) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != n:
        raise ConfigError(f"has {w.shape[0]} entries for {n} cells", name)
    return w


def _measurements(Z) -> np.ndarray:
    z = np.asarray(Z, dtype=np.float64)
    if z.size == 0:
        return np.zeros((0, 2))
    z = z.reshape(-1, 2)
    if not np.all(np.isfinite(z)):
        raise ConfigError("measurements must be finite", "Z")
    return z


def _grid_weights(model: PhdModel, weights_grid) -> np.ndarray:
    w = np.asarray(weights_grid, dtype=np.float64)
    if w.shape != model.geometry.shape:
        raise ConfigError(f"has shape {w.shape}, the grid is {model.geometry.shape}", "weights_grid")
    return w


def _in_sorted(sorted_cells: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions in ``sorted_cells``, mask) of the entries of ``query`` present there."""
    if sorted_cells.size == 0:
        return np.zeros(query.shape, np.int64), np.zeros(query.shape, bool)
    pos = np.searchsorted(sorted_cells, query)
    pos = np.minimum(pos, sorted_cells.size - 1)
    return pos, sorted_cells[pos] == query


# -- motion kernel ----------------------------------------------------------------


def _disc(model: PhdModel) -> tuple[int, np.ndarray]:
    """(r, disc) with disc a (2r+3, 2r+3) bool window: offsets within the motion radius.

    The window has a one-cell margin (always False) so that shifted views
    stay inside it.
    """
    r = model.motion_radius_cells
    off = np.arange(-r - 1, r + 2)
    d2 = (off[None, :] ** 2 + off[:, None] ** 2) * model.geometry.resolution_m**2
    disc = d2 <= model.motion_radius_m**2 + 1e-9
    disc[0, :] = disc[-1, :] = disc[:, 0] = disc[:, -1] = False
    return r, disc


def _reach_blocked(wf: np.ndarray, allowed: np.ndarray, pad: int) -> np.ndarray:
    """Flood fill of R(xi) inside each window (see :func:`_kernel_entries`).

    ``wf[s]``: free cells of the window around source ``s`` (centre ``(pad,
    pad)``); ``allowed[s]``: those inside the disc. Returns the reachable set.
    """
    w = 2 * pad + 1
    inner = slice(1, w - 1)
    cur = np.zeros_like(allowed)
    cur[:, pad, pad] = True
    corner_ok = {}
    for sx, sy in _MOVES:
        if sx and sy:  # step onto (y, x) cuts past (y - sy, x) and (y, x - sx)
            corner_ok[(sx, sy)] = wf[:, 1 - sy : w - 1 - sy, inner] | wf[:, inner, 1 - sx : w - 1 - sx]
    for _ in range(w * w):
        nxt = cur.copy()
        view = nxt[:, inner, inner]
        for sx, sy in _MOVES:
            step = cur[:, 1 - sy : w - 1 - sy, 1 - sx : w - 1 - sx]
            if sx and sy:
                step = step & corner_ok[(sx, sy)]
            view |= step
        nxt &= allowed
        if np.array_equal(nxt, cur):
            break
        cur = nxt
    return cur


_QUAD_SPEEDS = 256  # midpoint nodes over the speed in displacement_weights
_QUAD_HEADINGS = 1024  # midpoint nodes over the heading


def _displacement_weights(radius_cells: float, half_width: int) -> np.ndarray:
    """``a[dy + h, dx + h]`` for |dx|, |dy| <= h = ``half_width`` (see :func:`displacement_weights`).

    A start point uniform in the unit cell moved by ``d`` lands in the cell at
    offset ``o`` with probability ``tri(d_x - o_x) tri(d_y - o_y)``, ``tri(t) =
    max(0, 1 - |t|)`` (the overlap of the moved cell with the target cell);
    ``a(o)`` is its mean over ``d = s (cos t, sin t)``, ``s`` uniform in
    ``[0, radius_cells)``, ``t`` uniform in ``[0, 2 pi)`` (midpoint rule).
    """
    s = (np.arange(_QUAD_SPEEDS) + 0.5) / _QUAD_SPEEDS * radius_cells
    t = (np.arange(_QUAD_HEADINGS) + 0.5) / _QUAD_HEADINGS * (2.0 * math.pi)
    dx = (s[:, None] * np.cos(t)[None, :]).reshape(-1)
    dy = (s[:, None] * np.sin(t)[None, :]).reshape(-1)
    off = np.arange(-half_width, half_width + 1, dtype=np.float64)
    tx = np.maximum(0.0, 1.0 - np.abs(dx[None, :] - off[:, None]))  # (2h+1, n)
    ty = np.maximum(0.0, 1.0 - np.abs(dy[None, :] - off[:, None]))
    return (ty @ tx.T) / dx.size


_WEIGHTS_MEMO: OrderedDict = OrderedDict()


def displacement_weights(model: PhdModel) -> np.ndarray:
    """The offset weights ``a`` of the motion kernel over the disc window of :func:`_disc`.

    Shape ``(2r+3, 2r+3)`` (``r = motion_radius_cells``, centre ``(r+1,
    r+1)``), 0 outside the disc. ``"uniform"``: 1 on the disc. ``"speed"``:
    the probability that a target at a uniformly random point of a cell ends
    in the cell at that offset after moving for ``dt_s`` in a uniformly random
    direction at a speed uniform in ``[0, max_speed_mps)``; over *all*
    offsets these sum to 1, over the disc to a little less (the rest is
    redistributed by the kernel's normalisation). Memoised; the array is read-only.
    """
    r, disc = _disc(model)
    key = (model.kernel_weighting, model.motion_radius_m, model.geometry.resolution_m, r)
    hit = _WEIGHTS_MEMO.get(key)
    if hit is not None:
        return hit
    if model.kernel_weighting == "uniform":
        a = disc.astype(np.float64)
    else:
        a = np.zeros(disc.shape)
        a[1:-1, 1:-1] = _displacement_weights(model.motion_radius_m / model.geometry.resolution_m, r)
        a[~disc] = 0.0
    a.setflags(write=False)
    _WEIGHTS_MEMO[key] = a
    if len(_WEIGHTS_MEMO) > 16:
        _WEIGHTS_MEMO.popitem(last=False)
    return a


def _kernel_entries(model: PhdModel, free: np.ndarray, src: np.ndarray):
    """(source position, target flat index, K value) of every nonzero of K(. | src).

    R(xi): the free cells of the disc around xi reachable from xi by
    8-neighbour steps through free cells of that disc (a diagonal step needs
    at least one of the two cells it cuts past free); K(x | xi) = a(x - xi) /
    sum_{R(xi)} a on R(xi) (:func:`displacement_weights`). ``src`` must be
    free cells.
    """
    r, disc = _disc(model)
    a_flat = displacement_weights(model).reshape(-1)
    pad = r + 1
    nx = model.geometry.nx
    pw = nx + 2 * pad
    fp = np.pad(free, pad, constant_values=False).reshape(-1)
    iy, ix = np.divmod(src, nx)
    base = (iy + pad) * pw + (ix + pad)
    dy, dx = np.divmod(np.arange((2 * pad + 1) ** 2), 2 * pad + 1)
    win_off = (dy - pad) * pw + (dx - pad)  # window offsets in the padded grid
    flat_off = (dy - pad) * nx + (dx - pad)  # the same offsets on the grid
    disc_flat = disc.reshape(-1)
    n_disc = int(disc_flat.sum())
    win = fp[base[:, None] + win_off[None, :]]  # (N, W*W) free cells of each window
    allowed = win & disc_flat
    full = allowed.sum(axis=1) == n_disc  # an obstacle-free lattice disc is connected
    fi = np.flatnonzero(full)
    s_full = np.repeat(fi, n_disc)
    t_full = (src[fi][:, None] + flat_off[disc_flat][None, :]).reshape(-1)
    a_disc = a_flat[disc_flat]
    v_full = np.tile(a_disc / a_disc.sum(), fi.size)
    rest = np.flatnonzero(~full)
    if rest.size == 0:
        return s_full, t_full, v_full
    w = 2 * pad + 1
    reach = _reach_blocked(win[rest].reshape(-1, w, w), allowed[rest].reshape(-1, w, w), pad)
    reach = reach.reshape(rest.size, -1)
    # sum_{R(xi)} a, in a fixed order of offsets: a BLAS product here rounds by how the library splits the
    # rows (their count, the machine's kernel), so a source's kernel would depend on the other sources.
    totals = np.zeros(rest.size)
    for o in np.flatnonzero(a_flat).tolist():
        totals += np.where(reach[:, o], a_flat[o], 0.0)  # > 0: the source itself is always reached
    k, o = np.nonzero(reach)
    s = np.concatenate([s_full, rest[k]])
    t = np.concatenate([t_full, src[rest[k]] + flat_off[o]])
    v = np.concatenate([v_full, a_flat[o] / totals[k]])
    return s, t, v


@dataclass(frozen=True, eq=False)
class MotionKernel:
    """The motion kernel over all known free cells (centralised).

    ``matrix[a, b] = K(free_cells[a] | free_cells[b])`` (CSR, columns sum to 1).
    """

    free_cells: np.ndarray  # sorted flat indices of the known free cells
    matrix: sparse.csr_matrix


def push_from(model: PhdModel, free_mask, weights: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """``K @ w`` (flat, over the grid) for the mass ``weights`` (flat) on the free cells ``sources`` only.

    The kernel's entries of those sources alone, each target's terms added
    in increasing source order from 0, as the full kernel's CSR product adds
    them (see :meth:`KernelCache.push`).
    """
    free = _free_mask(model, free_mask)
    src = np.asarray(sources, dtype=np.int64)
    if src.size == 0:
        return np.zeros(model.geometry.size)
    s, t, v = _kernel_entries(model, free, src)
    order = np.lexsort((s, t))  # by target, then source
    s, t = s[order], t[order]
    return np.bincount(t, weights=v[order] * weights[src[s]], minlength=model.geometry.size)


def motion_kernel(model: PhdModel, free_mask) -> MotionKernel:
    """Build :class:`MotionKernel` for a known free mask (Eq. 1's f(x | xi))."""
    free = _free_mask(model, free_mask)
    cells = np.flatnonzero(free).astype(np.int64)
    n = cells.size
    if n == 0:
        return MotionKernel(cells, sparse.csr_matrix((0, 0)))
    s, tgt, vals = _kernel_entries(model, free, cells)
    row_of = np.full(model.geometry.size, -1, np.int64)
    row_of[cells] = np.arange(n)
    pos = row_of[tgt]
    mat = sparse.csr_matrix((vals, (pos, s)), shape=(n, n))
    return MotionKernel(cells, mat)


def _mask_key(free: np.ndarray) -> bytes:
    return hashlib.blake2b(np.packbits(free).tobytes() + repr(free.shape).encode(), digest_size=16).digest()


class KernelCache:
    """A small LRU of motion kernels keyed by (model, known free mask); the caller owns it."""

    def __init__(self, max_entries: int = 8) -> None:
        self._max = int(max_entries)
        self._store: OrderedDict = OrderedDict()
        self._last_key = None  # the mask of the last push (see push)

    def _get(self, key, build):
        hit = self._store.get(key)
        if hit is not None:
            self._store.move_to_end(key)
            return hit
        value = build()
        self._store[key] = value
        if len(self._store) > self._max:
            self._store.popitem(last=False)
        return value

    def full(self, model: PhdModel, free_mask) -> MotionKernel:
        free = _free_mask(model, free_mask)
        return self._get(("full", model, _mask_key(free)), lambda: motion_kernel(model, free))

    def push(self, model: PhdModel, free_mask, weights: np.ndarray, sources: np.ndarray) -> np.ndarray:
        """Eq. (1)'s ``sum_xi K(x | xi) p_s nu(xi)`` (flat, over the grid) of the mass ``weights`` (flat)
        on the free cells ``sources`` (sorted flat indices; the mass elsewhere is zero).

        Bit-identical to ``p_s * (K @ w)`` with the full kernel of this mask
        (:meth:`full`), whichever way it is computed: the kernel's sparse
        product adds each target's terms in increasing source order from 0,
        and so does :func:`push_from`; the zero terms of other sources change
        no sum. The kernel is that of the free cells in the sources' box
        (snapped out to a lattice): a box whose free cells and their
        surroundings are the same in two calls in a row (a neighbourhood
        that stopped changing, whatever the rest of the map does) gets its
        kernel built and kept; one that changes every call (a robot
        exploring) is pushed from its sources only. So the cost follows the
        robot's holdings, not the building.
        """
        free = _free_mask(model, free_mask)
        src = np.asarray(sources, dtype=np.int64)
        if src.size == 0:
            return np.zeros(model.geometry.size)
        box = _source_box(model, src)
        key = ("box", model, box, _mask_key(_box_window(model, free, box)))
        stable, self._last_key = key in self._store or key == self._last_key, key
        if not stable:
            return model.survival_prob * push_from(model, free, weights, src)
        kernel = self._get(key, lambda: _box_kernel(model, free, box))
        out = np.zeros(model.geometry.size)
        if kernel.free_cells.size:
            out[kernel.targets] = model.survival_prob * (kernel.matrix @ weights[kernel.free_cells])
        return out


#: The side [cells] of the lattice a push's box of sources is snapped out to, so that a robot's
#: holdings, which move a little every step, keep their box (and its kernel) for many steps.
_BOX_CELLS = 16


def _source_box(model: PhdModel, src: np.ndarray) -> tuple[int, int, int, int]:
    """``(y0, y1, x0, x1)``: the sources' bounding box, snapped out to the ``_BOX_CELLS`` lattice."""
    ny, nx = model.geometry.shape
    iy, ix = np.divmod(src, nx)
    b = _BOX_CELLS
    return (int(iy.min()) // b * b, min(ny, -(-(int(iy.max()) + 1) // b) * b),
            int(ix.min()) // b * b, min(nx, -(-(int(ix.max()) + 1) // b) * b))


def _box_window(model: PhdModel, free: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The free cells that decide the kernel of every cell of ``box``: the box grown by the motion reach."""
    pad = model.motion_radius_cells + 1
    y0, y1, x0, x1 = box
    return free[max(0, y0 - pad) : y1 + pad, max(0, x0 - pad) : x1 + pad]


@dataclass(frozen=True, eq=False)
class BoxKernel:
    """The motion kernel of the free cells of a box: ``matrix[a, b] = K(targets[a] | free_cells[b])``."""

    free_cells: np.ndarray  # sorted flat indices of the known free cells in the box (the columns)
    targets: np.ndarray  # sorted flat indices of every cell they reach (the rows)
    matrix: sparse.csr_matrix


def _box_kernel(model: PhdModel, free: np.ndarray, box: tuple[int, int, int, int]) -> BoxKernel:
    """The kernel's columns of the box's free cells. Each entry depends only on the free cells around
    its source, and each row's terms are added in increasing source order as in the whole map's
    kernel (:func:`motion_kernel`), whose other columns carry no mass here: the product is the same."""
    y0, y1, x0, x1 = box
    iy, ix = np.nonzero(free[y0:y1, x0:x1])
    cells = (iy + y0) * model.geometry.nx + (ix + x0)  # row-major: sorted
    if cells.size == 0:
        return BoxKernel(cells, cells, sparse.csr_matrix((0, 0)))
    s, tgt, vals = _kernel_entries(model, free, cells)
    targets = np.unique(tgt)
    mat = sparse.csr_matrix((vals, (np.searchsorted(targets, tgt), s)), shape=(targets.size, cells.size))
    return BoxKernel(cells, targets, mat)

# -- prediction (Eq. 1) -----------------------------------------------------------


def predict_grid(model: PhdModel, free_mask, weights_grid, *, kernel: MotionKernel | None = None) -> np.ndarray:
    """Eq. (1) over the whole known space; ``weights_grid`` is ``(ny, nx)``, zero off the free cells."""
    free = _free_mask(model, free_mask)
    w = _grid_weights(model, weights_grid)
    if kernel is None:
        kernel = motion_kernel(model, free)
    cells = kernel.free_cells
    out = np.zeros(model.geometry.size)
    out[cells] = model.birth_per_step + model.survival_prob * (kernel.matrix @ w.reshape(-1)[cells])
    return out.reshape(model.geometry.shape)


def prior_grid(model: PhdModel, free_mask) -> np.ndarray:
    """The initial PHD: ``prior_per_cell`` on every known free cell."""
    return np.where(_free_mask(model, free_mask), model.prior_per_cell, 0.0)


# -- update (Eq. 2) ---------------------------------------------------------------


def _psi(model: PhdModel, cells: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """``psi[m, k] = p_d * g(Z[m] | cells[k])`` with the gate (cells are in the FOV)."""
    centres = model.geometry.cell_to_world(model.geometry.unflat(cells))
    d2 = np.sum((Z[:, None, :] - centres[None, :, :]) ** 2, axis=-1)
    var = model.noise_var_m2
    psi = (model.p_d / (2.0 * math.pi * var)) * np.exp(-0.5 * d2 / var)
    psi[d2 > model.gate_radius_m**2] = 0.0
    return psi


def partial_normalisers(model: PhdModel, own_cells, own_weights, sensor_fov, Z) -> np.ndarray:
    """``eta_z^j = sum_{x in own & F} p_d g(z|x) nu_bar(x)`` for every z: shape (M,)."""
    own = _cells(own_cells, "own_cells")
    w = _weights(own_weights, own.size, "own_weights")
    Z = _measurements(Z)
    pos, ok = _in_sorted(own, _fov(sensor_fov))
    idx = pos[ok]
    if Z.shape[0] == 0 or idx.size == 0:
        return np.zeros(Z.shape[0])
    return _psi(model, own[idx], Z) @ w[idx]


def total_normalisers(model: PhdModel, sensor_fov_free_area_m2: float, Z, partial_sum) -> np.ndarray:
    """``eta_z = kappa + sum_j eta_z^j`` with ``kappa = clutter_rate / area(free F)`` (0 if the area is 0)."""
    Z = _measurements(Z)
    part = _weights(partial_sum, Z.shape[0], "partial_sum")
    area = float(sensor_fov_free_area_m2)
    kappa = model.clutter_rate / area if area > 0 else 0.0
    return kappa + part


def apply_update(model: PhdModel, own_cells, own_weights, sensor_fov, Z, eta) -> np.ndarray:
    """Eq. (2) on a robot's own cells given the total normalisers ``eta`` (M,).

    Cells outside the FOV are unchanged. A term with ``eta_z = 0`` (no PHD
    and no clutter) is 0. Returns new weights (the input is not modified).
    """
    own = _cells(own_cells, "own_cells")
    w = _weights(own_weights, own.size, "own_weights").copy()
    Z = _measurements(Z)
    eta = _weights(eta, Z.shape[0], "eta")
    pos, ok = _in_sorted(own, _fov(sensor_fov))
    idx = pos[ok]
    if idx.size == 0:
        return w
    factor = np.full(idx.size, 1.0 - model.p_d)
    if Z.shape[0]:
        inv = np.divide(1.0, eta, out=np.zeros_like(eta), where=eta > 0)
        factor += inv @ _psi(model, own[idx], Z)
    w[idx] = w[idx] * factor
    return w


def update_grid(model: PhdModel, free_mask, weights_grid, sensor_fov, Z) -> np.ndarray:
    """Eq. (2) for one sensor over the whole known space (the centralised reference)."""
    free = _free_mask(model, free_mask).reshape(-1)
    w = _grid_weights(model, weights_grid).reshape(-1).copy()
    Z = _measurements(Z)
    fov = _fov(sensor_fov)
    fov = fov[free[fov]]
    if fov.size == 0:
        return w.reshape(model.geometry.shape)
    nu = w[fov]
    factor = np.full(fov.size, 1.0 - model.p_d)
    if Z.shape[0]:
        psi = _psi(model, fov, Z)
        area = fov.size * model.cell_area_m2
        eta = model.clutter_rate / area + psi @ nu
        inv = np.divide(1.0, eta, out=np.zeros_like(eta), where=eta > 0)
        factor += inv @ psi
    w[fov] = nu * factor
    return w.reshape(model.geometry.shape)


def centralised_step(
    model: PhdModel,
    free_mask,
    weights_grid,
    sensors: Iterable[tuple[int, np.ndarray, np.ndarray]],
    *,
    kernel: MotionKernel | None = None,
) -> np.ndarray:
    """The reference step: predict over the known space, then the iterated corrector.

    ``sensors`` is a list of ``(robot_id, fov_cells, Z)``; sensors are
    applied in increasing robot id.
    """
    w = predict_grid(model, free_mask, weights_grid, kernel=kernel)
    for _, fov, Z in sorted(sensors, key=lambda s: s[0]):
        w = update_grid(model, free_mask, w, fov, Z)
    return w


# -- estimates --------------------------------------------------------------------


def extract_estimates(
    geometry: GridGeometry,
    cells,
    weights,
    *,
    min_mass: float = 0.5,
    peak_density_m2: float = 0.02,
    merge_radius_m: float = 1.0,
    region_radius_m: float = 2.0,
    owned_cells=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Target estimates from a (local) PHD: ``(positions_m (K, 2), masses (K,))``.

    Rule:

    1. peaks: cells that beat every held 8-neighbour (higher weight, ties to
       the lower flat index) with density ``weight / cell area`` at least
       ``peak_density_m2``. A detected target gives about ``1 / (2 pi
       sigma^2) = 0.64`` per m^2; one step after a missed detection it keeps
       ``(1 - p_d) = 0.2`` of its mass, predicted once, which peaks at about
       0.03-0.05 per m^2 (0.02-0.03 with the uniform kernel); the prior (0.002
       per m^2) and birth (the robots' default 1e-5 per m^2 per unobserved
       step) give less (birth alone needs about 1800 unobserved steps to
       reach the default 0.02);
    2. non-maximum suppression: strongest first, a peak within
       ``merge_radius_m`` of a kept one is dropped;
    3. regions: every held cell within ``region_radius_m`` of a kept peak
       joins the nearest one (ties to the stronger);
    4. a region of mass ``m >= min_mass`` gives ``n = max(1, floor(m + 0.5))``
       estimates (none if ``m < min_mass``) at its weighted mean cell centre
       (sub-cell accuracy), each with mass ``m / n``. With ``min_mass >= 0.5``
       this is plain rounding; a lower ``min_mass`` reports a peak that holds
       a target's mass after a missed detection, ``(1 - p_d) = 0.2`` of it.

    ``owned_cells``: when given, ``cells`` may include a halo held for
    context; only regions whose peak is owned are reported (each target is
    reported once across robots). Estimates come strongest peak first.
    """
    c = np.asarray(cells, dtype=np.int64).reshape(-1)
    w = _weights(weights, c.size, "weights")
    empty = (np.zeros((0, 2)), np.zeros(0))
    if c.size == 0:
        return empty
    order = np.argsort(c, kind="stable")
    c, w = c[order], w[order]
    ixy = geometry.unflat(c)
    peaks = _peaks(c, w, ixy, peak_density_m2 * geometry.resolution_m**2)
    if peaks.size == 0:
        return empty
    centres = geometry.cell_to_world(ixy)
    seeds = _suppress_near_peaks(centres, peaks, merge_radius_m)
    mass, sx, sy = _grow_regions(centres, w, seeds, region_radius_m)
    owned = None if owned_cells is None else np.asarray(owned_cells, dtype=np.int64).reshape(-1)
    pos, masses = [], []
    for k, s in enumerate(seeds):
        if owned is not None and not np.isin(c[s], owned):
            continue
        m = mass[k]
        if m < min_mass or m <= 0:
            continue
        n = max(1, int(math.floor(m + 0.5)))
        mean = np.array([sx[k] / m, sy[k] / m])
        pos.extend([mean] * n)
        masses.extend([m / n] * n)
    if not pos:
        return empty
    return np.asarray(pos), np.asarray(masses)


def _peaks(c, w, ixy, min_weight: float) -> np.ndarray:
    """Rule 1 of :func:`extract_estimates`: the indices into ``c`` (sorted cells, weights ``w``, grid
    indices ``ixy``) of the cells of weight at least ``min_weight`` that beat every held 8-neighbour,
    strongest first (ties to the lower cell)."""
    lo = ixy.min(axis=0)
    hi = ixy.max(axis=0)
    shape = (int(hi[1] - lo[1]) + 3, int(hi[0] - lo[0]) + 3)  # the cells' bounding box and a border
    wgrid = np.full(shape, -np.inf)
    igrid = np.full(shape, np.iinfo(np.int64).max, dtype=np.int64)
    ly, lx = ixy[:, 1] - lo[1] + 1, ixy[:, 0] - lo[0] + 1
    wgrid[ly, lx] = w
    igrid[ly, lx] = c
    is_peak = w >= min_weight
    for dx, dy in _MOVES:
        wn = wgrid[ly + dy, lx + dx]
        inb = igrid[ly + dy, lx + dx]
        is_peak &= (w > wn) | ((w == wn) & (c < inb))
    peaks = np.flatnonzero(is_peak)
    return peaks[np.lexsort((c[peaks], -w[peaks]))]


def _suppress_near_peaks(centres, peaks, merge_radius_m: float) -> np.ndarray:
    """Rule 2 of :func:`extract_estimates`: the ``peaks`` (strongest first) kept, in order, dropping each
    within ``merge_radius_m`` of one kept before it."""
    kept: list[int] = []
    for p in peaks:
        if all(np.sum((centres[p] - centres[k]) ** 2) > merge_radius_m**2 for k in kept):
            kept.append(int(p))
    return np.asarray(kept)


def _grow_regions(centres, w, seeds, region_radius_m: float):
    """Rule 3 of :func:`extract_estimates`: each cell (centre ``centres``, weight ``w``) within
    ``region_radius_m`` of a seed joins the nearest (ties to the stronger, the earlier in ``seeds``);
    per seed, ``(mass, sum of w x, sum of w y)`` of its region."""
    d2 = np.sum((centres[:, None, :] - centres[None, seeds, :]) ** 2, axis=-1)
    label = np.argmin(d2, axis=1)  # first minimum = the stronger seed
    inside = d2[np.arange(len(centres)), label] <= region_radius_m**2
    label = np.where(inside, label, seeds.size)  # the cells of no region: one more label, cut off below
    mass = np.bincount(label, weights=w, minlength=seeds.size + 1)[: seeds.size]
    sx = np.bincount(label, weights=w * centres[:, 0], minlength=seeds.size + 1)[: seeds.size]
    sy = np.bincount(label, weights=w * centres[:, 1], minlength=seeds.size + 1)[: seeds.size]
    return mass, sx, sy
