"""Geodesic distances and paths against an independent plain-Python Dijkstra."""

from __future__ import annotations

import heapq
import math
import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.sparse.csgraph import dijkstra

from agents.geodesic import (
    _OFFSETS,
    FreeSpaceGraph,
    distances_from,
    next_waypoint,
    segment_box_free,
    shortest_path_m,
)
from protocol.errors import ConfigError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry

SQ2 = math.sqrt(2.0)


def path_length_m(polyline_m: np.ndarray) -> float:
    """Total length [m] of an ``(m, 2)`` polyline."""
    return float(np.linalg.norm(np.diff(np.asarray(polyline_m, dtype=float), axis=0), axis=1).sum())


# ---------------------------------------------------------------- oracle


def oracle_distances(states: np.ndarray, res: float, source: tuple[int, int]) -> np.ndarray:
    """Plain heapq Dijkstra on the 8-neighbour, no-corner-cutting graph; source = (iy, ix)."""
    ny, nx = states.shape

    def free(iy: int, ix: int) -> bool:
        return 0 <= iy < ny and 0 <= ix < nx and states[iy, ix] == FREE

    dist = np.full((ny, nx), np.inf)
    if not free(*source):
        return dist
    dist[source] = 0.0
    heap = [(0.0, source)]
    done = set()
    while heap:
        d, (iy, ix) = heapq.heappop(heap)
        if (iy, ix) in done:
            continue
        done.add((iy, ix))
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if (dy, dx) == (0, 0) or not free(iy + dy, ix + dx):
                    continue
                if dy and dx and not (free(iy + dy, ix) and free(iy, ix + dx)):
                    continue  # would cut a corner
                nd = d + (res * SQ2 if dy and dx else res)
                if nd < dist[iy + dy, ix + dx]:
                    dist[iy + dy, ix + dx] = nd
                    heapq.heappush(heap, (nd, (iy + dy, ix + dx)))
    return dist


def random_map(seed: int, ny: int, nx: int, density: float, door_wall: bool) -> np.ndarray:
    rng = np.random.default_rng(seed)
    states = np.where(rng.random((ny, nx)) < density, OCCUPIED, FREE).astype(np.int8)
    states[rng.random((ny, nx)) < density / 3] = UNKNOWN
    if door_wall and nx >= 3:
        x = int(rng.integers(1, nx - 1))
        states[:, x] = OCCUPIED
        states[int(rng.integers(0, ny)), x] = FREE  # a one-cell door
    return states


maps = st.builds(
    random_map,
    seed=st.integers(0, 2**32 - 1),
    ny=st.integers(1, 13),
    nx=st.integers(1, 13),
    density=st.floats(0.0, 0.45),
    door_wall=st.booleans(),
)
resolutions = st.sampled_from([1.0, 0.5, 0.05, 2.5])


def _geom(states: np.ndarray, res: float, origin=(-3.0, 7.5)) -> GridGeometry:
    return GridGeometry(res, origin, states.shape)


def _centre(g: GridGeometry, iy: int, ix: int) -> np.ndarray:
    return g.cell_to_world(np.array([ix, iy]))


# ---------------------------------------------------------------- graph


def test_open_3x3_graph_has_all_8_neighbour_edges_and_is_symmetric():
    g = GridGeometry(1.0, (0.0, 0.0), (3, 3))
    graph = FreeSpaceGraph(np.zeros((3, 3), np.int8), g)
    assert graph.n_nodes == 9
    assert graph.csr.nnz == 2 * (12 + 8)  # 12 axial + 8 diagonal undirected edges
    dense = graph.csr.toarray()
    np.testing.assert_array_equal(dense, dense.T)
    assert set(np.unique(graph.csr.data)) == {1.0, SQ2}
    assert graph.nodes_of_flat(graph.flat_of_node).tolist() == list(range(9))


