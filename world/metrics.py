"""Evaluation metrics: OSPA distance between target sets, and explored fraction.

Pure functions, no I/O.

OSPA
----
The Optimal SubPattern Assignment distance (Schuhmacher, Vo & Vo, "A consistent
metric for performance evaluation of multi-object filters", IEEE Trans. Signal
Processing 56(8), 2008), which Chen, Ma & Dames use as their tracking-accuracy
measure (their Eq. (13)). For point sets ``X = {x_1..x_m}`` and
``Y = {y_1..y_n}`` with ``m <= n`` (swap them otherwise; the distance is
symmetric), cutoff ``c > 0`` and order ``p >= 1``::

    d_c(x, y)      = min(c, ||x - y||)
    OSPA_{c,p}(X,Y) = ( (1/n) * ( min_{pi in Pi_n} sum_{i=1..m} d_c(x_i, y_pi(i))^p
                                   + c^p * (n - m) ) )^(1/p)

where ``Pi_n`` is the set of permutations of ``{1..n}``; both sets empty gives
0. The minimum over permutations is an assignment problem, solved exactly with
:func:`scipy.optimize.linear_sum_assignment`. ``OSPA`` lies in ``[0, c]`` and is
a metric on finite sets for every ``p >= 1``.

Explored fraction
-----------------
The share of the reachable free cells of the ground-truth map that the team has
observed (:func:`explored_fraction`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from protocol.errors import ConfigError

__all__ = ["ospa", "ospa_components", "explored_fraction"]


def _as_points(points: Any, name: str) -> np.ndarray:
    """``points`` as a float64 ``(k, 2)`` array, or :class:`ConfigError` naming ``name``.

    An empty sequence (shape ``(0,)``) is accepted as the empty set ``(0, 2)``.
    """
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError) as exc:  # ragged nested sequences and the like
        raise ConfigError(f"not an array of points: {exc}", name) from exc
    if arr.dtype.kind not in "iuf":
        raise ConfigError(f"points must be real numbers, got dtype {arr.dtype}", name)
    if arr.size == 0 and arr.ndim == 1:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ConfigError(f"points must have shape (k, 2), got {arr.shape}", name)
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ConfigError("points must be finite", name)
    return arr


def _as_real(value: Any, name: str) -> float:
    if isinstance(value, (bool, str, bytes)):
        raise ConfigError(f"must be a real number, got {value!r}", name)
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"must be a real number, got {value!r}", name) from exc


def _validate(X: Any, Y: Any, c_m: Any, p: Any) -> tuple[np.ndarray, np.ndarray, float, float]:
    x_m = _as_points(X, "X")
    y_m = _as_points(Y, "Y")
    c = _as_real(c_m, "c_m")
    if not (math.isfinite(c) and c > 0.0):
        raise ConfigError(f"cutoff must be finite and > 0, got {c}", "c_m")
    order = _as_real(p, "p")
    if not (math.isfinite(order) and order >= 1.0):
        raise ConfigError(f"order must be finite and >= 1, got {order}", "p")
    try:
        c_pow = c**order
    except OverflowError:
        c_pow = math.inf
    if not math.isfinite(c_pow):
        raise ConfigError(f"c_m ** p = {c} ** {order} overflows float64", "c_m")
    return x_m, y_m, c, order


def _matched_cost(x_m: np.ndarray, y_m: np.ndarray, c_m: float, p: float) -> float:
    """``S = sum over the optimal assignment of min(c, ||x - y||)^p`` (0.0 if a set is empty)."""
    if len(x_m) == 0 or len(y_m) == 0:
        return 0.0
    with np.errstate(over="ignore"):  # |x - y| beyond float range -> inf -> cut off at c
        diff = x_m[:, None, :] - y_m[None, :, :]
        dist_m = np.hypot(diff[..., 0], diff[..., 1])
    cost = np.minimum(dist_m, c_m) ** p  # <= c^p, which _validate checked is finite
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].sum())


def ospa_components(X: Any, Y: Any, c_m: float = 10.0, p: float = 1.0) -> tuple[float, float, float]:
    """OSPA distance and its split: ``(total_m, localisation_m, cardinality_m)``.

    With ``k = max(m, n)``, ``m' = min(m, n)`` and ``S`` the optimal sum of
    ``min(c, ||x - y||)^p`` over the ``m'`` matched pairs (Schuhmacher, Vo & Vo
    2008; Eq. (13) of Chen, Ma & Dames)::

        total_m        = ( (S + c^p (k - m')) / k )^(1/p)
        localisation_m = ( S / k )^(1/p)
        cardinality_m  = ( c^p (k - m') / k )^(1/p)

    so ``total_m^p = localisation_m^p + cardinality_m^p``; for ``p = 1``,
    ``total_m = localisation_m + cardinality_m`` (up to rounding). Both sets
    empty gives ``(0.0, 0.0, 0.0)``.

    ``X`` is ``(m, 2)`` and ``Y`` is ``(n, 2)`` (metres; either may be empty,
    shape ``(0, 2)``), ``c_m`` the cutoff in metres (finite, > 0) and ``p`` the
    order (finite, >= 1, with ``c_m ** p`` finite in float64). Invalid arguments raise
    :class:`~protocol.errors.ConfigError` naming the argument.
    """
    x_m, y_m, c, order = _validate(X, Y, c_m, p)
    k = max(len(x_m), len(y_m))
    if k == 0:
        return 0.0, 0.0, 0.0
    matched = _matched_cost(x_m, y_m, c, order)
    unmatched = c**order * (k - min(len(x_m), len(y_m)))
    inv_p = 1.0 / order
    total_m = ((matched + unmatched) / k) ** inv_p
    localisation_m = (matched / k) ** inv_p
    cardinality_m = (unmatched / k) ** inv_p
    return float(total_m), float(localisation_m), float(cardinality_m)


def ospa(X: Any, Y: Any, c_m: float = 10.0, p: float = 1.0) -> float:
    """OSPA distance in metres between point sets ``X`` (m, 2) and ``Y`` (n, 2).

    Schuhmacher, Vo & Vo 2008 (Eq. (13) of Chen, Ma & Dames)::

        OSPA = ( (1/k) ( min_pi sum_{i=1..m'} min(c, ||x_i - y_pi(i)||)^p
                         + c^p (k - m') ) )^(1/p),   k = max(m, n), m' = min(m, n)

    with the minimum over assignments solved by
    :func:`scipy.optimize.linear_sum_assignment`. Both sets empty gives 0.0;
    one empty gives ``c_m``. The value lies in ``[0, c_m]``, is symmetric and
    satisfies the triangle inequality (``p >= 1``). Points are in metres and
    either set may be empty (shape ``(0, 2)``); ``c_m`` is the cutoff in metres
    (finite, > 0), ``p`` the order (finite, >= 1). Invalid arguments raise
    :class:`~protocol.errors.ConfigError` naming the argument.
    """
    return ospa_components(X, Y, c_m, p)[0]


def _as_mask(mask: Any, name: str) -> np.ndarray:
    arr = np.asarray(mask)
    if arr.dtype != np.bool_:
        raise ConfigError(f"must be a boolean array, got dtype {arr.dtype}", name)
    return arr


def explored_fraction(known_mask: Any, reachable_free_mask: Any) -> float:
    """Fraction of reachable free cells that are known: ``|K & R| / |R|`` in ``[0, 1]``.

    ``known_mask[iy, ix]`` is True where the team has observed the cell (as
    free or as occupied); ``reachable_free_mask`` is True on the ground-truth
    free cells reachable from the start. Only reachable free cells count, in
    numerator and denominator alike: known occupied or unreachable cells add
    nothing. Both must be boolean arrays of one shape, and at least one cell
    must be reachable and free; otherwise :class:`~protocol.errors.ConfigError`.
    """
    known = _as_mask(known_mask, "known_mask")
    reachable = _as_mask(reachable_free_mask, "reachable_free_mask")
    if known.shape != reachable.shape:
        raise ConfigError(
            f"shape {known.shape} differs from reachable_free_mask shape {reachable.shape}",
            "known_mask",
        )
    n_reachable = int(np.count_nonzero(reachable))
    if n_reachable == 0:
        raise ConfigError("no reachable free cells: the fraction is undefined", "reachable_free_mask")
    return int(np.count_nonzero(known & reachable)) / n_reachable
