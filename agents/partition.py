"""The geodesic power diagram of the paper's Eq. (8), on a robot's known map.

Robot ``i`` owns the power cell

    P_i = { x in E_known : d(x, q_i)^2 - r_i^2 <= d(x, q_j)^2 - r_j^2  for all j },

with ``d`` the geodesic distance in the known free space (Sec. III-A, last
paragraph; :mod:`agents.geodesic`) and ``r_i`` the power radius. The paper sets
``r_i = U_i``, the NUSC, which is dimensionless; the robot layer converts it to
metres, and *every radius here is in metres*. Only ``r^2`` enters, so the
sign of a radius does not matter.

Conventions:

- Generators come as ``k`` distance fields ``(k, ny, nx)`` [m] (row 0 is
  conventionally the robot itself) with their power radii ``(k,)`` [m] and
  robot ids ``(k,)`` (distinct, non-negative ints). Owner grids hold robot
  ids, ``-1`` where nobody owns the cell (not known free, or reached by no
  generator).
- Ties. Powers are compared after rounding to multiples of ``tie_tol_m2``
  (default 1e-6 m^2, far below a cell's area, far above floating-point noise
  in sums of cell steps), and an exact tie goes to the lowest *robot id*. The
  rule is pairwise (a strict total order on ``(rounded power, id)``), so the
  result does not depend on the order the generators are listed in, and two
  robots with the same map and generators compute the same diagram.
- Adjacency is 4-adjacency (shared cell edge): cells touching only at a
  corner are not neighbours.

Distance limits. A Dijkstra limit ``L_j`` on generator ``j``'s field keeps
every distance ``<= L_j`` exact and turns the rest into ``inf``; it saves
time in proportion to the area left out. Whether the owner computed from
such fields is still the exact one is decided cell by cell by
:func:`certified_mask` (a sound test: True only where it provably is). No
limit is applied implicitly: :func:`power_diagram` is exact with its
default ``limit_m = inf``. All functions are pure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.geodesic import FreeSpaceGraph, distances_from
from protocol.errors import ConfigError

DEFAULT_TIE_TOL_M2 = 1e-6


def _check_radii_ids(k: int, radii_m: np.ndarray, ids: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    radii = np.asarray(radii_m, dtype=float).reshape(-1)
    if radii.shape != (k,) or not np.all(np.isfinite(radii)):
        raise ConfigError(f"must be {k} finite numbers, got {radii_m!r}", "radii_m")
    if ids is None:
        return radii, np.arange(k, dtype=np.int64)
    id_arr = np.asarray(ids).reshape(-1)
    if id_arr.shape != (k,) or (k and not np.issubdtype(id_arr.dtype, np.integer)):
        raise ConfigError(f"must be {k} integers, got {ids!r}", "ids")
    id_arr = id_arr.astype(np.int64)
    if np.any(id_arr < 0) or np.unique(id_arr).size != k:
        raise ConfigError(f"must be distinct and non-negative, got {ids!r}", "ids")
    return radii, id_arr


def _check(
    dist_m: np.ndarray, radii_m: np.ndarray, ids: np.ndarray | None, free_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    dist = np.asarray(dist_m, dtype=float)
    if dist.ndim != 3:
        raise ConfigError(f"must be (k, ny, nx), got shape {dist.shape}", "dist_m")
    radii, id_arr = _check_radii_ids(dist.shape[0], radii_m, ids)
    free = np.asarray(free_mask, dtype=bool)
    if free.shape != dist.shape[1:]:
        raise ConfigError(f"has shape {free.shape}, fields are {dist.shape[1:]}", "free_mask")
    return dist, radii, id_arr, free


def _check_tol(tie_tol_m2: float) -> None:
    if not (np.isfinite(tie_tol_m2) and tie_tol_m2 >= 0):
        raise ConfigError(f"must be a finite number >= 0, got {tie_tol_m2!r}", "tie_tol_m2")


def _quantise(power_m2: np.ndarray, tie_tol_m2: float) -> np.ndarray:
    """Powers [m^2] rounded, in place, to whole multiples of ``tie_tol_m2`` (in those units).

    Multiplying by a positive constant and rounding to the nearest integer are
    both monotone, so the order of powers is kept (equal ones may merge).
    """
    if tie_tol_m2 > 0:
        power_m2 *= 1.0 / tie_tol_m2
        np.rint(power_m2, out=power_m2)
    return power_m2


def _power(dist: np.ndarray, radii: np.ndarray, tie_tol_m2: float) -> np.ndarray:
    """Rounded powers ``d^2 - r^2`` ``(k, ny, nx)``; ``inf`` where ``d`` is."""
    power = np.multiply(dist, dist)
    power -= (radii * radii)[:, None, None]
    return _quantise(power, tie_tol_m2)


def power_cells(
    dist_m: np.ndarray,
    radii_m: np.ndarray,
    free_mask: np.ndarray,
    ids: np.ndarray | None = None,
    tie_tol_m2: float = DEFAULT_TIE_TOL_M2,
) -> np.ndarray:
    """Owner grid ``(ny, nx)`` int64 of the power diagram: a robot id, or ``-1``.

    ``owner[x] = ids[argmin_j (d_j(x)^2 - r_j^2)]`` over the generators whose
    field is finite at ``x``, with the tie rule of the module docstring;
    ``-1`` where ``free_mask`` is False or every field is ``inf``. ``ids``
    defaults to ``0..k-1`` (array positions).
    """
    dist, radii, id_arr, free = _check(dist_m, radii_m, ids, free_mask)
    if dist.shape[0] == 0:
        return np.full(free.shape, -1, dtype=np.int64)
    _check_tol(tie_tol_m2)
    power = _power(dist, radii, tie_tol_m2)
    best = power.min(axis=0)
    owner = np.full(free.shape, -1, dtype=np.int64)
    # Highest id first, so that among exact ties the lowest id is written last.
    for j in np.argsort(id_arr)[::-1]:
        owner[power[j] == best] = id_arr[j]
    owner[~(np.isfinite(best) & free)] = -1
    return owner


def certified_mask(
    dist_m: np.ndarray,
    radii_m: np.ndarray,
    limits_m: np.ndarray | float,
    free_mask: np.ndarray,
    tie_tol_m2: float = DEFAULT_TIE_TOL_M2,
) -> np.ndarray:
    """Cells ``(ny, nx)`` whose :func:`power_cells` owner is provably the unlimited one.

    ``dist_m[j]`` must be generator ``j``'s exact field cut at ``limits_m[j]``
    (``inf`` beyond; a scalar applies to all). A generator that reads ``inf``
    at ``x`` has true power ``>= L_j^2 - r_j^2`` there, so it cannot change
    the owner if that bound, rounded, is strictly above the best rounded
    power found at ``x``. A cell is certified when that holds for every such
    generator (always for cells not free, whose owner is ``-1`` anyway, and
    everywhere when all limits are ``inf``). Cells no generator reached are
    certified only if no limit could have hidden one.
    """
    dist, radii, _, free = _check(dist_m, radii_m, None, free_mask)
    k = dist.shape[0]
    limits = np.broadcast_to(np.asarray(limits_m, dtype=float), (k,))
    _check_tol(tie_tol_m2)
    cut = np.isfinite(limits)
    if not cut.any():
        return np.ones(free.shape, dtype=bool)
    best = _power(dist, radii, tie_tol_m2).min(axis=0)
    bound = _quantise(limits[cut] ** 2 - radii[cut] ** 2, tie_tol_m2)
    hidden = ~np.isfinite(dist[cut])  # (c, ny, nx): that field says inf here
    safe = ~hidden | (bound[:, None, None] > best[None])
    return safe.all(axis=0) | ~free


def adjacent_pairs(owner: np.ndarray) -> set[tuple[int, int]]:
    """Ordered pairs ``(a, b)``, ``a != b``, of owners (>= 0) whose cells share a cell edge (4-adjacency)."""
    pairs = set()
    owner = np.asarray(owner, dtype=np.int64)  # codes up to (2**31)**2 need 64 bits
    base = int(owner.max()) + 1 if owner.size else 1
    for a, b in ((owner[:, :-1], owner[:, 1:]), (owner[:-1, :], owner[1:, :])):
        m = (a != b) & (a >= 0) & (b >= 0)
        if m.any():
            lo, hi = np.minimum(a[m], b[m]), np.maximum(a[m], b[m])
            for code in np.unique(lo * base + hi).tolist():
                x, y = divmod(code, base)
                pairs.add((x, y))
                pairs.add((y, x))
    return pairs


def cell_neighbours(owner: np.ndarray, cell_id: int) -> set[int]:
    """Ids whose cells share a cell edge with ``cell_id``'s cell (4-adjacency; corners don't count).

    ``-1`` (unowned) is never a neighbour; an absent ``cell_id`` has none.
    """
    return {b for a, b in adjacent_pairs(owner) if a == cell_id}


def cell_boundary(owner: np.ndarray, cell_id: int) -> np.ndarray:
    """Cells ``(ny, nx)`` of ``cell_id`` with a 4-neighbour not owned by ``cell_id``.

    "Not owned" includes other robots' cells, unowned cells (unknown,
    occupied, unreached) and the outside of the grid, so the grid's edge
    counts as boundary. This is "the edge of P_i" where the planner looks for
    frontier points.
    """
    owner = np.asarray(owner)
    mine = owner == cell_id
    padded = np.zeros((mine.shape[0] + 2, mine.shape[1] + 2), dtype=bool)
    padded[1:-1, 1:-1] = mine
    interior = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mine & ~interior


@dataclass(frozen=True)
class PowerDiagram:
    """A robot's power diagram (see :func:`power_diagram`).

    ``owner``: ``(ny, nx)`` robot ids or ``-1``. ``dist_m``: the ``(k, ny, nx)``
    geodesic fields used (row 0 = the robot itself). ``certified``: cells
    whose owner is provably the one unlimited fields would give (all of them
    when ``limit_m`` is ``inf``).
    """

    owner: np.ndarray
    dist_m: np.ndarray
    certified: np.ndarray
    self_id: int

    @property
    def own_cell(self) -> np.ndarray:
        return self.owner == self.self_id

    @property
    def cell_radius_m(self) -> float:
        """Largest geodesic distance [m] from the robot to a cell of its own cell (0 if empty)."""
        d = self.dist_m[0][self.own_cell]
        return float(d.max()) if d.size else 0.0

    def neighbours(self) -> set[int]:
        return cell_neighbours(self.owner, self.self_id)

    def boundary(self) -> np.ndarray:
        return cell_boundary(self.owner, self.self_id)


def power_diagram(
    graph: FreeSpaceGraph,
    points_m: np.ndarray,
    radii_m: np.ndarray,
    ids: np.ndarray | None = None,
    limit_m: float = np.inf,
    tie_tol_m2: float = DEFAULT_TIE_TOL_M2,
) -> PowerDiagram:
    """Robot ``ids[0]``'s power diagram from generators at ``points_m`` ``(k, 2)`` [m].

    Row 0 is the robot itself, the others its neighbours, ``radii_m`` their
    power radii [m]. One pass: :func:`distances_from` (every field cut at
    ``limit_m``), :func:`power_cells`, :func:`certified_mask`.

    With the default ``limit_m = inf`` the diagram is exact. A finite limit
    is an explicit approximation: a cell is then owned by the best generator
    within ``limit_m`` of it (none beyond every generator's reach), which is
    the exact owner wherever ``certified`` is True. Measured on 100 x 100
    maps, a limit small enough to save time leaves the robot's own cell
    uncertified (its cell is only bounded by the other fields reaching the
    far cells), so the robot layer should keep ``inf`` there unless it wants
    that approximation.
    """
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    k = pts.shape[0]
    if k == 0:
        raise ConfigError("need at least the robot itself", "points_m")
    radii, id_arr = _check_radii_ids(k, radii_m, ids)
    dist = distances_from(graph, pts, limit_m)
    owner = power_cells(dist, radii, graph.free, id_arr, tie_tol_m2)
    certified = certified_mask(dist, radii, limit_m, graph.free, tie_tol_m2)
    return PowerDiagram(owner=owner, dist_m=dist, certified=certified, self_id=int(id_arr[0]))