@settings(max_examples=80, deadline=None)
@given(states=maps, res=resolutions, corners=st.tuples(*[st.floats(0.0, 1.0)] * 4))
def test_a_graph_has_exactly_the_edges_a_cell_by_cell_construction_gives_and_finds_its_nodes(states, res, corners):
    """CSR rows, columns, lengths and ``node_toward`` against a loop over the window's cells; the node,
    free-cell and box lookups against the whole grid's masks."""
    ny, nx = states.shape
    a, b, c, d = corners
    y0 = min(int(a * ny), ny - 1)
    x0 = min(int(c * nx), nx - 1)
    window = (y0, y0 + 1 + int(b * (ny - 1 - y0)), x0, x0 + 1 + int(d * (nx - 1 - x0)))
    g = _geom(states, res)
    graph = FreeSpaceGraph(states, g, window)
    wy0, wy1, wx0, wx1 = window

    def node(iy: int, ix: int) -> bool:
        return wy0 <= iy < wy1 and wx0 <= ix < wx1 and states[iy, ix] == FREE

    cells = [(iy, ix) for iy in range(ny) for ix in range(nx) if node(iy, ix)]
    index = {cell: i for i, cell in enumerate(cells)}
    offsets = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    rows, cols, lengths, toward = [], [], [], np.full((len(cells), 9), -1)
    for i, (iy, ix) in enumerate(cells):
        for k, (dy, dx) in enumerate(offsets):
            if node(iy + dy, ix + dx) and not (dy and dx and not (node(iy + dy, ix) and node(iy, ix + dx))):
                rows.append(i)
                cols.append(index[(iy + dy, ix + dx)])
                lengths.append(res * SQ2 if dy and dx else res)
                toward[i, k] = index[(iy + dy, ix + dx)]
    assert graph.flat_of_node.tolist() == [iy * nx + ix for iy, ix in cells]
    np.testing.assert_array_equal(graph.node_toward, toward)
    coo = graph.csr.tocoo()
    assert coo.row.tolist() == rows and coo.col.tolist() == cols
    np.testing.assert_array_equal(coo.data, np.array(lengths, dtype=float))
    mask = np.array([[node(iy, ix) for ix in range(nx)] for iy in range(ny)], dtype=bool).reshape(ny, nx)
    np.testing.assert_array_equal(graph.free, mask)
    expect = np.full(ny * nx, -1)
    expect[graph.flat_of_node] = np.arange(graph.n_nodes)
    np.testing.assert_array_equal(graph.nodes_of_flat(np.arange(ny * nx)), expect)
    ixy = np.array([[ix, iy] for iy in range(-1, ny + 1) for ix in range(-1, nx + 1)])
    on = (ixy[:, 0] >= 0) & (ixy[:, 0] < nx) & (ixy[:, 1] >= 0) & (ixy[:, 1] < ny)
    np.testing.assert_array_equal(graph.nodes_at(ixy), np.where(on, expect[np.where(on, ixy[:, 1] * nx + ixy[:, 0], 0)], -1))
    for iy0 in range(ny):
        for ix0 in range(nx):
            for iy1, ix1 in ((iy0 + 1, ix0 + 1), (ny, nx), (iy0 + 1, nx), (min(iy0 + 2, ny), min(ix0 + 3, nx))):
                assert graph.box_free(iy0, iy1, ix0, ix1) == bool(mask[iy0:iy1, ix0:ix1].all())


def test_diagonal_is_not_allowed_past_a_blocked_corner():
    g = GridGeometry(1.0, (0.0, 0.0), (2, 2))
    for blocker in (OCCUPIED, UNKNOWN):
        states = np.array([[FREE, blocker], [FREE, FREE]], np.int8)  # (iy=0, ix=1) blocked
        d = distances_from(FreeSpaceGraph(states, g), [_centre(g, 0, 0)])[0]
        assert d[1, 1] == 2.0  # around through (1, 0), not sqrt(2)
        assert d[0, 1] == np.inf
    states = np.array([[FREE, OCCUPIED], [OCCUPIED, FREE]], np.int8)
    d = distances_from(FreeSpaceGraph(states, g), [_centre(g, 0, 0)])[0]
    assert d[1, 1] == np.inf  # diagonal squeeze between two walls is closed


def test_graph_rejects_wrong_shape_and_is_read_only():
    g = GridGeometry(1.0, (0.0, 0.0), (3, 4))
    with pytest.raises(ConfigError):
        FreeSpaceGraph(np.zeros((4, 3), np.int8), g)
    graph = FreeSpaceGraph(np.zeros((3, 4), np.int8), g)
    with pytest.raises(ValueError):
        graph.free[0, 0] = False


# ---------------------------------------------------------------- distances


