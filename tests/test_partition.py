"""Geodesic power diagram (paper Eq. (8)) against brute force and hand-made grids."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agents.geodesic import FreeSpaceGraph, distances_from
from agents.partition import DEFAULT_TIE_TOL_M2, adjacent_pairs, power_cells, power_diagram
from protocol.errors import ConfigError
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry

# max over directions of (octile / Euclidean) = sqrt(4 - 2*sqrt(2)) ~ 1.0824, at 22.5 degrees
OCTILE_OVER_EUCLID = math.sqrt(4.0 - 2.0 * math.sqrt(2.0))


def random_map(seed: int, ny: int, nx: int, density: float, door_wall: bool) -> np.ndarray:
    rng = np.random.default_rng(seed)
    states = np.where(rng.random((ny, nx)) < density, OCCUPIED, FREE).astype(np.int8)
    states[rng.random((ny, nx)) < density / 3] = UNKNOWN
    if door_wall and nx >= 3:
        x = int(rng.integers(1, nx - 1))
        states[:, x] = OCCUPIED
        states[int(rng.integers(0, ny)), x] = FREE
    return states


maps = st.builds(
    random_map,
    seed=st.integers(0, 2**32 - 1),
    ny=st.integers(1, 14),
    nx=st.integers(1, 14),
    density=st.floats(0.0, 0.45),
    door_wall=st.booleans(),
)


def _setup(states, seed, k_max=5, radius_max=4.0, res=1.0):
    """Graph, k generator points in random free cells, radii [m], distinct random ids."""
    rng = np.random.default_rng(seed)
    g = GridGeometry(res, (1.0, -2.0), states.shape)
    graph = FreeSpaceGraph(states, g)
    cells = np.argwhere(states == FREE)
    k = int(rng.integers(1, k_max + 1))
    picks = cells[rng.integers(len(cells), size=k)]  # repeats allowed: co-located robots
    pts = np.asarray(g.origin_m) + (picks[:, ::-1] + rng.uniform(0.05, 0.95, (k, 2))) * res
    radii = rng.uniform(0.0, radius_max, k) * rng.choice([-1.0, 1.0], k)
    ids = rng.choice(100, size=k, replace=False)
    return graph, pts, radii, ids


def brute_owner(dist, radii, ids, free):
    """Per-cell loop: the set of acceptable owners (near-ties within the tolerance) and the exact one."""
    k, ny, nx = dist.shape
    exact = np.full((ny, nx), -1)
    accept = {}
    for iy in range(ny):
        for ix in range(nx):
            if not free[iy, ix]:
                continue
            powers = [
                (dist[j, iy, ix] ** 2 - radii[j] ** 2, int(ids[j])) for j in range(k) if np.isfinite(dist[j, iy, ix])
            ]
            if not powers:
                continue
            p_min = min(p for p, _ in powers)
            exact[iy, ix] = min(i for p, i in powers if p == p_min)
            accept[iy, ix] = {i for p, i in powers if p <= p_min + 2 * DEFAULT_TIE_TOL_M2}
    return exact, accept


# ---------------------------------------------------------------- power_cells


@settings(max_examples=120, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1))
def test_power_cells_match_brute_force_and_cover_reachable_free_space(states, seed):
    if not np.any(states == FREE):
        return
    graph, pts, radii, ids = _setup(states, seed)
    dist = distances_from(graph, pts)
    owner = power_cells(dist, radii, graph.free, ids)
    reachable = graph.free & np.isfinite(dist).any(axis=0)
    np.testing.assert_array_equal(owner >= 0, reachable)  # exactly one owner where reachable
    assert np.all(owner[~reachable] == -1)
    assert set(np.unique(owner[reachable]).tolist()) <= set(ids.tolist())
    exact, accept = brute_owner(dist, radii, ids, graph.free)
    for (iy, ix), ok in accept.items():
        assert owner[iy, ix] in ok
        if len(ok) == 1:
            assert owner[iy, ix] == exact[iy, ix]


@settings(max_examples=80, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1))
def test_equal_radii_give_the_geodesic_voronoi_diagram(states, seed):
    if not np.any(states == FREE):
        return
    graph, pts, _, ids = _setup(states, seed)
    dist = distances_from(graph, pts)
    r = np.full(len(ids), 2.5)
    owner = power_cells(dist, r, graph.free, ids)
    reach = graph.free & np.isfinite(dist).any(axis=0)
    nearest = ids[np.argmin(dist, axis=0)]
    srt = np.sort(dist, axis=0)
    with np.errstate(invalid="ignore"):  # inf - inf off the reachable set
        clear = reach & ((srt[1] - srt[0] > 1e-6) if len(ids) > 1 else True)
    np.testing.assert_array_equal(owner[clear], nearest[clear])
    d_min = srt[0]
    for iy, ix in np.argwhere(reach & ~clear):  # ties: one of the nearest
        assert dist[list(ids).index(owner[iy, ix]), iy, ix] <= d_min[iy, ix] + 1e-6


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(2, 6), res=st.sampled_from([1.0, 0.5]))
def test_open_space_equal_radii_match_euclidean_voronoi_away_from_ties(seed, k, res):
    rng = np.random.default_rng(seed)
    ny, nx = 24, 30
    g = GridGeometry(res, (0.0, 0.0), (ny, nx))
    graph = FreeSpaceGraph(np.zeros((ny, nx), np.int8), g)
    cells = rng.choice(ny * nx, size=k, replace=False)
    pts = g.cell_to_world(g.unflat(cells))  # generators at cell centres
    ids = rng.permutation(k) + 10
    owner = power_cells(distances_from(graph, pts), np.ones(k), graph.free, ids)
    euclid = np.linalg.norm(g.centres_m()[None] - pts[:, None, None, :], axis=-1)
    srt = np.sort(euclid, axis=0)
    # The 8-neighbour metric is between 1 and 1.0824 times Euclidean, so where
    # the runner-up is more than 1.0824 times farther the winner must agree.
    clear = srt[1] > srt[0] * OCTILE_OVER_EUCLID + 1e-9
    assert clear.sum() >= k  # at least the generators' own cells
    np.testing.assert_array_equal(owner[clear], ids[np.argmin(euclid, axis=0)][clear])


@settings(max_examples=60, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1), grow=st.floats(0.1, 10.0))
def test_larger_radius_grows_the_cell(states, seed, grow):
    if not np.any(states == FREE):
        return
    graph, pts, radii, ids = _setup(states, seed)
    dist = distances_from(graph, pts)
    j = int(np.random.default_rng(seed).integers(len(ids)))
    before = power_cells(dist, radii, graph.free, ids) == ids[j]
    bigger = radii.copy()
    bigger[j] = abs(bigger[j]) + grow
    after = power_cells(dist, bigger, graph.free, ids)
    assert np.all(after[before] == ids[j])  # superset
    others = np.ones(len(ids), bool)
    others[j] = False
    for i in np.flatnonzero(others):  # everyone else's cell can only shrink
        assert np.all(power_cells(dist, radii, graph.free, ids)[after == ids[i]] == ids[i])


def test_a_large_radius_takes_space_from_a_neighbour():
    g = GridGeometry(1.0, (0.0, 0.0), (1, 21))
    graph = FreeSpaceGraph(np.zeros((1, 21), np.int8), g)
    pts = np.array([[0.5, 0.5], [20.5, 0.5]])
    dist = distances_from(graph, pts)
    equal = power_cells(dist, [0.0, 0.0], graph.free, [1, 2])
    assert (equal == 1).sum() == 11 and (equal == 2).sum() == 10  # middle cell: tie to id 1
    # d0^2 - 10^2 <= d1^2 with d0 + d1 = 20  <=>  d0 <= 12.5
    weighted = power_cells(dist, [10.0, 0.0], graph.free, [1, 2])
    assert (weighted == 1).sum() == 13


@settings(max_examples=60, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1))
def test_generator_order_does_not_matter(states, seed):
    if not np.any(states == FREE):
        return
    graph, pts, radii, ids = _setup(states, seed)
    dist = distances_from(graph, pts)
    ref = power_cells(dist, radii, graph.free, ids)
    perm = np.random.default_rng(seed + 1).permutation(len(ids))
    np.testing.assert_array_equal(power_cells(dist[perm], radii[perm], graph.free, ids[perm]), ref)
    # Two robots at the same place with the same radius: the lower id owns everything of theirs.
    twin = power_cells(np.concatenate([dist, dist[:1]]), np.append(radii, radii[0]), graph.free, np.append(ids, 1000))
    np.testing.assert_array_equal(twin, ref)


def test_exact_ties_go_to_the_lowest_robot_id_in_any_order():
    g = GridGeometry(1.0, (0.0, 0.0), (3, 5))
    graph = FreeSpaceGraph(np.zeros((3, 5), np.int8), g)
    pts = np.array([[0.5, 1.5], [4.5, 1.5]])
    dist = distances_from(graph, pts)
    for order in ([0, 1], [1, 0]):
        owner = power_cells(dist[order], np.array([1.0, 1.0])[order], graph.free, np.array([7, 3])[order])
        assert owner[:, 2].tolist() == [3, 3, 3]  # the middle column is equidistant
        assert owner[:, :2].tolist() == [[7, 7]] * 3 and owner[:, 3:].tolist() == [[3, 3]] * 3
    # Without ids, the array position is the id.
    assert power_cells(dist, [1.0, 1.0], graph.free)[1, 2] == 0
    # With no tolerance the comparison is exact; this tie is exact in floating point too.
    assert power_cells(dist, [1.0, 1.0], graph.free, [7, 3], tie_tol_m2=0.0)[1, 2] == 3


def test_unreachable_and_non_free_cells_have_no_owner():
    g = GridGeometry(1.0, (0.0, 0.0), (1, 7))
    states = np.array([[FREE, FREE, OCCUPIED, FREE, UNKNOWN, FREE, FREE]], np.int8)
    graph = FreeSpaceGraph(states, g)
    dist = distances_from(graph, [[0.5, 0.5]])
    assert power_cells(dist, [0.0], graph.free, [4]).tolist() == [[4, 4, -1, -1, -1, -1, -1]]
    # free_mask is applied on top of the fields
    mask = graph.free.copy()
    mask[0, 1] = False
    assert power_cells(dist, [0.0], mask, [4]).tolist() == [[4, -1, -1, -1, -1, -1, -1]]
    assert power_cells(np.zeros((0, 1, 7)), [], graph.free).tolist() == [[-1] * 7]


def test_validation():
    d = np.zeros((2, 3, 3))
    free = np.ones((3, 3), bool)
    with pytest.raises(ConfigError):
        power_cells(d, [1.0], free)
    with pytest.raises(ConfigError):
        power_cells(d, [1.0, np.inf], free)
    with pytest.raises(ConfigError):
        power_cells(d, [1.0, 1.0], free, ids=[3, 3])
    with pytest.raises(ConfigError):
        power_cells(d, [1.0, 1.0], free, ids=[-1, 3])
    with pytest.raises(ConfigError):
        power_cells(d, [1.0, 1.0], free, ids=[0.5, 3.0])
    with pytest.raises(ConfigError):
        power_cells(d, [1.0, 1.0], np.ones((2, 3), bool))
    with pytest.raises(ConfigError):
        power_cells(d[0], [1.0], free)
    with pytest.raises(ConfigError):
        power_cells(d, [1.0, 1.0], free, tie_tol_m2=-1.0)


# ---------------------------------------------------------------- adjacency


def test_adjacent_pairs_use_shared_edges_only():
    owner = np.array(
        [
            [1, 1, -1, 3],
            [1, 1, 2, -1],
            [-1, -1, 2, 4],
            [5, -1, -1, 4],
        ]
    )
    pairs = adjacent_pairs(owner)
    assert pairs == {(1, 2), (2, 1), (2, 4), (4, 2)}  # 3 touches 2 only at a corner; -1 is nobody
    assert all(isinstance(v, int) for pair in pairs for v in pair)


def test_cells_touching_only_at_a_corner_are_not_adjacent():
    diag = np.array([[2, 1, 2], [1, 1, 1], [2, 1, 2]])
    assert adjacent_pairs(diag) == {(1, 2), (2, 1)}  # through the edge cells, not the centre
    assert adjacent_pairs(np.array([[1, 2], [2, 1]])) == {(1, 2), (2, 1)}
    assert adjacent_pairs(np.array([[1, -1], [-1, 2]])) == set()


# ---------------------------------------------------------------- wrapper


@settings(max_examples=30, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1))
def test_power_diagram_is_the_composition(states, seed):
    if not np.any(states == FREE):
        return
    graph, pts, radii, ids = _setup(states, seed)
    pd = power_diagram(graph, pts, radii, ids)
    dist = distances_from(graph, pts)
    np.testing.assert_array_equal(pd.own_field_m, dist[0])
    np.testing.assert_array_equal(pd.owner, power_cells(dist, radii, graph.free, ids))


def test_power_diagram_needs_the_robot_itself():
    g = GridGeometry(1.0, (0.0, 0.0), (2, 2))
    graph = FreeSpaceGraph(np.zeros((2, 2), np.int8), g)
    with pytest.raises(ConfigError):
        power_diagram(graph, np.zeros((0, 2)), [])
    with pytest.raises(ConfigError):
        power_diagram(graph, [[0.5, 0.5]], [1.0, 2.0])


# ---------------------------------------------------------------- the cell horizon


@settings(max_examples=80, deadline=None)
@given(states=maps, seed=st.integers(0, 2**32 - 1), horizon_m=st.floats(0.5, 12.0))
def test_a_horizon_gives_the_whole_diagram_where_some_power_is_within_it_and_nothing_elsewhere(
        states, seed, horizon_m):
    """With a horizon H the diagram is the unbounded one, cell for cell, wherever a generator whose power
    ball can meet the robot's has power at most H^2 (d^2 - r^2, geodesic), and -1 elsewhere; the robot's
    own field is the unbounded one as far as it was searched, inf beyond."""
    if not np.any(states == FREE):
        return
    graph, pts, radii, ids = _setup(states, seed)
    whole = power_diagram(graph, pts, radii, ids)
    near = power_diagram(graph, pts, radii, ids, horizon_m=horizon_m)
    dist = distances_from(graph, pts)
    limits = np.sqrt(horizon_m**2 + radii**2 + 2 * DEFAULT_TIE_TOL_M2)
    centres = graph.geometry.cell_to_world(graph.geometry.world_to_cell(pts))
    meets = np.hypot(*(centres - centres[0]).T) <= limits + limits[0]
    region = np.any((dist**2 - (radii**2)[:, None, None] <= horizon_m**2) & meets[:, None, None], axis=0)
    np.testing.assert_array_equal(near.owner[region], whole.owner[region])
    assert (near.owner[~region] == -1).all()
    searched = dist[0] <= near.own_limit_m
    assert near.own_limit_m >= horizon_m
    np.testing.assert_array_equal(near.own_field_m[searched], whole.own_field_m[searched])
    assert np.isinf(near.own_field_m[~searched]).all()


def test_a_horizon_must_be_positive():
    g = GridGeometry(1.0, (0.0, 0.0), (2, 2))
    graph = FreeSpaceGraph(np.zeros((2, 2), np.int8), g)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="horizon_m"):
            power_diagram(graph, [[0.5, 0.5]], [1.0], horizon_m=bad)


def test_with_a_horizon_only_unknown_cells_near_the_robot_get_a_euclidean_owner():
    from agents.partition import cell_owners

    states = np.full((20, 40), UNKNOWN, dtype=np.int8)
    states[8:12, :] = FREE  # a corridor, unknown space above and below
    g = GridGeometry(1.0, (0.0, 0.0), states.shape)
    graph = FreeSpaceGraph(states, g)
    pts, radii, ids = np.array([[5.5, 10.5], [30.5, 10.5]]), np.zeros(2), np.array([0, 1])
    held = np.zeros(states.size, bool)
    whole = cell_owners(power_diagram(graph, pts, radii, ids), states, held, g, ids, pts, radii)
    diagram = power_diagram(graph, pts, radii, ids, horizon_m=6.0)
    near = cell_owners(diagram, states, held, g, ids, pts, radii, horizon_m=6.0).reshape(states.shape)
    centres = g.centres_m()
    box = (np.abs(centres[..., 0] - 5.5) <= 6.5) & (np.abs(centres[..., 1] - 10.5) <= 6.5)
    unknown = states == UNKNOWN
    np.testing.assert_array_equal(near[box & unknown], whole.reshape(states.shape)[box & unknown])
    assert (near[~box & unknown] == -1).all()
    # Known free cells: the diagram's (its ball), never the Euclidean rule.
    np.testing.assert_array_equal(near[states == FREE], diagram.owner[states == FREE])


big_maps = st.builds(random_map, seed=st.integers(0, 2**32 - 1), ny=st.integers(1, 40), nx=st.integers(1, 40),
                     density=st.floats(0.0, 0.45), door_wall=st.booleans())


@settings(max_examples=80, deadline=None)
@given(states=big_maps, seed=st.integers(0, 2**32 - 1), horizon_m=st.floats(0.5, 8.0), off_free=st.booleans())
def test_a_graph_over_the_horizon_window_gives_the_same_diagram_and_paths_bit_for_bit(
        states, seed, horizon_m, off_free):
    """A robot with a horizon builds its graph over horizon_window's cells only: its diagram, its own field
    and its path tree are those of the whole known map's graph, to the bit. Generators may stand in cells
    that are not known free (a link's cell this robot has not seen): they snap to the nearest free cell."""
    from agents.geodesic import window_holds
    from agents.partition import horizon_window

    if not np.any(states == FREE):
        return
    graph, pts, radii, ids = _setup(states, seed, k_max=6)
    g = graph.geometry
    if off_free:  # move the links anywhere on the grid
        rng = np.random.default_rng(seed + 1)
        pts[1:] = np.asarray(g.origin_m) + rng.uniform(0.0, 1.0, (len(pts) - 1, 2)) * np.array([g.nx, g.ny])
    window = horizon_window(states, g, pts, radii, horizon_m)
    local = FreeSpaceGraph(states, g, window)
    assert window_holds(local.window, window, g)
    whole = power_diagram(graph, pts, radii, ids, horizon_m=horizon_m)
    near = power_diagram(local, pts, radii, ids, horizon_m=horizon_m)
    np.testing.assert_array_equal(near.owner, whole.owner)
    np.testing.assert_array_equal(near.own_field_m, whole.own_field_m)
    assert near.own_limit_m == whole.own_limit_m
    np.testing.assert_array_equal(graph.flat_of_node[graph.snap(pts)], local.flat_of_node[local.snap(pts)])
    # the path tree the robot follows, as flat cells
    node_w, node_l = graph.snap(pts[:1])[0], local.snap(pts[:1])[0]
    d_w, p_w = graph.limited_tree(node_w, whole.own_limit_m)
    d_l, p_l = local.limited_tree(node_l, near.own_limit_m)
    reached = np.flatnonzero(np.isfinite(d_w))
    np.testing.assert_array_equal(graph.flat_of_node[reached], local.flat_of_node[np.flatnonzero(np.isfinite(d_l))])
    has = p_w[reached] >= 0
    np.testing.assert_array_equal(graph.flat_of_node[p_w[reached][has]],
                                  local.flat_of_node[p_l[np.isfinite(d_l)][has]])


def test_the_horizon_window_is_the_neighbourhood_not_the_building():
    from agents.partition import horizon_window

    states = np.full((200, 300), FREE, dtype=np.int8)
    g = GridGeometry(0.5, (0.0, 0.0), states.shape)
    pts, radii = np.array([[60.2, 50.1], [66.0, 50.0], [55.0, 58.0]]), np.array([1.0, 3.0, 0.0])
    y0, y1, x0, x1 = horizon_window(states, g, pts, radii, 8.0)
    # every generator's ball: x from 55 - 8 to 66 + sqrt(64 + 9), y from 50 - sqrt(64 + 9) to 58 + 8 [m]
    assert x0 * 0.5 <= 55.0 - 8.0 and x1 * 0.5 >= 66.0 + math.sqrt(73.0)
    assert y0 * 0.5 <= 50.0 - math.sqrt(73.0) and y1 * 0.5 >= 58.0 + 8.0
    assert (x1 - x0) * (y1 - y0) < 0.06 * states.size  # (58 x 52 of 300 x 200 cells)
    assert horizon_window(states, g, pts, radii, math.inf) is None
    assert horizon_window(np.full((4, 4), UNKNOWN, np.int8), GridGeometry(1.0, (0.0, 0.0), (4, 4)),
                          pts[:1] / 20, radii[:1], 8.0) is None
