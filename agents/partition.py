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

Distances are exact: searched over the whole known map, or with a cell horizon
(:func:`power_diagram`) only as far as they can decide an owner. All functions are pure.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from agents.geodesic import FreeSpaceGraph, Window, nearest_free_within_m, window_around
from protocol.errors import ConfigError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry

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
    if dist.ndim not in (2, 3):
        raise ConfigError(f"must be (k, ny, nx) or (k, n_cells), got shape {dist.shape}", "dist_m")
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
    """Rounded powers ``d^2 - r^2`` ``(k, ...)`` of fields ``(k, ...)``; ``inf`` where ``d`` is."""
    power = np.multiply(dist, dist)
    power -= (radii * radii).reshape(-1, *([1] * (dist.ndim - 1)))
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
    defaults to ``0..k-1`` (array positions). Fields may also come as
    ``(k, n_cells)`` over a list of cells (``free_mask`` then ``(n_cells,)``):
    the owner is then ``(n_cells,)``.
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


@dataclass(frozen=True)
class PowerDiagram:
    """A robot's power diagram (see :func:`power_diagram`).

    ``owner``: ``(ny, nx)`` robot ids or ``-1``. ``own_field_m``: ``(ny, nx)``
    the geodesic field of generator 0 (the robot itself) [m], ``inf`` off
    its known free space.
    """

    owner: np.ndarray
    own_field_m: np.ndarray
    own_limit_m: float = math.inf  # how far own_field_m was searched [m] (inf: the whole graph)


def power_diagram(
    graph: FreeSpaceGraph,
    points_m: np.ndarray,
    radii_m: np.ndarray,
    ids: np.ndarray | None = None,
    tie_tol_m2: float = DEFAULT_TIE_TOL_M2,
    horizon_m: float = math.inf,
) -> PowerDiagram:
    """Robot ``ids[0]``'s power diagram from generators at ``points_m`` ``(k, 2)`` [m] (Eq. 8).

    Row 0 is the robot itself, the others its neighbours, ``radii_m`` their
    power radii [m]. With no horizon: exact fields over the whole graph,
    then :func:`power_cells`'s rule, worked out on the graph's nodes (the
    known free cells) rather than the whole grid: every other cell has an
    infinite field, so it is ``-1`` either way.

    With a horizon ``H``: the diagram on the region ``R`` where some
    generator's power is at most ``H^2`` (``d_j(x)^2 - r_j^2 <= H^2``, the
    union of the generators' power balls), ``-1`` elsewhere, and equal there
    to the whole diagram. Every field is searched to
    ``sqrt(H^2 + r_j^2 + 2 tie_tol)`` and no farther
    (:meth:`FreeSpaceGraph.limited_fields`): a generator past its limit has
    a power above ``H^2 + 2 tie_tol``, which the tie rounding keeps above
    the least power at any node of ``R``, so it owns none of it. The rule is
    the same for every robot: a node one robot gives another (inside that
    other's own power ball) is given the same way by the other. The region
    is that of the generators whose balls can meet the robot's; one that
    cannot reach the region within its limit (straight-line distance, a
    lower bound of the path) is not searched at all. The robot's own field
    (``inf`` past its limit, ``own_limit_m``) is the one its paths use.
    """
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    k = pts.shape[0]
    if k == 0:
        raise ConfigError("need at least the robot itself", "points_m")
    radii, id_arr = _check_radii_ids(k, radii_m, ids)
    if not horizon_m > 0:
        raise ConfigError(f"must be > 0 (inf: none), got {horizon_m!r}", "horizon_m")
    owner = np.full(graph.geometry.size, -1, dtype=np.int64)
    if graph.n_nodes == 0:
        _check_tol(tie_tol_m2)
        return PowerDiagram(owner=owner.reshape(graph.geometry.shape), own_field_m=np.full(graph.geometry.shape, np.inf))
    if math.isinf(horizon_m):
        node_dist = graph.fields(graph.snap(pts))  # (k, n_nodes)
        owner[graph.flat_of_node] = power_cells(node_dist, radii, np.ones(graph.n_nodes, bool), id_arr, tie_tol_m2)
        return PowerDiagram(owner=owner.reshape(graph.geometry.shape), own_field_m=graph.to_field(node_dist[0]))
    return _horizon_diagram(graph, pts, radii, id_arr, tie_tol_m2, horizon_m, owner)


def _search_limits_m(radii: np.ndarray, horizon_m: float, tie_tol_m2: float) -> np.ndarray:
    """How far each generator's field is searched with horizon ``H``: ``sqrt(H^2 + r_j^2 + 2 tie_tol)`` [m]."""
    return np.sqrt(horizon_m**2 + radii**2 + 2.0 * tie_tol_m2)