@settings(max_examples=120, deadline=None)
@given(states=maps, res=resolutions, data=st.data())
def test_distances_equal_plain_python_dijkstra(states, res, data):
    g = _geom(states, res)
    graph = FreeSpaceGraph(states, g)
    free_cells = np.argwhere(states == FREE)
    if len(free_cells) == 0:
        assert np.all(distances_from(graph, [[0.0, 0.0]]) == np.inf)
        return
    picks = data.draw(st.lists(st.integers(0, len(free_cells) - 1), min_size=1, max_size=3))
    cells = [tuple(int(v) for v in free_cells[p]) for p in picks]
    # Any point inside the cell, not only its centre, gives the same field.
    offsets = data.draw(st.lists(st.tuples(st.floats(0.01, 0.99), st.floats(0.01, 0.99)), min_size=3, max_size=3))
    pts = [np.asarray(g.origin_m) + (np.array([ix, iy]) + np.array(o)) * res for (iy, ix), o in zip(cells, offsets)]
    fields = distances_from(graph, np.array(pts))
    assert fields.shape == (len(cells), *states.shape)
    for f, c in zip(fields, cells):
        want = oracle_distances(states, res, c)
        np.testing.assert_array_equal(np.isinf(f), np.isinf(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(f[fin], want[fin], rtol=0, atol=1e-9)


def test_a_point_that_is_not_finite_is_rejected():
    g = GridGeometry(1.0, (0.0, 0.0), (1, 10))
    graph = FreeSpaceGraph(np.zeros((1, 10), np.int8), g)
    with pytest.raises(ConfigError):
        distances_from(graph, [[np.nan, 0.5]])


@pytest.mark.parametrize("res", [1.0, 0.25])
def test_open_space_axis_and_diagonal_lines_are_euclidean(res):
    n = 21
    g = GridGeometry(res, (2.0, -4.0), (n, n))
    graph = FreeSpaceGraph(np.zeros((n, n), np.int8), g)
    c = n // 2
    d = distances_from(graph, [_centre(g, c, c)])[0]
    centres = g.centres_m()
    euclid = np.linalg.norm(centres - _centre(g, c, c), axis=-1)
    iy, ix = np.indices((n, n))
    on_lines = (iy == c) | (ix == c) | (np.abs(iy - c) == np.abs(ix - c))
    np.testing.assert_allclose(d[on_lines], euclid[on_lines], rtol=0, atol=1e-9)
    # Elsewhere the 8-neighbour (octile) metric is longer, by at most 8.3 %.
    assert np.all(d >= euclid - 1e-9) and np.all(d <= euclid * 1.0824 + 1e-9)
    assert np.all(d[~on_lines] > euclid[~on_lines])


def test_wall_with_a_door_makes_the_distance_go_around():
    g = GridGeometry(1.0, (0.0, 0.0), (20, 20))
    states = np.zeros((20, 20), np.int8)
    states[:, 10] = OCCUPIED
    states[15, 10] = FREE  # door at (iy=15, ix=10)
    graph = FreeSpaceGraph(states, g)
    a, b = _centre(g, 5, 5), _centre(g, 5, 15)
    d = distances_from(graph, [a])[0][5, 15]
    # (5,5) -> (15,9): 4 diagonal + 6 axial steps; through the door axially
    # (no corner cutting): 2 steps; (15,11) -> (5,15): 4 diagonal + 6 axial.
    assert d == pytest.approx(8 * SQ2 + 14, abs=1e-9)
    assert d > np.linalg.norm(b - a) + 10


def test_snapping_of_points_outside_free_space():
    g = GridGeometry(1.0, (0.0, 0.0), (5, 5))
    states = np.full((5, 5), UNKNOWN, np.int8)
    states[2, 1:4] = FREE
    graph = FreeSpaceGraph(states, g)
    # In the free cell: itself. In unknown / occupied / off the grid: nearest free centre.
    nodes = graph.snap([[2.5, 2.5], [1.4, 0.2], [4.9, 2.6], [-10.0, 2.5], [100.0, 100.0]])
    cells = graph.geometry.unflat(graph.flat_of_node[nodes]).tolist()
    assert cells == [[2, 2], [1, 2], [3, 2], [1, 2], [3, 2]]
    # Equidistant from two free centres: the lower flat index wins.
    assert graph.geometry.unflat(graph.flat_of_node[graph.snap([[2.0, 0.5]])]).tolist() == [[1, 2]]
    f = distances_from(graph, [[1.4, 0.2]])[0]
    assert f[2, 1] == 0.0 and f[2, 3] == 2.0 and np.isinf(f[0, 0])
    assert graph.in_free([[2.5, 2.5], [0.5, 0.5], [-1.0, 2.5]]).tolist() == [True, False, False]


def test_empty_graph():
    g = GridGeometry(1.0, (0.0, 0.0), (3, 3))
    graph = FreeSpaceGraph(np.full((3, 3), OCCUPIED, np.int8), g)
    assert graph.n_nodes == 0
    assert graph.snap([[1.0, 1.0]]).tolist() == [-1]
    assert np.all(np.isinf(distances_from(graph, [[1.0, 1.0], [2.0, 2.0]])))
    assert distances_from(graph, np.zeros((0, 2))).shape == (0, 3, 3)
    assert shortest_path_m(graph, [1.0, 1.0], [2.0, 2.0]) is None
    np.testing.assert_array_equal(next_waypoint(graph, [1.0, 1.0], [2.0, 2.0], 1.0), [1.0, 1.0])


# ---------------------------------------------------------------- paths


def _segment_enters_box(a, b, lo, hi) -> bool:
    """Slab test: does segment a->b spend positive length inside the open box (lo, hi)?"""
    t0, t1 = 0.0, 1.0
    for k in range(2):
        d = b[k] - a[k]
        if d == 0.0:
            if not (lo[k] < a[k] < hi[k]):
                return False
            continue
        ta, tb = (lo[k] - a[k]) / d, (hi[k] - a[k]) / d
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
    return t1 - t0 > 1e-9


def _segment_in_free(states, g, a, b) -> bool:
    lo_xy, hi_xy = np.asarray(g.extent_m)[[0, 2]], np.asarray(g.extent_m)[[1, 3]]
    for p in (a, b):
        if np.any(p < lo_xy - 1e-12) or np.any(p > hi_xy + 1e-12):
            return False
    res, o = g.resolution_m, np.asarray(g.origin_m)
    for iy, ix in np.argwhere(states != FREE):
        lo = o + np.array([ix, iy]) * res
        if _segment_enters_box(a, b, lo, lo + res):
            return False
    return True


def _random_free_point(rng, states, g):
    cells = np.argwhere(states == FREE)
    iy, ix = cells[rng.integers(len(cells))]
    return np.asarray(g.origin_m) + (np.array([ix, iy]) + rng.uniform(0.02, 0.98, 2)) * g.resolution_m


@settings(max_examples=80, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1), step=st.sampled_from([0.3, 1.0, 2.0, 3.7, 50.0]))
def test_next_waypoint_walk_reaches_the_goal_in_straight_free_moves(states, seed, step):
    if not np.any(states == FREE):
        return
    rng = np.random.default_rng(seed)
    g = _geom(states, 1.0)
    graph = FreeSpaceGraph(states, g)
    start, goal = _random_free_point(rng, states, g), _random_free_point(rng, states, g)
    reachable = shortest_path_m(graph, start, goal) is not None
    want = oracle_distances(states, 1.0, tuple(g.world_to_cell(start)[::-1]))
    assert reachable == bool(np.isfinite(want[tuple(g.world_to_cell(goal)[::-1])]))
    pos = start.copy()
    for _ in range(10 * states.size + 10):
        nxt = next_waypoint(graph, pos, goal, step)
        assert np.linalg.norm(nxt - pos) <= step + 1e-9
        assert _segment_in_free(states, g, pos, nxt)
        if not reachable:
            np.testing.assert_array_equal(nxt, start)  # stays put
            return
        if np.array_equal(nxt, goal):
            return
        pos = nxt
    pytest.fail("did not reach the goal")


@settings(max_examples=60, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1))
def test_shortest_path_is_a_chain_of_adjacent_free_cells_of_geodesic_length(states, seed):
    if not np.any(states == FREE):
        return
    rng = np.random.default_rng(seed)
    g = _geom(states, 0.5)
    graph = FreeSpaceGraph(states, g)
    cells = np.argwhere(states == FREE)
    (ay, ax), (by, bx) = cells[rng.integers(len(cells))], cells[rng.integers(len(cells))]
    a, b = _centre(g, ay, ax), _centre(g, by, bx)
    want = oracle_distances(states, 0.5, (int(ay), int(ax)))[by, bx]
    field = distances_from(graph, [a])[0]
    for poly in (shortest_path_m(graph, a, b), shortest_path_m(graph, a, b, dist_from_start_m=field)):
        if not np.isfinite(want):
            assert poly is None
            continue
        assert path_length_m(poly) == pytest.approx(want, abs=1e-9)
        np.testing.assert_array_equal(poly[0], a)
        np.testing.assert_array_equal(poly[-1], b)
        ixy = g.world_to_cell(poly)
        assert np.all(states[ixy[:, 1], ixy[:, 0]] == FREE)
        steps = np.diff(ixy, axis=0)
        assert np.all(np.abs(steps).max(axis=1) == 1)  # 8-adjacent, no repeats
        for (x0, y0), (sx, sy) in zip(ixy[:-1], steps):
            if sx and sy:
                assert states[y0, x0 + sx] == FREE and states[y0 + sy, x0] == FREE


