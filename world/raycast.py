"""Exact traversal of grid cells by straight segments.

A segment *passes through* a cell when it spends a positive length inside
the cell's open square (touching an edge or a corner does not count). This
is the one definition used for lidar visibility (``world.sensing``), for
robot and target motion (``world.motion``) and by the brute-force test
oracle. All coordinates here are in **cell units**: ``u = (x - x0) / res``.

The method is vectorised over segments: for each segment we take the
parameters ``t`` in ``(0, 1)`` where it crosses a vertical (x = k) or
horizontal (y = k) grid line, sort them, and each interval between
consecutive crossings lies in exactly one cell, found from the interval's
midpoint. Intervals of zero length (crossing exactly through a corner) are
dropped.
"""

from __future__ import annotations

import numpy as np

_EPS_T = 1e-12


def _axis_crossings(a: np.ndarray, d: np.ndarray, n_max: int) -> np.ndarray:
    """Parameters t in (0, 1] where ``a + t d`` crosses integer lines; inf-padded.

    ``a``, ``d`` have shape (S,); result has shape (S, n_max).
    """
    start = np.floor(a)
    end = np.floor(a + d)
    count = np.abs(end - start).astype(np.int64)
    k = np.arange(n_max)[None, :]
    step = np.sign(d)[:, None]
    # Moving up, the first line crossed is floor(a)+1; moving down it is floor(a).
    first = np.where(d > 0, start + 1.0, start)[:, None]
    lines = first + step * k
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (lines - a[:, None]) / d[:, None]
    t[(k >= count[:, None]) | (d[:, None] == 0)] = np.inf
    return t


def segment_cells(a_u: np.ndarray, b_u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells that segments ``a_u[s] -> b_u[s]`` (cell units, shape (S, 2)) pass through.

    Returns ``(ix, iy, valid)``, each of shape (S, L): the cells in order from
    ``a`` to ``b``; ``valid`` masks padding and zero-length pieces. The last
    valid cell of a row is the one containing ``b`` (unless ``b`` lies exactly
    on a grid line).
    """
    ix, iy, valid, _ = segment_cells_t(a_u, b_u)
    return ix, iy, valid


def segment_cells_t(
    a_u: np.ndarray, b_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`segment_cells`, plus ``t_enter`` (S, L): where each piece starts."""
    a = np.atleast_2d(np.asarray(a_u, dtype=float))
    b = np.atleast_2d(np.asarray(b_u, dtype=float))
    d = b - a
    span = np.abs(np.floor(b) - np.floor(a))
    n_max = int(span.max()) + 1 if span.size else 1
    tx = _axis_crossings(a[:, 0], d[:, 0], n_max)
    ty = _axis_crossings(a[:, 1], d[:, 1], n_max)
    s = a.shape[0]
    t = np.concatenate([np.zeros((s, 1)), tx, ty, np.ones((s, 1))], axis=1)
    t.sort(axis=1)
    t0, t1 = t[:, :-1], t[:, 1:]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(t1) & (t1 <= 1.0) & (t1 - t0 > _EPS_T)
    mid = np.where(valid, 0.5 * (t0 + np.minimum(t1, 1.0)), 0.0)
    px = a[:, :1] + mid * d[:, :1]
    py = a[:, 1:] + mid * d[:, 1:]
    return np.floor(px).astype(np.int64), np.floor(py).astype(np.int64), valid, t0


def first_blocked_t(blocked: np.ndarray, a_u: np.ndarray, b_u: np.ndarray) -> np.ndarray:
    """For each segment, the parameter t in [0, 1] where it first enters a blocked cell.

    ``blocked[iy, ix]`` is a boolean grid; cells off the grid count as
    blocked. A segment that never enters a blocked cell gives ``inf``.
    """
    ix, iy, valid, t0 = segment_cells_t(a_u, b_u)
    ny, nx = blocked.shape
    off = (ix < 0) | (ix >= nx) | (iy < 0) | (iy >= ny)
    hit = valid & (off | blocked[np.clip(iy, 0, ny - 1), np.clip(ix, 0, nx - 1)])
    t = np.where(hit, t0, np.inf)
    return t.min(axis=1)
