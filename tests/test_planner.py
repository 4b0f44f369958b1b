"""The planner's goal rules and strategy choice against hand-worked cases and the paper's equations.

Paper: Sec. III-B, Eqs. (5)-(12) and Algorithm 1. Every reference value here
is computed independently of ``agents/planner.py``: Eq. (10) is evaluated
directly as a sum of 2-D Gaussians, the geodesic centre of Eq. (11) by a
brute-force exact minimax (all-pairs Dijkstra over a graph the test builds
itself), the centroid of Eq. (12) and the NUSC of Eqs. (5)-(7) by their
formulas.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from agents.geodesic import FreeSpaceGraph
from agents.planner import (
    STRATEGY_COVER,
    STRATEGY_EXPLORE,
    STRATEGY_TRACK,
    choose_strategy,
    frontier_density,
    frontier_distance,
    frontier_goal,
    frontier_mask,
    geodesic_centre,
    nusc,
    relayed_frontier_distance,
    weighted_centroid,
)
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry

SQRT2 = math.sqrt(2.0)


def _states(rows: list[str]) -> np.ndarray:
    """'.' free, '#' occupied, '?' unknown; ``rows[iy]`` is row ``iy`` (so the list reads upside down)."""
    code = {".": FREE, "#": OCCUPIED, "?": UNKNOWN}
    return np.array([[code[c] for c in r] for r in rows], dtype=np.int8)


def _mask(rows: list[str]) -> np.ndarray:
    return np.array([[c == "F" for c in r] for r in rows], dtype=bool)


# --------------------------------------------------------------------------- frontiers


def test_frontier_is_free_cell_4_adjacent_to_unknown_not_diagonal():
    states = _states([
        ".....",
        ".....",
        "..?..",
        ".....",
        ".....",
    ])
    want = _mask([
        ".....",
        "..F..",
        ".F.F.",
        "..F..",
        ".....",
    ])
    np.testing.assert_array_equal(frontier_mask(states), want)


def test_occupied_and_unknown_cells_are_never_frontier():
    states = _states([
        "..#?.",
        ".#??#",
        "..#?.",
        "?????",
    ])
    want = _mask([
        "....F",  # unknown to the left
        ".....",  # (0, 1): its neighbours are free or occupied
        "FF..F",  # unknown above (row 3); (4, 2) also to the left
        ".....",
    ])
    got = frontier_mask(states)
    np.testing.assert_array_equal(got, want)
    assert not got[states == OCCUPIED].any()
    assert not got[states == UNKNOWN].any()


def test_map_edge_is_not_unknown_and_there_is_no_wrap_around():
    assert not frontier_mask(np.full((6, 7), FREE, np.int8)).any()
    assert not frontier_mask(np.full((6, 7), UNKNOWN, np.int8)).any()
    assert not frontier_mask(np.full((6, 7), OCCUPIED, np.int8)).any()
    # Unknown in the first column, free in the last: neighbours only if the grid wrapped.
    states = _states([
        "?...#",
        "#...?",
    ])
    got = frontier_mask(states)
    want = np.zeros(states.shape, bool)
    want[0, 1] = True
    want[1, 3] = True
    np.testing.assert_array_equal(got, want)


def test_diagonal_only_contact_is_not_frontier():
    states = _states([
        "?#.",
        "#..",
        "...",
    ])
    assert not frontier_mask(states).any()


# --------------------------------------------------------------------------- Eq. (10)


def _eq10(points_m: np.ndarray, at_m: np.ndarray, h: float) -> np.ndarray:
    """Eq. (10) at every point of ``at_m`` (..., 2): mean of 2-D Gaussians of bandwidth h."""
    d2 = np.sum((at_m[..., None, :] - points_m) ** 2, axis=-1)
    return np.exp(-d2 / (2.0 * h * h)).sum(axis=-1) / (points_m.shape[0] * 2.0 * math.pi * h * h)


def _cheb_cells(mask: np.ndarray) -> np.ndarray:
    """Per cell, the largest Chebyshev cell distance to any True cell of ``mask``."""
    iy, ix = np.nonzero(mask)
    gy, gx = np.indices(mask.shape)
    return np.maximum(np.abs(gy[..., None] - iy).max(-1), np.abs(gx[..., None] - ix).max(-1))


@pytest.mark.parametrize("corner", [False, True])
def test_frontier_density_is_proportional_to_eq10(corner):
    # 0.5 m cells, offset origin, h = 2 m = 4 cells: units and offsets both matter.
    g = GridGeometry(0.5, (-3.0, 2.0), (60, 70))
    h = 2.0
    rng = np.random.default_rng(11)
    frontier = np.zeros(g.shape, bool)
    y0, x0 = (0, 0) if corner else (22, 28)  # a block at the grid's corner: no mass may be mirrored in
    frontier[y0 : y0 + 12, x0 : x0 + 12] = rng.random((12, 12)) < 0.3
    assert frontier.sum() > 10
    rho = frontier_density(frontier, g, h)
    centres = g.centres_m()
    direct = _eq10(centres[frontier], centres, h)
    # The discrete kernel is cut at 4 sigma = 16 cells (per axis); compare where every
    # frontier point is within 15 cells per axis, so no term of Eq. (10) is cut.
    near = _cheb_cells(frontier) <= 15
    assert near.sum() > 100
    ratio = rho[near] / direct[near]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-6)
    assert ratio[0] > 0
    # Elsewhere the filter only drops terms: never more than Eq. (10) says.
    assert np.all(rho <= ratio[0] * direct * (1 + 1e-9) + 1e-300)


def _frontier_world():
    """Free 30 x 40 map (0.5 m) with a big unknown block in the lower right corner and a small one on the left."""
    g = GridGeometry(0.5, (1.0, -2.0), (30, 40))
    states = np.full(g.shape, FREE, np.int8)
    states[0:8, 28:40] = UNKNOWN  # big, in the corner: an L of 20 frontier cells
    states[22, 5:7] = UNKNOWN  # small, an L-shaped pocket of 3 cells: 7 frontier cells
    states[23, 5] = UNKNOWN
    states[15, 10:20] = OCCUPIED  # a wall, for good measure
    return g, states


def _direct_argmax(own, frontier_in_cell, g, h):
    centres = g.centres_m()
    direct = _eq10(centres[frontier_in_cell], centres, h)
    vals = np.where(own, direct, -np.inf)
    order = np.argsort(vals, axis=None)[::-1]
    best, second = vals.flat[order[0]], vals.flat[order[1]]
    assert best > second * (1 + 1e-6), "test case must have a unique maximum"
    iy, ix = np.unravel_index(order[0], g.shape)
    return centres[iy, ix], direct


def test_frontier_goal_is_argmax_of_eq10_near_the_bigger_cluster():
    g, states = _frontier_world()
    h = 1.5
    own = states == FREE
    fr = frontier_mask(states) & own
    goal = frontier_goal(own, fr, g, h)
    want, direct = _direct_argmax(own, fr, g, h)
    np.testing.assert_allclose(goal, want, atol=1e-12)
    # Near the big block (x in [15, 21), y in [-2, 2)), far from the small one.
    assert 14.0 <= goal[0] <= 21.0 and -2.0 <= goal[1] <= 3.0
    # The unrestricted density peaks inside the unknown block: the goal is held to P_i.
    iy, ix = np.unravel_index(np.argmax(direct), g.shape)
    assert states[iy, ix] == UNKNOWN
    ix, iy = g.world_to_cell(goal)
    assert own[iy, ix]


def test_frontier_goal_on_frontier_is_the_densest_frontier_point_of_the_cell():
    g, states = _frontier_world()
    h = 1.5
    own = states == FREE
    fr = frontier_mask(states) & own
    goal = frontier_goal(own, fr, g, h, on_frontier=True)
    want, _ = _direct_argmax(fr, fr, g, h)  # Eq. (10) evaluated on the frontier points only
    np.testing.assert_allclose(goal, want, atol=1e-12)
    ix, iy = g.world_to_cell(goal)
    assert fr[iy, ix]
    # A corridor between two unknown strips: the cell's peak is in the middle, off both frontiers.
    g2 = GridGeometry(1.0, (0.0, 0.0), (10, 8))
    corridor = np.full(g2.shape, FREE, np.int8)
    corridor[:, [0, 7]] = UNKNOWN
    own2 = corridor == FREE
    fr2 = frontier_mask(corridor) & own2
    mid = frontier_goal(own2, fr2, g2, 3.0)
    edge = frontier_goal(own2, fr2, g2, 3.0, on_frontier=True)
    assert 3.0 <= mid[0] <= 5.0 and edge[0] in (1.5, 6.5)


def test_frontier_goal_only_looks_at_own_cells():
    g, states = _frontier_world()
    h = 1.5
    own = states == FREE
    own[:, 20:] = False  # P_i: the left half; the big block's frontier is not l_i
    fr = frontier_mask(states) & own
    goal = frontier_goal(own, fr, g, h)
    want, _ = _direct_argmax(own, fr, g, h)
    np.testing.assert_allclose(goal, want, atol=1e-12)
    small_centre = g.cell_to_world(np.array([5.5, 22.5]))  # the small pocket's corner
    assert np.linalg.norm(goal - small_centre) < 1.5
    # Now P_i is only a strip next to the big block, and not where its density peaks.
    own2 = np.zeros(g.shape, bool)
    own2[10:14, 30:40] = True  # above the block; row 8 is its frontier, row 9 free
    fr2 = frontier_mask(states) & own2
    assert not fr2.any()  # the strip has no frontier of its own
    fr2 = frontier_mask(states) & (states == FREE)  # density of all frontiers, goal held to the strip
    goal2 = frontier_goal(own2, fr2, g, h)
    want2, _ = _direct_argmax(own2, fr2, g, h)
    np.testing.assert_allclose(goal2, want2, atol=1e-12)
    ix, iy = g.world_to_cell(goal2)
    assert own2[iy, ix] and iy == 10  # the strip's row closest to the block


# --------------------------------------------------------------------------- Eq. (11)


def _exact_eccentricity(states: np.ndarray, own: np.ndarray, g: GridGeometry, q_m):
    """Brute-force Eq. (11): centres (m, 2) of the own cells connected to q's cell and their exact eccentricity.

    Builds its own graph: 8-neighbour moves between own cells, a diagonal one only when both
    cells it cuts past are free (the convention of agents/geodesic.py), lengths res and res*sqrt2.
    """
    cells = np.argwhere(own & (states == FREE))  # (iy, ix)
    index = {tuple(c): k for k, c in enumerate(cells)}
    n = len(cells)
    w = np.zeros((n, n))
    free = states == FREE
    ny, nx = states.shape
    for k, (iy, ix) in enumerate(cells):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                j = index.get((iy + dy, ix + dx))
                if (dy or dx) and j is not None:
                    if dy and dx and not (free[iy + dy, ix] and free[iy, ix + dx]):
                        continue
                    w[k, j] = g.resolution_m * (SQRT2 if dy and dx else 1.0)
    d = dijkstra(w, directed=False)
    centres = g.cell_to_world(cells[:, ::-1])
    start = int(np.argmin(np.sum((centres - q_m) ** 2, axis=1)))
    reach = np.isfinite(d[start])
    return centres[reach], d[np.ix_(reach, reach)].max(axis=1)


def _ecc_gap(states, own, g, q_m, sources=6):
    p = geodesic_centre(FreeSpaceGraph(states, g), own, np.asarray(q_m, float), sources=sources)
    centres, ecc = _exact_eccentricity(states, own, g, np.asarray(q_m, float))
    hit = np.flatnonzero(np.all(np.isclose(centres, p), axis=1))
    assert hit.size == 1, "the goal must be the centre of a connected own cell"
    return p, ecc[hit[0]] - ecc.min(), centres[np.argmin(ecc)]


@pytest.mark.parametrize("q_cell", [(0, 0), (6, 10), (3, 5), (5, 2)])
def test_geodesic_centre_of_odd_rectangle_is_its_centre_cell(q_cell):
    g = GridGeometry(0.5, (2.0, -1.0), (15, 12))
    states = np.full(g.shape, FREE, np.int8)
    own = np.zeros(g.shape, bool)
    own[1:12, 2:9] = True  # 7 wide (ix 2..8) x 11 tall (iy 1..11): centre cell (5, 6)
    q = g.cell_to_world(np.array(q_cell) + [2, 1])
    p, gap, _ = _ecc_gap(states, own, g, q)
    np.testing.assert_allclose(p, g.cell_to_world(np.array([5, 6])))
    assert gap == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("n, q", [(17, (14.5, 10.5)), (17, (15.5, 7.5)), (16, (2.5, 1.5)), (12, (9.5, 3.5))])
def test_geodesic_centre_of_square_with_robot_inside(n, q):
    # Regression: with the robot's own (interior) cell as the first farthest-point
    # source, the corner next to the robot never became a source and the goal came
    # out up to 3 cells off centre (17 x 17, robot at (14.5, 10.5) -> (5.5, 8.5)).
    g = GridGeometry(1.0, (0.0, 0.0), (n, n))
    states = np.full(g.shape, FREE, np.int8)
    own = np.ones(g.shape, bool)
    p, gap, _ = _ecc_gap(states, own, g, q)
    assert np.all(np.abs(p - n / 2.0) <= 0.5 + 1e-9)  # the centre cell, one of the 4 central ones when n is even
    assert gap == pytest.approx(0.0, abs=1e-12)


def test_geodesic_centre_of_corridor_and_room_is_not_euclidean_centroid():
    # A 9 x 9 room (ix 0..8) with a 20 cell corridor (ix 9..28) at iy 4.
    g = GridGeometry(1.0, (0.0, 0.0), (9, 29))
    states = np.full(g.shape, OCCUPIED, np.int8)
    states[:, 0:9] = FREE
    states[4, 9:29] = FREE
    own = states == FREE
    q = np.array([2.5, 2.5])
    p, gap, best = _ecc_gap(states, own, g, q)
    assert gap == pytest.approx(0.0, abs=1e-9)
    euclid = g.centres_m()[own].mean(axis=0)
    assert euclid[0] < 7.5  # the room holds most cells
    # The longest geodesic runs from the corridor's end (28.5) to the room's far corners:
    # its midpoint is in the corridor, about 14.8 m from the end.
    assert 12.5 <= p[0] <= 14.5 and p[1] == 4.5
    assert np.linalg.norm(p - euclid) > 5.0


def test_geodesic_centre_of_l_shape_when_euclidean_centroid_is_outside():
    g = GridGeometry(1.0, (0.0, 0.0), (15, 15))
    states = np.full(g.shape, FREE, np.int8)
    own = np.zeros(g.shape, bool)
    own[0:3, :] = True
    own[:, 0:3] = True
    euclid = g.centres_m()[own].mean(axis=0)
    ix, iy = g.world_to_cell(euclid)
    assert not own[iy, ix]  # (4.83, 4.83): in the L's notch
    p, gap, _ = _ecc_gap(states, own, g, np.array([13.5, 1.5]))
    assert gap <= g.resolution_m * SQRT2 + 1e-9
    ix, iy = g.world_to_cell(p)
    assert own[iy, ix] and ix <= 3 and iy <= 3  # at the inner corner


def _random_blob(rng, n):
    """A room with 0-3 random rectangular obstacles; own = its largest 4-connected free part."""
    from scipy import ndimage

    states = np.full((n, n), FREE, np.int8)
    for _ in range(int(rng.integers(0, 4))):
        x0, y0 = rng.integers(0, n, 2)
        w, h = rng.integers(1, 5, 2)
        states[y0 : y0 + h, x0 : x0 + w] = OCCUPIED
    lab, nl = ndimage.label(states == FREE)
    sizes = ndimage.sum(states == FREE, lab, range(1, nl + 1))
    own = lab == 1 + int(np.argmax(sizes))
    return states, own


def test_geodesic_centre_within_one_cell_diagonal_on_random_blobs():
    rng = np.random.default_rng(2024)
    g_res = 0.5
    worst = 0.0
    for _ in range(40):
        n = int(rng.integers(6, 16))
        g = GridGeometry(g_res, (-1.0, 3.0), (n, n))
        states, own = _random_blob(rng, n)
        cells = np.argwhere(own)
        iy, ix = cells[rng.integers(len(cells))]
        q = g.cell_to_world(np.array([ix, iy])) + rng.uniform(-0.2, 0.2, 2)
        _, gap, _ = _ecc_gap(states, own, g, q)
        assert gap >= -1e-9
        worst = max(worst, gap)
        assert gap <= g_res * SQRT2 + 1e-9
    assert worst > 0  # not always exact: the bound is what holds


def test_geodesic_centre_ignores_parts_not_connected_to_the_robot():
    g = GridGeometry(1.0, (0.0, 0.0), (10, 20))
    states = np.full(g.shape, FREE, np.int8)
    states[:, 5] = OCCUPIED
    own = states == FREE
    own[:, :5] = False
    own[1:4, 1:4] = True  # a 3 x 3 part left of the wall, the big part right of it
    p, gap, _ = _ecc_gap(states, own, g, np.array([1.5, 1.5]))
    np.testing.assert_allclose(p, [2.5, 2.5])
    assert gap == pytest.approx(0.0)
    # No own cell at all: stay put.
    q = np.array([3.2, 4.7])
    np.testing.assert_array_equal(geodesic_centre(FreeSpaceGraph(states, g), np.zeros(g.shape, bool), q), q)


def test_geodesic_centre_farthest_point_approximation_is_not_exact_around_a_pillar():
    """Documented limitation: a ring-shaped cell (a 13 x 13 room around a 5 x 5 pillar).

    Each candidate's farthest cell is on the far side of the pillar, a different cell
    for each candidate, so 6 farthest-point sources miss some: with the robot at
    (6.5, 0.5) the default picks the ring's corner (3.5, 3.5), whose exact
    eccentricity is 3 m (3 cells) above the minimum (at (6.5, 3.5)). With enough
    sources (here 12; every cell in general) it is exact.
    """
    g = GridGeometry(1.0, (0.0, 0.0), (13, 13))
    states = np.full(g.shape, FREE, np.int8)
    states[4:9, 4:9] = OCCUPIED
    own = states == FREE
    q = np.array([6.5, 0.5])
    p, gap, _ = _ecc_gap(states, own, g, q)
    assert 0.0 <= gap <= 3.0 + 1e-9  # 3.0 with the current 6-source rule
    _, gap_all, _ = _ecc_gap(states, own, g, q, sources=own.sum())
    assert gap_all == pytest.approx(0.0, abs=1e-9)


def test_geodesic_centre_with_every_cell_a_source_is_the_exact_minimax():
    rng = np.random.default_rng(5)
    for _ in range(15):
        n = int(rng.integers(6, 11))
        g = GridGeometry(1.0, (0.0, 0.0), (n, n))
        states = np.where(rng.random((n, n)) < 0.25, OCCUPIED, FREE).astype(np.int8)
        own = states == FREE
        if not own.any():
            continue
        cells = np.argwhere(own)
        iy, ix = cells[rng.integers(len(cells))]
        _, gap, _ = _ecc_gap(states, own, g, g.cell_to_world(np.array([ix, iy])), sources=int(own.sum()))
        assert gap == pytest.approx(0.0, abs=1e-9)


# --------------------------------------------------------------------------- Eq. (12)


def test_weighted_centroid_of_two_point_masses_is_their_weighted_mean():
    g = GridGeometry(0.5, (1.0, -2.0), (12, 16))
    own = np.zeros(g.shape, bool)
    own[2:10, 3:14] = True
    w = np.zeros(g.shape)
    w[3, 4] = 1.0
    w[8, 12] = 3.0
    w[0, 0] = 50.0  # outside P_i: ignored
    a = g.cell_to_world(np.array([4, 3]))
    b = g.cell_to_world(np.array([12, 8]))
    got = weighted_centroid(own, w, g)
    np.testing.assert_allclose(got, (a + 3 * b) / 4, atol=1e-12)  # inside P_i: not snapped to a cell centre


def test_weighted_centroid_outside_u_shaped_cell_falls_back_to_coverage_or_is_projected():
    """The paper falls back to the coverage goal (None here); the "nearest" variant projects into P_i."""
    g = GridGeometry(1.0, (0.0, 0.0), (12, 12))
    own = np.zeros(g.shape, bool)
    own[:, 0:3] = True  # left arm
    own[:, 9:12] = True  # right arm
    own[0:3, :] = True  # bottom
    w = np.zeros(g.shape)
    w[11, 1] = 1.0  # top of the left arm, (1.5, 11.5)
    w[11, 10] = 2.0  # top of the right arm, (10.5, 11.5)
    c = np.array([(1.5 + 2 * 10.5) / 3, 11.5])  # (7.5, 11.5): in the U's gap
    ix, iy = g.world_to_cell(c)
    assert not own[iy, ix]
    centres = g.centres_m()[own]
    d = np.linalg.norm(centres - c, axis=1)
    assert np.sort(d)[1] > d.min() + 0.1  # unique nearest cell
    assert weighted_centroid(own, w, g) is None
    got = weighted_centroid(own, w, g, outside="nearest")
    np.testing.assert_allclose(got, centres[np.argmin(d)])
    np.testing.assert_allclose(got, [9.5, 11.5])
    with pytest.raises(ValueError, match="outside"):
        weighted_centroid(own, w, g, outside="wall")


def test_weighted_centroid_random_mass_matches_formula_or_projection():
    rng = np.random.default_rng(9)
    g = GridGeometry(0.5, (-4.0, 0.0), (20, 25))
    for _ in range(20):
        own = rng.random(g.shape) < 0.5
        w = rng.random(g.shape) ** 4
        c = g.centres_m()
        wm = np.where(own, w, 0.0)
        want = (wm[..., None] * c).sum(axis=(0, 1)) / wm.sum()
        got = weighted_centroid(own, w, g, outside="nearest")
        ix, iy = g.world_to_cell(want)
        if own[iy, ix]:
            np.testing.assert_allclose(got, want, atol=1e-9)
            np.testing.assert_array_equal(weighted_centroid(own, w, g), got)
        else:
            assert weighted_centroid(own, w, g) is None
            d = np.linalg.norm(c[own] - want, axis=1)
            assert np.linalg.norm(got - want) == pytest.approx(d.min())
            gx, gy = g.world_to_cell(got)
            assert own[gy, gx]


def test_weighted_centroid_without_mass_is_none():
    g = GridGeometry(1.0, (0.0, 0.0), (5, 6))
    own = np.ones(g.shape, bool)
    assert weighted_centroid(own, np.zeros(g.shape), g) is None
    assert weighted_centroid(np.zeros(g.shape, bool), np.ones(g.shape), g) is None
    w = np.zeros(g.shape)
    w[0, 0] = 1.0
    own[0, 0] = False
    assert weighted_centroid(own, w, g) is None  # mass only outside P_i


# --------------------------------------------------------------------------- Algorithm 1


def test_frontier_distance_is_min_over_frontier_cells():
    dist = np.array([[0.0, 1.0, 2.0], [1.0, np.inf, 2.5], [2.0, 2.4, 3.0]])
    fr = np.zeros((3, 3), bool)
    fr[2, 2] = fr[1, 2] = True
    assert frontier_distance(dist, fr) == 2.5
    assert frontier_distance(dist, np.zeros((3, 3), bool)) == math.inf
    only_unreachable = np.zeros((3, 3), bool)
    only_unreachable[1, 1] = True
    assert frontier_distance(dist, only_unreachable) == math.inf


def test_relayed_frontier_distance_is_min_of_beta_plus_distance():
    assert relayed_frontier_distance(np.array([3.0, 1.0, np.inf]), np.array([2.0, 5.0, 1.0])) == 5.0
    assert relayed_frontier_distance(np.array([np.inf, 4.0]), np.array([0.5, np.inf])) == math.inf
    assert relayed_frontier_distance(np.array([]), np.array([])) == math.inf
    assert relayed_frontier_distance([7.0], [0.25]) == 7.25


@pytest.mark.parametrize(
    "has_frontier, beta, d_f, want",
    [
        (True, 0.0, 10.0, STRATEGY_EXPLORE),
        (True, 100.0, 10.0, STRATEGY_EXPLORE),  # l_i non-empty wins whatever beta is
        (True, math.inf, 10.0, STRATEGY_EXPLORE),
        (False, 10.5, 10.0, STRATEGY_TRACK),  # beta > d_f
        (False, 10.0, 10.0, STRATEGY_COVER),  # not strictly greater
        (False, 3.0, 10.0, STRATEGY_COVER),
        (False, math.inf, 10.0, STRATEGY_TRACK),  # no frontier known anywhere
        (False, 1e9, math.inf, STRATEGY_COVER),  # d_f = inf: never track
        (False, math.inf, math.inf, STRATEGY_COVER),
        (False, 0.0, 0.0, STRATEGY_COVER),
    ],
)
def test_choose_strategy_full(has_frontier, beta, d_f, want):
    assert choose_strategy(has_frontier, beta, d_f) == want
    assert choose_strategy(has_frontier, beta, d_f, mode="full") == want


@pytest.mark.parametrize("has_frontier, beta, d_f", [(True, 0.0, 1.0), (False, 5.0, 1.0), (False, 0.5, 1.0),
                                                     (False, math.inf, math.inf)])
def test_choose_strategy_single_strategy_modes(has_frontier, beta, d_f):
    assert choose_strategy(has_frontier, beta, d_f, mode="coverage") == STRATEGY_COVER
    assert choose_strategy(has_frontier, beta, d_f, mode="tracking") == STRATEGY_TRACK


# --------------------------------------------------------------------------- Eqs. (5)-(7)


def test_nusc_uniform_and_zero_phd():
    p_d, mu = 0.8, 2.0
    c_max, c_exp, u = nusc(np.full(30, 0.1), p_d, mu)
    assert c_exp == pytest.approx(p_d)
    assert c_max == pytest.approx(mu * p_d * 0.1)
    assert u == pytest.approx(c_max - c_exp)
    for w in (np.zeros(12), np.array([])):
        c_max, c_exp, u = nusc(w, p_d, mu)
        assert c_max == 0.0
        assert c_exp == pytest.approx(p_d)
        assert u == pytest.approx(-p_d)


def test_nusc_matches_eqs_5_to_7_and_scales_linearly_in_mu():
    rng = np.random.default_rng(3)
    w = rng.random(40) ** 3
    p_d = 0.7
    pd = np.full(w.shape, p_d)
    for mu in (0.2, 0.5, 1.0 / w.max()):  # below the cap mu * max(nu) <= 1
        c_max, c_exp, u = nusc(w, p_d, mu)
        assert c_max == pytest.approx(mu * np.max(pd * w))  # Eq. (5)
        assert c_exp == pytest.approx(np.sum(pd * w) / np.sum(w))  # Eq. (6)
        assert u == pytest.approx(c_max - c_exp)  # Eq. (7)
    a, e1, _ = nusc(w, p_d, 0.3)
    b, e2, _ = nusc(w, p_d, 0.75)
    assert b == pytest.approx(2.5 * a)
    assert e1 == e2


def test_nusc_is_normalised_above_the_nominal_maximum_density():
    """mu * max(nu) is capped at 1: a view denser than the nominal maximum is just full (U = 0)."""
    w = np.array([0.1, 3.0, 0.2])
    for mu in (1.0, 2.0, 10.0):
        c_max, c_exp, u = nusc(w, 0.8, mu)
        assert c_max == pytest.approx(0.8) and u == pytest.approx(0.0, abs=1e-12)


def test_nusc_u_in_minus_pd_to_zero_when_mu_max_nu_at_most_one():
    rng = np.random.default_rng(4)
    for _ in range(200):
        w = rng.random(int(rng.integers(1, 30))) * rng.uniform(0, 5)
        p_d = rng.uniform(0.05, 1.0)
        top = w.max()
        mu = rng.uniform(0.0, 1.0) / top if top > 0 else rng.uniform(0, 10)
        _, _, u = nusc(w, p_d, mu)
        assert -p_d - 1e-12 <= u <= 1e-12
    _, _, u = nusc(np.array([0.0, 0.5, 2.0]), 0.9, 0.5)  # mu * max = 1: U = 0
    assert u == pytest.approx(0.0, abs=1e-12)


def test_power_radius_of_the_built_in_partitions():
    from agents.config import RobotConfig
    from agents.partition import NuscPowerPartition, VoronoiPartition
    from agents.plugins import Sites

    sites = Sites(ids=np.arange(3), poses_m=np.zeros((3, 2)), nusc_U=np.array([-0.4, 0.3, 0.0]),
                  strategies=np.zeros(3, dtype=np.int64))
    cfg = RobotConfig(nusc_radius_scale_m=10.0)
    assert NuscPowerPartition(cfg).radii_m(sites) == pytest.approx([4.0, 3.0, 0.0])  # r_i = |U_i| * scale
    assert VoronoiPartition(cfg).radii_m(sites).tolist() == [0.0, 0.0, 0.0]


def test_frontier_goal_on_frontier_without_a_frontier_point_in_the_cell_is_cell_zero_as_argmax_gives():
    g = GridGeometry(1.0, (0.0, 0.0), (30, 30))
    own, fr = np.zeros((30, 30), bool), np.zeros((30, 30), bool)
    own[20, 20], fr[22, 20] = True, True  # (a frontier point outside the cell: not P_i's)
    np.testing.assert_array_equal(frontier_goal(own, fr, g, 1.0, on_frontier=True), [0.5, 0.5])
    np.testing.assert_array_equal(frontier_goal(own, fr, g, 1.0), [20.5, 20.5])