def test_next_waypoint_returns_goal_when_close_and_caps_the_step_otherwise():
    g = GridGeometry(1.0, (0.0, 0.0), (10, 10))
    graph = FreeSpaceGraph(np.zeros((10, 10), np.int8), g)
    start, goal = np.array([2.3, 2.6]), np.array([3.9, 3.1])
    np.testing.assert_array_equal(next_waypoint(graph, start, goal, 2.0), goal)
    w = next_waypoint(graph, np.array([2.3, 2.5]), np.array([8.5, 2.5]), 2.0)
    np.testing.assert_allclose(w, [4.3, 2.5], atol=1e-12)  # along a cell row: a full step
    # Goal in an unknown cell: ends at the centre of the free cell it snaps to.
    states = np.zeros((10, 10), np.int8)
    states[:, 9] = UNKNOWN
    graph = FreeSpaceGraph(states, g)
    np.testing.assert_array_equal(next_waypoint(graph, [7.5, 4.5], [9.5, 4.5], 5.0), [8.5, 4.5])
    with pytest.raises(ConfigError):
        next_waypoint(graph, start, goal, 0.0)


def test_next_waypoint_goes_around_a_wall_through_the_door():
    g = GridGeometry(1.0, (0.0, 0.0), (20, 20))
    states = np.zeros((20, 20), np.int8)
    states[:, 10] = OCCUPIED
    states[15, 10] = FREE
    graph = FreeSpaceGraph(states, g)
    pos, goal = np.array([5.5, 5.5]), np.array([15.2, 5.7])
    visited = [pos]
    for _ in range(100):
        nxt = next_waypoint(graph, pos, goal, 2.0)
        assert _segment_in_free(states, g, pos, nxt)
        assert np.linalg.norm(nxt - pos) <= 2.0 + 1e-9
        pos = nxt
        visited.append(pos)
        if np.array_equal(pos, goal):
            break
    assert np.array_equal(pos, goal)
    crossings = []
    for a, b in zip(visited[:-1], visited[1:]):  # where the walk crosses the wall line x = 10
        if (a[0] - 10.0) * (b[0] - 10.0) < 0:
            crossings.append(a[1] + (b[1] - a[1]) * (10.0 - a[0]) / (b[0] - a[0]))
    assert len(crossings) == 1 and 15.0 <= crossings[0] <= 16.0  # once, through the door
    assert len(visited) - 1 <= math.ceil((8 * SQ2 + 14 + 2) / 2.0) + 3


