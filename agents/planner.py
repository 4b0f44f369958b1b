"""Goal rules of the three strategies and the choice between them (paper Sec. III-B, Algorithm 1).

All functions are pure and work on grids of one robot's knowledge:
``states`` (its explored map), ``own`` (the cells of its power cell P_i,
a boolean grid over known free cells) and its PHD weights.

- Frontiers ``L``: known free cells 4-adjacent to an unknown cell (the
  boundary of E_known inside the free space, Sec. III-B.1). ``l_i`` is the
  part of ``L`` inside P_i; such cells are always on P_i's edge, because
  their unknown neighbour is never part of P_i.
- Strategy 1 goal, Eqs. (9)-(10): the cell of P_i with the highest Gaussian
  KDE density of ``l_i`` (bandwidth ``h_x = h_y = h``, a setting; default
  3 m, a quarter of the sensor range, so that one frontier cluster gives one
  peak). Computed by a separable Gaussian filter over the frontier
  indicator, which equals Eq. (10) up to a positive constant factor (the
  discrete kernel is normalised to sum 1 and truncated at 4 h).
- Strategy 2 goal, Eq. (11): the geodesic centre of P_i, argmin over q in
  P_i of the largest geodesic distance (inside P_i) to the cells of P_i. The
  exact minimax needs one distance field per candidate; we compute the
  eccentricity from ``k`` farthest-point sources instead (first the cell
  farthest from the robot, then repeatedly the cell farthest from the sources
  so far). For cells whose farthest points are among those sources (convex
  and most room-shaped cells) this is exact; otherwise it is a lower bound
  of the eccentricity.
- Strategy 3 goal, Eq. (12): the PHD-weighted centroid of P_i. When it
  falls outside P_i, the paper falls back "to the coverage strategy": the
  geodesic centre of Eq. (11) (the variant ``outside="nearest"`` takes the
  Euclidean-nearest cell of P_i instead, which can lie across a wall). With
  no PHD mass in P_i the geodesic centre is used too.
- Strategy choice, Algorithm 1: ``l_i`` non-empty: Strategy 1 and
  ``beta_i`` = geodesic distance to the nearest cell of ``l_i``. Otherwise
  line 13, which the paper writes as ``min over beta_j of ||q_i - x||``, is
  read as ``beta_i = min_j (beta_j + d(q_i, q_j))`` over the neighbours: the
  neighbour's frontier distance plus the distance to that neighbour, an
  upper bound of the true distance to the nearest frontier that is exact
  when the path passes through the neighbour. With no finite value,
  ``beta_i = inf``. Then Strategy 3 if ``beta_i > d_f`` else Strategy 2.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra

from agents.geodesic import FreeSpaceGraph
from agents.plugins import Plan, PlanInput
from protocol.grid import FREE, UNKNOWN, GridGeometry
from protocol.messages import STRATEGY_COVER, STRATEGY_EXPLORE, STRATEGY_TRACK  # the codes on the wire


def frontier_mask(states: np.ndarray) -> np.ndarray:
    """Known free cells with an unknown 4-neighbour (the map's edge is not unknown)."""
    unknown = states == UNKNOWN
    near = np.zeros_like(unknown)
    near[1:, :] |= unknown[:-1, :]
    near[:-1, :] |= unknown[1:, :]
    near[:, 1:] |= unknown[:, :-1]
    near[:, :-1] |= unknown[:, 1:]
    return (states == FREE) & near


def frontier_density(frontier_in_cell: np.ndarray, geometry: GridGeometry, bandwidth_m: float) -> np.ndarray:
    """Eq. (10) on every cell, up to a constant factor: Gaussian KDE of the frontier points."""
    sigma_cells = bandwidth_m / geometry.resolution_m
    return ndimage.gaussian_filter(frontier_in_cell.astype(float), sigma_cells, mode="constant", cval=0.0,
                                   truncate=4.0)


def cell_box(own: np.ndarray, margin: int) -> tuple[slice, slice] | None:
    """The rows and columns of the cells of ``own`` ``(ny, nx)``, widened by ``margin`` cells within the
    grid (None: no cell)."""
    rows, cols = np.flatnonzero(own.any(axis=1)), np.flatnonzero(own.any(axis=0))
    if rows.size == 0:
        return None
    return (slice(max(int(rows[0]) - margin, 0), int(rows[-1]) + margin + 1),
            slice(max(int(cols[0]) - margin, 0), int(cols[-1]) + margin + 1))


def cell_frontier(states: np.ndarray, own: np.ndarray) -> np.ndarray:
    """``frontier_mask(states) & own``, worked out on the cells around ``own`` only (the same cells)."""
    out = np.zeros(own.shape, dtype=bool)
    box = cell_box(own, 1)  # (a cell's 4-neighbours are inside)
    if box is not None:
        out[box] = frontier_mask(states[box]) & own[box]
    return out


def frontier_goal(own: np.ndarray, frontier_in_cell: np.ndarray, geometry: GridGeometry,
                  bandwidth_m: float, on_frontier: bool = False) -> np.ndarray:
    """Eq. (9): the cell centre [m] of P_i where the frontier density is highest (lowest flat index on ties).

    ``on_frontier``: the maximum over the frontier points of P_i only (``RobotConfig.explore_goal``).
    The density is worked out on the cells within the kernel's reach of P_i
    (``frontier_in_cell`` lies in P_i, so the rest adds zeros): the same
    values as over the whole grid, and the same argmax, in the same order.
    """
    reach = int(4.0 * bandwidth_m / geometry.resolution_m + 0.5) + 1  # past gaussian_filter's truncate=4 radius
    box = cell_box(own, reach)
    if box is None:  # (no cell: as np.argmax of all -inf)
        return geometry.cell_to_world(geometry.unflat(0))
    rho = frontier_density(frontier_in_cell[box], geometry, bandwidth_m)
    rho = np.where(own[box] & frontier_in_cell[box] if on_frontier else own[box], rho, -np.inf)
    if not np.any(rho > -np.inf):  # (no frontier point in the cell: as np.argmax of all -inf)
        return geometry.cell_to_world(geometry.unflat(0))
    iy, ix = np.unravel_index(int(np.argmax(rho)), rho.shape)  # row-major in the box: the grid's flat order
    return geometry.cell_to_world(np.array([ix + box[1].start, iy + box[0].start]))


def _cell_subgraph(graph: FreeSpaceGraph, own: np.ndarray):
    nodes = graph.nodes_of_flat(np.flatnonzero(own.ravel()))
    nodes = nodes[nodes >= 0]
    return nodes, graph.csr[nodes][:, nodes]


def geodesic_centre(graph: FreeSpaceGraph, own: np.ndarray, q_m: np.ndarray, sources: int = 6) -> np.ndarray:
    """Eq. (11): the cell centre [m] of P_i minimising the geodesic eccentricity within P_i.

    Uses ``sources`` farthest-point sources (see the module docstring).
    Cells of P_i not connected to the robot's own cell are ignored.
    """
    nodes, sub = _cell_subgraph(graph, own)
    if nodes.size == 0:
        return np.asarray(q_m, dtype=float).copy()
    centres = graph.node_centres_m[nodes]
    start = int(np.argmin(np.sum((centres - np.asarray(q_m)) ** 2, axis=1)))
    d_start = dijkstra(sub, indices=start)
    reach = np.isfinite(d_start)
    fields = []
    # The first source is the cell farthest from the robot, not the robot's
    # own cell: that is rarely an extreme point, and as a source it would keep
    # the farthest-point sequence away from the corner of P_i next to it.
    src = int(np.argmax(np.where(reach, d_start, -1.0)))
    ecc = np.zeros(nodes.size)
    for _ in range(sources):
        d = dijkstra(sub, indices=src)
        fields.append(d)
        ecc = np.maximum(ecc, np.where(reach, d, 0.0))
        far = np.where(reach, np.min(fields, axis=0), -1.0)
        src = int(np.argmax(far))
        if far[src] <= 0:
            break
    ecc = np.where(reach, ecc, np.inf)
    return centres[int(np.argmin(ecc))]


TRACK_OUTSIDE = ("coverage", "nearest")


def weighted_centroid(own: np.ndarray, weights: np.ndarray, geometry: GridGeometry,
                      outside: str = "coverage") -> np.ndarray | None:
    """Eq. (12): the PHD-weighted centroid [m] of P_i.

    ``None`` when P_i holds no PHD mass, or when the centroid lies outside
    P_i and ``outside`` is ``"coverage"`` (the paper: the caller falls back
    to the coverage goal); with ``"nearest"`` it is projected to the nearest
    cell of P_i instead.
    """
    if outside not in TRACK_OUTSIDE:
        raise ValueError(f"outside must be one of {TRACK_OUTSIDE}, got {outside!r}")
    w = np.where(own, weights, 0.0)
    mass = float(w.sum())
    if not own.any() or mass <= 0:
        return None
    centres = geometry.centres_m()
    g = np.tensordot(w, centres, axes=([0, 1], [0, 1])) / mass
    ix, iy = geometry.world_to_cell(g)
    if geometry.inside(np.array([ix, iy])) and own[iy, ix]:
        return g
    if outside == "coverage":
        return None
    cells = centres[own]
    return cells[int(np.argmin(np.sum((cells - g) ** 2, axis=1)))]


def frontier_distance(dist_self: np.ndarray, frontier_in_cell: np.ndarray) -> float:
    """Algorithm 1 line 8: beta_i = min over l_i of the geodesic distance from the robot [m]."""
    d = dist_self[frontier_in_cell]
    return float(d.min()) if d.size else math.inf


def relayed_frontier_distance(neighbour_beta_m: np.ndarray, neighbour_dist_m: np.ndarray) -> float:
    """Algorithm 1 line 13, read as min_j (beta_j + d(q_i, q_j)) (see the module docstring)."""
    total = np.asarray(neighbour_beta_m, dtype=float) + np.asarray(neighbour_dist_m, dtype=float)
    return float(total.min()) if total.size else math.inf


def choose_strategy(has_frontier: bool, beta_m: float, d_f_m: float, mode: str = "full") -> int:
    """Algorithm 1 lines 7-20, with the paper's single-strategy ablations as ``mode``."""
    if mode == "coverage":
        return STRATEGY_COVER
    if mode == "tracking":
        return STRATEGY_TRACK
    if has_frontier:
        return STRATEGY_EXPLORE
    return STRATEGY_TRACK if beta_m > d_f_m else STRATEGY_COVER


def nusc(weights_fov: np.ndarray, p_d: float, mu: float) -> tuple[float, float, float]:
    """Eqs. (5)-(7): (C_max, C_exp, U) of a robot from the PHD over its field of view.

    ``weights_fov``: PHD mass of each free cell of F_i (p_d is constant on F_i).
    C_max = mu * max_F p_d nu, with mu = 1 / (the highest PHD per cell expected,
    "the maximum target density in the task space"); we cap ``mu * max nu`` at
    1, which is what makes the capacity *normalised*: a view denser than the
    nominal maximum counts as full, not as more than full.
    C_exp = (sum_F p_d nu) / (sum_F nu), which is p_d for any non-zero PHD (we
    define it as p_d for a PHD that is zero on F_i too). U = C_max - C_exp then
    lies in [-p_d, 0]: near -p_d where the view holds little target density
    (a large power cell), 0 where it watches a localised target (a smaller
    cell, so that neighbours come closer), as the paper intends.
    """
    w = np.asarray(weights_fov, dtype=float)
    c_max = p_d * min(1.0, mu * float(w.max())) if w.size else 0.0
    total = float(w.sum())
    c_exp = p_d * total / total if total > 0 else p_d
    return c_max, c_exp, c_max - c_exp


def field_at(field_m: np.ndarray, geometry: GridGeometry, p_m: np.ndarray) -> float:
    """The value of a distance field ``(ny, nx)`` [m] at the cell of point ``p_m`` (inf off the grid)."""
    ix, iy = geometry.world_to_cell(np.asarray(p_m))
    if 0 <= ix < geometry.nx and 0 <= iy < geometry.ny:
        return float(field_m[iy, ix])
    return math.inf


class PaperPlanner:
    """Algorithm 1 of the paper: beta (Eq. 12's line 13), the strategy, and its goal (Eqs. 9-11).

    The built-in planner (``robot.planner = "paper"``); the settings it reads
    are ``d_f_m``, ``strategy``, ``explore_goal``, ``kde_bandwidth_m``,
    ``track_outside`` and ``centre_sources``. It sends no payload: beta and
    the strategy travel in every RobotState.
    """

    payload_type = None

    def __init__(self, config) -> None:
        self.config = config

    def plan(self, view: PlanInput) -> Plan:
        cfg, g, own = self.config, view.geometry, view.cell
        frontier_in_cell = cell_frontier(view.states, own)
        has_frontier = bool(frontier_in_cell.any())
        if has_frontier:
            beta_m = frontier_distance(view.distance_m, frontier_in_cell)
        elif view.step == 0:  # no beta relayed yet: the nearest frontier of its own known map
            beta_m = frontier_distance(view.distance_m, frontier_mask(view.states))
        else:
            betas = np.array([n.beta_m for n in view.neighbours])
            dists = np.array([field_at(view.distance_m, g, n.pose_m) for n in view.neighbours])
            beta_m = relayed_frontier_distance(betas, dists)
        strategy = choose_strategy(has_frontier, beta_m, cfg.d_f_m, cfg.strategy)
        if strategy == STRATEGY_EXPLORE and has_frontier:
            goal = frontier_goal(own, frontier_in_cell, g, cfg.kde_bandwidth_m,
                                 on_frontier=cfg.explore_goal == "frontier")
        elif strategy == STRATEGY_TRACK:
            goal = weighted_centroid(own, view.phd(), g, cfg.track_outside)
            if goal is None:
                goal = geodesic_centre(view.graph, own, view.pose_m, cfg.centre_sources)
        else:
            goal = geodesic_centre(view.graph, own, view.pose_m, cfg.centre_sources)
        return Plan(goal_m=np.asarray(goal, dtype=float), strategy=strategy, beta_m=beta_m)