#: Generators whose limited fields are searched together (one scipy call; ``(k, n_nodes)`` at most).
_FIELDS_AT_ONCE = 8


def _horizon_diagram(graph: FreeSpaceGraph, pts: np.ndarray, radii: np.ndarray, id_arr: np.ndarray,
                     tie_tol_m2: float, horizon_m: float, owner: np.ndarray) -> PowerDiagram:
    """:func:`power_diagram` with a horizon ``H``, a few generators at a time (:data:`_FIELDS_AT_ONCE`).

    ``S0``: the generators whose power ball can meet the robot's (straight
    line between their nodes within both limits); the region is the union
    of their balls, inside ``reach`` of the robot. Every generator that can
    reach that far within its limit is searched, so the region's owners
    are exact: the least rounded power, the lowest id among equal ones.
    """
    _check_tol(tie_tol_m2)
    limits_m = _search_limits_m(radii, horizon_m, tie_tol_m2)
    nodes = graph.snap(pts)
    centres = graph.node_centres_m[nodes]
    apart_m = np.hypot(*(centres - centres[0]).T)  # a lower bound of every path between their nodes
    in_s0 = apart_m <= limits_m + limits_m[0]
    reach_m = float(np.max((apart_m + limits_m)[in_s0]))
    best_q = np.full(graph.n_nodes, np.inf)
    best_id = np.full(graph.n_nodes, -1, dtype=np.int64)
    region = np.zeros(graph.n_nodes, dtype=bool)
    own_field = graph.limited_tree(int(nodes[0]), float(limits_m[0]))[0]
    others = np.flatnonzero(apart_m <= limits_m + reach_m)[1:]  # (the robot itself, 0, is always searched)
    chunks = [others[k : k + _FIELDS_AT_ONCE] for k in range(0, others.size, _FIELDS_AT_ONCE)]
    for j, d in itertools.chain([(0, own_field)], *(
            zip(part.tolist(), graph.limited_fields(nodes[part], limits_m[part])) for part in chunks)):
        reached = np.flatnonzero(np.isfinite(d))
        dj = d[reached]
        if in_s0[j]:
            region[reached[dj * dj - radii[j] ** 2 <= horizon_m**2]] = True
        q = _power(dj[None], radii[j : j + 1], tie_tol_m2)[0]
        held_q, held_id = best_q[reached], best_id[reached]
        better = (q < held_q) | ((q == held_q) & (id_arr[j] < held_id))
        best_q[reached[better]] = q[better]
        best_id[reached[better]] = id_arr[j]
    owner[graph.flat_of_node[region]] = best_id[region]
    return PowerDiagram(owner=owner.reshape(graph.geometry.shape), own_field_m=graph.to_field(own_field),
                        own_limit_m=float(limits_m[0]))


def horizon_window(states: np.ndarray, geometry: GridGeometry, points_m: np.ndarray, radii_m: np.ndarray,
                   horizon_m: float, tie_tol_m2: float = DEFAULT_TIE_TOL_M2) -> Window | None:
    """The part of the grid :func:`power_diagram` with horizon ``H`` searches, as a graph window.

    Generator ``j`` at ``points_m[j]`` snaps to the known free cell nearest
    to it, at most ``s_j`` away (the cell it is in, or one found in a box
    around it), and its field is searched to
    ``L_j = sqrt(H^2 + r_j^2 + 2 tie_tol)``; every node a path of that
    length reaches is within ``L_j`` of the node in a straight line. So a
    graph whose window holds every cell within ``s_j + L_j`` of each point
    (:func:`agents.geodesic.window_around`) gives the diagram of the whole
    known map, bit for bit (see :class:`agents.geodesic.FreeSpaceGraph`).
    None: no horizon, or no known free cell (the whole grid).
    """
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    radii, _ = _check_radii_ids(pts.shape[0], radii_m, None)
    _check_tol(tie_tol_m2)
    if math.isinf(horizon_m):
        return None
    snap_m = np.array([nearest_free_within_m(states, geometry, q) for q in pts])
    if not np.all(np.isfinite(snap_m)):
        return None
    return window_around(pts, snap_m + _search_limits_m(radii, horizon_m, tie_tol_m2), geometry)


_EUCLIDEAN_BLOCK = 1 << 20  # powers [m^2] computed at once by euclidean_power_owner (8 MB)