def test_dist_from_start_must_belong_to_start():
    g = GridGeometry(1.0, (0.0, 0.0), (5, 5))
    graph = FreeSpaceGraph(np.zeros((5, 5), np.int8), g)
    wrong = distances_from(graph, [[4.5, 4.5]])[0]
    with pytest.raises(ConfigError):
        shortest_path_m(graph, [0.5, 0.5], [3.5, 0.5], dist_from_start_m=wrong)
    with pytest.raises(ConfigError):
        shortest_path_m(graph, [0.5, 0.5], [3.5, 0.5], dist_from_start_m=np.zeros((4, 4)))


def test_segment_box_free():
    g = GridGeometry(1.0, (0.0, 0.0), (3, 3))
    states = np.zeros((3, 3), np.int8)
    states[1, 1] = OCCUPIED
    graph = FreeSpaceGraph(states, g)
    assert segment_box_free(graph, np.array([0.5, 0.5]), np.array([0.5, 2.5]))
    assert not segment_box_free(graph, np.array([0.5, 0.5]), np.array([2.5, 2.5]))
    assert not segment_box_free(graph, np.array([0.5, 0.5]), np.array([3.5, 0.5]))  # off the grid


def test_a_stale_distance_field_only_costs_time():
    g = GridGeometry(1.0, (0.0, 0.0), (10, 10))
    states = np.zeros((10, 10), np.int8)
    graph_then = FreeSpaceGraph(states, g)
    states[:9, 5] = OCCUPIED  # a wall appeared; its end is at iy = 9
    graph_now = FreeSpaceGraph(states, g)
    stale = distances_from(graph_then, [[1.5, 1.5]])[0]
    poly = shortest_path_m(graph_now, [1.5, 1.5], [8.5, 1.5], dist_from_start_m=stale)
    assert poly is not None
    assert path_length_m(poly) == pytest.approx(distances_from(graph_now, [[1.5, 1.5]])[0][1, 8], abs=1e-9)


# ---------------------------------------------------------------- shared fields


@settings(max_examples=40, deadline=None)
@given(states=maps, data=st.data())
def test_digest_names_the_free_space_and_a_field_rebuilt_from_a_tree_is_the_computed_one(states, data):
    res = data.draw(resolutions)
    g = _geom(states, res)
    a, b = FreeSpaceGraph(states, g), FreeSpaceGraph(states.copy(), g)
    assert a.digest == b.digest and 0 <= a.digest < 2**63
    if a.n_nodes == 0:
        return
    node = data.draw(st.integers(0, a.n_nodes - 1))
    field = a.fields(np.array([node]))[0]
    tree = a.tree_code(node)
    assert b.adopt_tree(node, tree)
    np.testing.assert_array_equal(b.fields(np.array([node]))[0], field)  # bit for bit, inf included
    free_iy, free_ix = np.unravel_index(a.flat_of_node[node], states.shape)
    np.testing.assert_array_equal(a.to_field(field), oracle_distances(states, res, (free_iy, free_ix)))
    # The adopted field has no tree: asking for the path computes one, with the same distances.
    d, pred = b.trees(np.array([node]))
    np.testing.assert_array_equal(d[0], field)
    assert pred[0][node] < 0
    changed = states.copy()
    changed.reshape(-1)[a.flat_of_node[node]] = OCCUPIED  # one free cell less: another graph
    assert FreeSpaceGraph(changed, g).digest != a.digest


