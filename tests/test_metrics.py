"""Tests of world.metrics: OSPA (against hand values and brute force) and explored fraction."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError
from world.metrics import explored_fraction, ospa, ospa_components

EMPTY = np.zeros((0, 2))


# --------------------------------------------------------------------------- helpers


def brute_force_ospa(X, Y, c_m: float, p: float) -> float:
    """OSPA straight from the definition: minimum over all injective assignments."""
    X = [tuple(map(float, x)) for x in X]
    Y = [tuple(map(float, y)) for y in Y]
    if len(X) > len(Y):
        X, Y = Y, X
    m, n = len(X), len(Y)
    if n == 0:
        return 0.0
    best = math.inf
    for perm in itertools.permutations(range(n), m):
        s = sum(min(c_m, math.dist(X[i], Y[j])) ** p for i, j in enumerate(perm))
        best = min(best, s)
    return ((best + c_m**p * (n - m)) / n) ** (1.0 / p)


coord = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False, allow_infinity=False)
# Integer-valued coordinates as well, to produce ties and coincident points.
coord_or_int = st.one_of(coord, st.integers(-5, 5).map(float))
point = st.tuples(coord_or_int, coord_or_int)


def point_sets(max_size: int):
    return st.lists(point, min_size=0, max_size=max_size).map(
        lambda pts: np.array(pts, dtype=float).reshape(-1, 2)
    )


orders = st.sampled_from([1.0, 2.0, 3.0])
cutoffs = st.floats(min_value=0.5, max_value=20.0, allow_nan=False)


# --------------------------------------------------------------------------- hand-computed


def test_both_empty_is_zero():
    assert ospa(EMPTY, EMPTY) == 0.0
    assert ospa_components(EMPTY, EMPTY, 5.0, 2.0) == (0.0, 0.0, 0.0)


def test_plain_empty_list_is_empty_set():
    assert ospa([], [], 5.0) == 0.0
    assert ospa([], [[1.0, 2.0]], 5.0) == pytest.approx(5.0)


@pytest.mark.parametrize("p", [1.0, 2.0, 3.0])
def test_one_empty_is_cutoff(p):
    Y = np.array([[0.0, 0.0], [1.0, 1.0], [5.0, -2.0]])
    assert ospa(EMPTY, Y, 7.5, p) == pytest.approx(7.5, rel=1e-15)
    assert ospa(Y, EMPTY, 7.5, p) == pytest.approx(7.5, rel=1e-15)
    total, loc, card = ospa_components(Y, EMPTY, 7.5, p)
    assert loc == 0.0
    assert card == pytest.approx(7.5, rel=1e-15)


@pytest.mark.parametrize("p", [1.0, 2.0, 3.0])
def test_identical_sets_zero(p):
    X = np.array([[0.0, 0.0], [3.0, 4.0], [-1.5, 2.25]])
    assert ospa(X, X.copy(), 10.0, p) == 0.0


@pytest.mark.parametrize("p", [1.0, 2.0, 3.0])
def test_single_pair_within_cutoff(p):
    assert ospa([[0.0, 0.0]], [[3.0, 0.0]], 10.0, p) == pytest.approx(3.0, rel=1e-14)
    assert ospa([[1.0, 1.0]], [[4.0, 5.0]], 10.0, p) == pytest.approx(5.0, rel=1e-14)


@pytest.mark.parametrize("p", [1.0, 2.0, 3.0])
def test_single_pair_beyond_cutoff(p):
    assert ospa([[0.0, 0.0]], [[15.0, 0.0]], 10.0, p) == pytest.approx(10.0, rel=1e-14)


@pytest.mark.parametrize("p", [1.0, 2.0])
def test_two_truths_one_estimate(p):
    c, d = 10.0, 3.0
    truths = np.array([[0.0, 0.0], [50.0, 50.0]])
    estimate = np.array([[3.0, 0.0]])
    expected = ((d**p + c**p) / 2.0) ** (1.0 / p)
    assert ospa(truths, estimate, c, p) == pytest.approx(expected, rel=1e-14)
    assert ospa(estimate, truths, c, p) == pytest.approx(expected, rel=1e-14)


def test_two_truths_one_estimate_numbers():
    truths = np.array([[0.0, 0.0], [50.0, 50.0]])
    estimate = np.array([[3.0, 0.0]])
    assert ospa(truths, estimate, 10.0, 1.0) == pytest.approx(6.5, rel=1e-14)
    assert ospa(truths, estimate, 10.0, 2.0) == pytest.approx(math.sqrt(54.5), rel=1e-14)


def test_assignment_is_optimal_not_greedy():
    # Greedy nearest-first would pair (0,0)-(1,0) then (2,0)-(-1,0): 1 + 3 = 4.
    # Optimal: (0,0)-(-1,0), (2,0)-(1,0): 1 + 1 = 2 -> OSPA 1.
    X = np.array([[0.0, 0.0], [2.0, 0.0]])
    Y = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert ospa(X, Y, 10.0, 1.0) == pytest.approx(1.0, rel=1e-14)


def test_components_hand_values():
    truths = np.array([[0.0, 0.0], [50.0, 50.0]])
    estimate = np.array([[3.0, 0.0]])
    total, loc, card = ospa_components(truths, estimate, 10.0, 1.0)
    assert loc == pytest.approx(1.5, rel=1e-14)
    assert card == pytest.approx(5.0, rel=1e-14)
    assert total == pytest.approx(loc + card, rel=1e-14)
    total, loc, card = ospa_components(truths, estimate, 10.0, 2.0)
    assert loc == pytest.approx(math.sqrt(4.5), rel=1e-14)
    assert card == pytest.approx(math.sqrt(50.0), rel=1e-14)
    assert total**2 == pytest.approx(loc**2 + card**2, rel=1e-13)


def test_default_arguments():
    assert ospa([[0.0, 0.0]], [[30.0, 0.0]]) == pytest.approx(10.0)  # c_m=10, p=1
    assert ospa([[0.0, 0.0]], [[0.0, 2.0]]) == pytest.approx(2.0)


def test_integer_input_and_extreme_values():
    assert ospa([[0, 0]], [[3, 4]], 10.0, 1.0) == pytest.approx(5.0)
    assert ospa(EMPTY, [[0.0, 0.0]], 1e100, 3.0) == pytest.approx(1e100)
    assert ospa([[0.0, 0.0]], [[3.0, 4.0]], 1e100, 3.0) == pytest.approx(5.0)
    # Points so far apart that the coordinate difference overflows: cut off at c.
    assert ospa([[-1e308, 0.0]], [[1e308, 0.0]], 10.0, 1.0) == pytest.approx(10.0)


def test_returns_python_float():
    assert type(ospa([[0.0, 0.0]], [[1.0, 0.0]])) is float
    assert all(type(v) is float for v in ospa_components([[0.0, 0.0]], EMPTY))


# --------------------------------------------------------------------------- properties


@settings(max_examples=120, deadline=None)
@given(X=point_sets(6), Y=point_sets(6), c=cutoffs, p=orders)
def test_matches_brute_force(X, Y, c, p):
    expected = brute_force_ospa(X, Y, c, p)
    assert math.isclose(ospa(X, Y, c, p), expected, rel_tol=1e-12, abs_tol=1e-12)


@settings(max_examples=100, deadline=None)
@given(X=point_sets(6), Y=point_sets(6), c=cutoffs, p=orders, data=st.data())
def test_symmetry_permutation_invariance_bounds(X, Y, c, p, data):
    d = ospa(X, Y, c, p)
    assert 0.0 <= d <= c * (1.0 + 1e-15)
    assert ospa(Y, X, c, p) == pytest.approx(d, rel=1e-12, abs=1e-12)
    perm_x = data.draw(st.permutations(range(len(X))))
    perm_y = data.draw(st.permutations(range(len(Y))))
    assert ospa(X[list(perm_x)].reshape(-1, 2), Y[list(perm_y)].reshape(-1, 2), c, p) == pytest.approx(
        d, rel=1e-12, abs=1e-12
    )
    total, loc, card = ospa_components(X, Y, c, p)
    assert total == d
    assert 0.0 <= loc <= total * (1.0 + 1e-12) and 0.0 <= card <= total * (1.0 + 1e-12)
    assert total**p == pytest.approx(loc**p + card**p, rel=1e-12, abs=1e-12)
    if p == 1.0:
        assert total == pytest.approx(loc + card, rel=1e-12, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(X=point_sets(5), Y=point_sets(5), Z=point_sets(5), c=cutoffs, p=orders)
def test_triangle_inequality(X, Y, Z, c, p):
    assert ospa(X, Z, c, p) <= ospa(X, Y, c, p) + ospa(Y, Z, c, p) + 1e-9


@settings(max_examples=50, deadline=None)
@given(X=point_sets(6), c=cutoffs, p=orders)
def test_identity_of_indiscernibles(X, c, p):
    assert ospa(X, X, c, p) == 0.0


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros(3),
        np.zeros((2, 3)),
        np.zeros((2, 2, 1)),
        np.array([[0.0, np.nan]]),
        np.array([[np.inf, 0.0]]),
        np.array([[0.0, -np.inf]]),
        [["a", "b"]],
        [[1j, 0.0]],
        [[None, 1.0]],
        np.array([[True, False]]),
        5.0,
    ],
)
def test_bad_points_raise(bad):
    good = np.zeros((1, 2))
    with pytest.raises(ConfigError) as info:
        ospa(bad, good)
    assert info.value.setting == "X"
    with pytest.raises(ConfigError) as info:
        ospa_components(good, bad)
    assert info.value.setting == "Y"


@pytest.mark.parametrize("c", [0.0, -1.0, math.nan, math.inf, "ten", None, True])
def test_bad_cutoff_raises(c):
    with pytest.raises(ConfigError) as info:
        ospa([[0.0, 0.0]], [[1.0, 0.0]], c_m=c)
    assert info.value.setting == "c_m"


@pytest.mark.parametrize("p", [0.0, 0.5, 0.999, -2.0, math.nan, math.inf, "2", None])
def test_bad_order_raises(p):
    with pytest.raises(ConfigError) as info:
        ospa([[0.0, 0.0]], [[1.0, 0.0]], c_m=10.0, p=p)
    assert info.value.setting == "p"


def test_cutoff_power_overflow_raises():
    with pytest.raises(ConfigError) as info:
        ospa(EMPTY, [[0.0, 0.0]], 1e200, 3.0)
    assert info.value.setting == "c_m"


def test_bad_inputs_raise_even_when_empty():
    with pytest.raises(ConfigError):
        ospa(EMPTY, EMPTY, c_m=-1.0)
    with pytest.raises(ConfigError):
        ospa(EMPTY, EMPTY, p=0.5)


# --------------------------------------------------------------------------- explored fraction


def test_explored_fraction_all_and_none():
    reach = np.ones((3, 4), dtype=bool)
    assert explored_fraction(np.ones((3, 4), dtype=bool), reach) == 1.0
    assert explored_fraction(np.zeros((3, 4), dtype=bool), reach) == 0.0


def test_explored_fraction_counts_only_reachable_free():
    reach = np.array([[True, True, False], [True, True, False]])
    # Known: two reachable free cells plus the two non-reachable (occupied / unreachable) cells.
    known = np.array([[True, False, True], [False, True, True]])
    assert explored_fraction(known, reach) == pytest.approx(0.5)
    # Knowing the non-reachable cells alone contributes nothing.
    assert explored_fraction(~reach, reach) == 0.0


def test_explored_fraction_hand_value():
    reach = np.zeros((4, 4), dtype=bool)
    reach[1:4, 0:2] = True  # 6 reachable free cells
    known = np.zeros((4, 4), dtype=bool)
    known[0:2, :] = True  # covers reach row 1 -> 2 cells
    assert explored_fraction(known, reach) == pytest.approx(2 / 6)
    assert type(explored_fraction(known, reach)) is float


def test_explored_fraction_accepts_lists():
    assert explored_fraction([[True, False]], [[True, True]]) == 0.5


def test_explored_fraction_no_reachable_cells_raises():
    with pytest.raises(ConfigError) as info:
        explored_fraction(np.ones((2, 2), dtype=bool), np.zeros((2, 2), dtype=bool))
    assert info.value.setting == "reachable_free_mask"


def test_explored_fraction_shape_mismatch_raises():
    with pytest.raises(ConfigError):
        explored_fraction(np.ones((2, 2), dtype=bool), np.ones((2, 3), dtype=bool))


@pytest.mark.parametrize("which", ["known_mask", "reachable_free_mask"])
def test_explored_fraction_non_boolean_raises(which):
    good = np.ones((2, 2), dtype=bool)
    bad = np.ones((2, 2), dtype=np.int8)
    args = (bad, good) if which == "known_mask" else (good, bad)
    with pytest.raises(ConfigError) as info:
        explored_fraction(*args)
    assert info.value.setting == which