def euclidean_power_owner(centres_m: np.ndarray, poses_m: np.ndarray, radii_m: np.ndarray) -> np.ndarray:
    """For each point ``(M, 2)`` [m], the index of the generator ``(k, 2)`` [m] of least Euclidean power
    ``|x - q|^2 - r^2``, the first in generator order among equal ones (``np.argmin`` of the ``(k, M)``
    powers). Past ``_EUCLIDEAN_BLOCK`` powers it is worked out one generator at a time, so that no
    ``(k, M)`` array is made: at step 0 the points are every unknown cell of the map and the generators
    every link (all N - 1 robots when the fleet starts together)."""
    if len(poses_m) * len(centres_m) <= _EUCLIDEAN_BLOCK:
        power = np.sum((centres_m[None] - poses_m[:, None]) ** 2, axis=-1) - (radii_m**2)[:, None]
        return np.argmin(power, axis=0)
    best = np.sum((centres_m - poses_m[0]) ** 2, axis=-1) - radii_m[0] ** 2
    first = np.zeros(len(centres_m), dtype=np.int64)
    for k in range(1, len(poses_m)):
        power = np.sum((centres_m - poses_m[k]) ** 2, axis=-1) - radii_m[k] ** 2
        better = power < best
        best[better] = power[better]
        first[better] = k
    return first


def cell_owners(diagram: PowerDiagram, states: np.ndarray, held: np.ndarray, geometry: GridGeometry,
                ids: np.ndarray, poses_m: np.ndarray, radii_m: np.ndarray,
                horizon_m: float = math.inf) -> np.ndarray:
    """The owner of every cell that can carry PHD mass, flat: the diagram's, else the least Euclidean power.

    Unknown cells (and known free cells no generator reaches) have no owner
    in the geodesic diagram; they go to the least Euclidean power with the
    same radii (:func:`euclidean_power_owner`). After the initial partition
    only the cells that can carry this robot's mass need an owner (free
    cells, and the unknown cells it holds, ``held``), so the cost follows
    its holdings, not the building. With a horizon ``H`` (the diagram's),
    only unknown cells within ``H`` of the robot (row 0 of ``poses_m``) on
    either axis get one: a known free cell past the horizon is nobody's
    in this robot's view. ``-1``: no owner (or none needed).
    """
    g = geometry
    owner = diagram.owner.reshape(-1).copy()
    flat_states = states.reshape(-1)
    need = owner < 0
    if held.any():
        need &= (flat_states == FREE) | (held & (flat_states == UNKNOWN))
    else:
        need &= flat_states != OCCUPIED
    if math.isinf(horizon_m):
        rest = np.flatnonzero(need)
    else:
        need &= flat_states == UNKNOWN
        (x0, y0), (x1, y1) = g.world_to_cell(poses_m[0] - horizon_m), g.world_to_cell(poses_m[0] + horizon_m)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1 + 1, g.nx), min(y1 + 1, g.ny)
        iy, ix = np.nonzero(need.reshape(g.shape)[y0:y1, x0:x1])
        rest = (iy + y0) * g.nx + (ix + x0)
    if rest.size:
        owner[rest] = ids[euclidean_power_owner(g.cell_to_world(g.unflat(rest)), poses_m, radii_m)]
    return owner


class PowerPartition:
    """A geodesic power diagram (Eq. 8) whose radii a subclass sets: the base of the built-in partitions.

    ``diagram`` is :func:`power_diagram` over the sites; unknown cells are
    given by the core to the least Euclidean power with the same radii.
    """

    def __init__(self, config) -> None:
        self.config = config

    def radii_m(self, sites) -> np.ndarray:  # pragma: no cover - every partition sets its radii
        raise NotImplementedError

    def diagram(self, graph: FreeSpaceGraph, sites, radii_m: np.ndarray) -> PowerDiagram:
        return power_diagram(graph, sites.poses_m, radii_m, sites.ids, horizon_m=self.config.cell_horizon_m)

    def window(self, states: np.ndarray, geometry: GridGeometry, sites, radii_m: np.ndarray) -> Window | None:
        """The graph window ``diagram`` needs (:func:`horizon_window`; None: the whole known map)."""
        return horizon_window(states, geometry, sites.poses_m, radii_m, self.config.cell_horizon_m)


class NuscPowerPartition(PowerPartition):
    """The paper's partition (``robot.partition = "power"``): power radius r_i = |U_i| * scale [m].

    U_i (Eqs. 5-7) is dimensionless and enters Eq. (8) squared; it is scaled
    by a length (``nusc_radius_scale_m``, default the sensor range) so that
    the power distance is in m^2.
    """

    def radii_m(self, sites) -> np.ndarray:
        return np.abs(np.asarray(sites.nusc_U, dtype=float)) * self.config.nusc_radius_scale_m


class VoronoiPartition(PowerPartition):
    """The Fig. 4 ablation (``robot.partition = "voronoi"``): every radius zero, the geodesic Voronoi diagram."""

    def radii_m(self, sites) -> np.ndarray:
        return np.zeros(len(sites.ids))