def test_a_tree_is_a_few_hundred_bytes_on_the_paper_map_and_rebuilds_its_field_exactly():
    from world.building import paper_map

    grid = paper_map(1.0)
    a, b = FreeSpaceGraph(grid.cells, grid.geometry), FreeSpaceGraph(grid.cells, grid.geometry)
    for node in (0, 1234, 4000, a.n_nodes - 1):
        tree = a.tree_code(node)
        assert len(tree) < 1000 < 8 * a.n_nodes, len(tree)
        assert b.adopt_tree(node, tree)
        np.testing.assert_array_equal(b.fields(np.array([node]))[0], a.fields(np.array([node]))[0])


def _codes(graph: FreeSpaceGraph, node: int) -> np.ndarray:
    return np.frombuffer(zlib.decompress(graph.tree_code(node)), dtype=np.uint8).copy()


def test_adopt_tree_rejects_what_cannot_be_a_tree_of_this_graph():
    states = np.zeros((4, 5), np.int8)
    states[1, 2] = OCCUPIED
    g = GridGeometry(1.0, (0.0, 0.0), states.shape)
    graph, ref = FreeSpaceGraph(states, g), FreeSpaceGraph(states, g)
    good = _codes(ref, 3)  # (the graph under test keeps no field yet)
    n = graph.n_nodes

    def with_code(node_flat: int, code: int) -> bytes:
        c = good.copy()
        c[graph.nodes_of_flat(node_flat)] = code
        return zlib.compress(c.tobytes())

    left, right, down_right = 3, 4, 7  # indices in geodesic._OFFSETS: (0,-1), (0,1), (1,1)
    cycle = good.copy()
    a, b = graph.nodes_of_flat([2 * 5 + 0, 2 * 5 + 1])  # (iy 2, ix 0) and (iy 2, ix 1)
    cycle[a], cycle[b] = right, left  # each the other's predecessor
    # A node that is some node's predecessor loses its own: that branch ends at a root that is not 3.
    orphan = good.copy()
    v = int(np.argmax(ref.fields(np.array([3]))[0]))  # the farthest node, whose predecessor is not 3
    dy, dx = _OFFSETS[good[v]]
    orphan[graph.nodes_of_flat(graph.flat_of_node[v] + dy * 5 + dx)] = 8
    bad = {
        "node out of range": (n, zlib.compress(good.tobytes())),
        "negative node": (-1, zlib.compress(good.tobytes())),
        "not zlib": (3, b"garbage"),
        "one code short": (3, zlib.compress(good[:-1].tobytes())),
        "one code too many": (3, zlib.compress(np.r_[good, 8].astype(np.uint8).tobytes())),
        "a code above 8": (3, zlib.compress(np.where(np.arange(n) == 5, 9, good).astype(np.uint8).tobytes())),
        "the node has a predecessor": (3, with_code(3, left)),
        "a predecessor off the grid": (3, with_code(0, left)),
        "a predecessor on a wall": (3, with_code(1 * 5 + 1, right)),
        "a diagonal past a wall's corner": (3, with_code(1 * 5 + 1, down_right)),
        "a cycle": (3, zlib.compress(cycle.tobytes())),
        "a branch that does not reach the node": (3, zlib.compress(orphan.tobytes())),
        "a zlib bomb": (3, zlib.compress(bytes(10_000_000))),
    }
    for reason, (node, tree) in bad.items():
        assert not graph.adopt_tree(node, tree), reason
        assert node not in graph._trees, reason
    assert graph.adopt_tree(3, zlib.compress(good.tobytes()))
    assert not graph._trees[3][0].flags.writeable  # kept read-only, as a computed field


def test_a_peer_s_tree_is_taken_on_its_word_but_what_a_robot_sends_on_is_its_own():
    states = np.zeros((6, 7), np.int8)
    g = GridGeometry(1.0, (0.0, 0.0), states.shape)
    graph = FreeSpaceGraph(states, g)
    true = FreeSpaceGraph(states, g).fields(np.array([2]))[0]
    # A tree of this graph that is not a shortest-path tree: along the source's row, then straight up.
    codes = np.full(graph.n_nodes, 8, np.uint8)
    src_iy, src_ix = divmod(int(graph.flat_of_node[2]), 7)
    for v in range(graph.n_nodes):
        iy, ix = divmod(int(graph.flat_of_node[v]), 7)
        if iy > src_iy:
            codes[v] = 1  # (-1, 0): the predecessor is the cell below
        elif ix != src_ix:
            codes[v] = 3 if ix > src_ix else 4  # toward the source along its row
    assert graph.adopt_tree(2, zlib.compress(codes.tobytes())) and graph.has_field(2)
    fake = graph.fields(np.array([2]))[0]
    assert (fake >= true).all() and (fake > true).any()  # taken on the peer's word...
    assert zlib.decompress(graph.tree_code(2)) == zlib.decompress(FreeSpaceGraph(states, g).tree_code(2))
    np.testing.assert_array_equal(graph.fields(np.array([2]))[0], true)  # ...but what it sends on is its own
    assert FreeSpaceGraph(states, GridGeometry(0.5, (0.0, 0.0), states.shape)).digest != graph.digest


def test_adopt_rejects_what_cannot_be_a_field_from_that_node():
    g = GridGeometry(1.0, (0.0, 0.0), (4, 5))
    graph = FreeSpaceGraph(np.zeros((4, 5), np.int8), g)
    good = FreeSpaceGraph(np.zeros((4, 5), np.int8), g).own_field(3)
    bad = {
        "node out of range": (graph.n_nodes, good),
        "negative node": (-1, good),
        "too short": (3, good[:-1]),
        "float32": (3, good.astype(np.float32)),
        "not 0 at the node": (4, good),
        "NaN": (3, np.where(np.arange(good.size) == 7, np.nan, good)),
        "negative": (3, np.where(np.arange(good.size) == 7, -1.0, good)),
    }
    for reason, (node, field) in bad.items():
        assert not graph.adopt(node, field), reason
        assert node not in graph._trees, reason
    writable = good.copy()
    assert graph.adopt(3, writable)
    writable[0] = 99.0  # the graph kept its own read-only copy
    assert graph.own_field(3)[0] == good[0] and not graph.own_field(3).flags.writeable


def test_a_full_field_is_taken_on_its_word_but_what_a_robot_sends_on_is_its_own():
    states = np.zeros((6, 7), np.int8)
    g = GridGeometry(1.0, (0.0, 0.0), states.shape)
    graph = FreeSpaceGraph(states, g)
    true = FreeSpaceGraph(states, g).own_field(2)
    fake = true * 2.0  # passes adopt's checks (0 at the node, >= 0) but is not this graph's field
    assert graph.adopt(2, fake) and graph.has_field(2)
    np.testing.assert_array_equal(graph.fields(np.array([2]))[0], fake)  # taken on the peer's word...
    np.testing.assert_array_equal(graph.own_field(2), true)  # ...but what it sends on is its own
    assert FreeSpaceGraph(states, GridGeometry(0.5, (0.0, 0.0), states.shape)).digest != graph.digest


def test_a_graph_cache_shares_a_graph_between_equal_free_masks_only():
    import gc

    from agents.geodesic import GraphCache
    states = np.full((6, 7), FREE, dtype=np.int8)
    states[2, 1:6] = OCCUPIED
    g = _geom(states, 0.5)
    cache = GraphCache()
    a = cache.graph(states, g)
    other = states.copy()
    other[0, 0] = UNKNOWN
    b = cache.graph(other, g)
    assert cache.graph(states.copy(), g) is a and b is not a and cache.graph(other, g) is b
    assert a.digest == FreeSpaceGraph(states, g).digest and b.digest != a.digest
    np.testing.assert_array_equal(a.fields(np.array([0]))[0], FreeSpaceGraph(states, g).fields(np.array([0]))[0])
    coarser = GridGeometry(1.0, g.origin_m, g.shape)
    assert cache.graph(states, coarser) is not a  # the same cells at another resolution: another graph
    del a, b
    gc.collect()
    assert len(cache._graphs) == 0  # held weakly: a graph no robot uses is gone
    with pytest.raises(ConfigError):
        cache.graph(states[:5], g)


def test_a_graph_cache_copies_empty():
    import copy
    import pickle

    from agents.geodesic import GraphCache
    states = np.full((3, 3), FREE, dtype=np.int8)
    cache = GraphCache()
    kept = cache.graph(states, _geom(states, 1.0))
    for twin in (pickle.loads(pickle.dumps(cache)), copy.deepcopy(cache)):
        assert isinstance(twin, GraphCache) and len(twin._graphs) == 0
        assert twin.graph(states, kept.geometry) is not kept


# ---------------------------------------------------------------- searches with a limit (a cell horizon)


@settings(max_examples=60, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1), limit_m=st.floats(0.0, 15.0))
def test_a_limited_search_is_exact_to_its_limit_and_its_paths_are_the_whole_searchs(states, seed, limit_m):
    if not np.any(states == FREE):
        return
    rng = np.random.default_rng(seed)
    g = _geom(states, 1.0)
    graph = FreeSpaceGraph(states, g)
    a, b = _random_free_point(rng, states, g), _random_free_point(rng, states, g)
    s = int(graph.snap(a)[0])
    whole = graph.fields(np.array([s]))[0]
    near, pred = graph.limited_tree(s, limit_m)
    within = whole <= limit_m
    np.testing.assert_array_equal(near[within], whole[within])
    assert np.isinf(near[~within]).all() and (pred[~within] < 0).all()
    np.testing.assert_array_equal(graph.limited_fields(np.array([s, s]), np.array([limit_m, limit_m])),
                                  np.stack([near, near]))
    # Several sources with limits of their own (searched together to the largest): each row is its own
    # source's search to its own limit, bit for bit.
    sources = np.array([int(graph.snap(_random_free_point(rng, states, g))[0]) for _ in range(4)])
    limits = rng.uniform(0.0, 15.0, 4)
    together = graph.limited_fields(sources, limits)
    for row, (src, lim) in enumerate(zip(sources.tolist(), limits.tolist())):
        np.testing.assert_array_equal(together[row], dijkstra(graph.csr, directed=True, indices=src, limit=lim))
    path = shortest_path_m(graph, a, b, limit_m=limit_m)
    t = int(graph.snap(b)[0])
    if whole[t] <= limit_m:
        full = shortest_path_m(graph, a, b)
        np.testing.assert_array_equal(path, full)
    else:
        assert path is None


def test_a_windowed_graph_is_the_whole_graph_restricted_to_the_window():
    from agents.geodesic import widened, window_around, window_holds

    rng = np.random.default_rng(7)
    states = np.where(rng.random((30, 40)) < 0.25, OCCUPIED, FREE).astype(np.int8)
    g = GridGeometry(0.5, (-3.0, 2.0), states.shape)
    whole = FreeSpaceGraph(states, g)
    part = FreeSpaceGraph(states, g, (5, 21, 9, 33))
    assert part.window == (5, 21, 9, 33)
    inside = np.zeros(states.shape, bool)
    inside[5:21, 9:33] = True
    np.testing.assert_array_equal(part.free, (states == FREE) & inside)
    np.testing.assert_array_equal(part.flat_of_node, np.flatnonzero(part.free))
    # the edges among the window's nodes, and no others
    keep = whole.nodes_of_flat(part.flat_of_node)
    sub = whole.csr[keep][:, keep]
    assert (sub != part.csr).nnz == 0
    assert part.digest == FreeSpaceGraph(np.where(inside, states, OCCUPIED), g).digest
    assert part.touches(np.array([5 * 40 + 9])) and not part.touches(np.array([4 * 40 + 9, 21 * 40 + 20, 6 * 40 + 8]))
    for bad in ((0, 0, 0, 5), (-1, 4, 0, 5), (0, 31, 0, 5), (3, 2, 0, 5)):
        with pytest.raises(ConfigError, match="window"):
            FreeSpaceGraph(states, g, bad)
    # window_around: every cell whose centre is within reach; widened keeps it and rounds to blocks
    centres, reach = np.array([[2.2, 9.9], [8.0, 4.1]]), np.array([2.4, 1.0])
    w = window_around(centres, reach, g)
    cell_centres = g.centres_m().reshape(-1, 2)
    within = np.zeros(states.size, bool)
    for c, r in zip(centres, reach):
        within |= np.hypot(*(cell_centres - c).T) <= r
    iy, ix = np.divmod(np.flatnonzero(within), g.nx)
    assert w[0] <= iy.min() and iy.max() < w[1] and w[2] <= ix.min() and ix.max() < w[3]
    wide = widened(w, g)
    assert window_holds(wide, w, g) and not window_holds(w, None, g) and window_holds((0, 30, 0, 40), None, g)
    assert all(v % 16 == 0 or v in (30, 40) for v in wide)


def test_a_goal_whose_nearest_free_cell_is_outside_the_window_is_not_snapped_inside_it():
    # A plug-in planner may give a goal far from the robot's cell: its nearest known free cell (where the
    # whole map's graph snaps it) can lie outside a horizon window, and the core then paths on the whole map.
    from agents.geodesic import snap_window, window_holds
    from agents.partition import horizon_window

    states = np.full((10, 100), UNKNOWN, dtype=np.int8)
    states[:, :8] = FREE
    states[:, 60:] = FREE
    g = GridGeometry(1.0, (0.0, 0.0), states.shape)
    pose, goal = np.array([5.5, 5.5]), np.array([70.5, 5.5])
    part = FreeSpaceGraph(states, g, horizon_window(states, g, pose[None], np.zeros(1), 4.0))
    whole = FreeSpaceGraph(states, g)
    assert not window_holds(part.window, snap_window(states, g, goal), g)
    assert window_holds(part.window, snap_window(states, g, np.array([6.2, 3.0])), g)
    field = whole.to_field(whole.limited_tree(int(whole.snap(pose[None])[0]), 4.0)[0])
    np.testing.assert_array_equal(next_waypoint(whole, pose, goal, 1.0, field, 4.0), pose)  # unreachable: stay
    assert snap_window(np.full((3, 3), UNKNOWN, np.int8), GridGeometry(1.0, (0.0, 0.0), (3, 3)), goal) is None
