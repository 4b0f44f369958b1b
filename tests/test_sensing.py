"""Lidar field of view and detections against independent brute force."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from protocol.errors import ConfigError
from protocol.grid import FREE, OCCUPIED, GridGeometry
from world.raycast import segment_cells
from world.sensing import SensorModel, detect, field_of_view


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


def brute_force_fov(occupied, geometry, q, r):
    """Every cell whose centre is within r and whose ray meets no other occupied box."""
    res = geometry.resolution_m
    o = np.asarray(geometry.origin_m)
    occ_cells = np.argwhere(occupied)  # (iy, ix)
    own = geometry.world_to_cell(q)
    seen = []
    for iy in range(geometry.ny):
        for ix in range(geometry.nx):
            c = o + (np.array([ix, iy]) + 0.5) * res
            if np.sum((c - q) ** 2) > r * r and not (ix == own[0] and iy == own[1]):
                continue
            blocked = False
            for oy, ox in occ_cells:
                if (ox, oy) == (ix, iy):
                    continue
                lo = o + np.array([ox, oy]) * res
                if _segment_enters_box(q, c, lo, lo + res):
                    blocked = True
                    break
            if not blocked:
                seen.append(iy * geometry.nx + ix)
    return np.array(sorted(seen), dtype=np.int64)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), res=st.sampled_from([0.5, 1.0]), density=st.floats(0.05, 0.35))
def test_field_of_view_matches_brute_force_on_random_maps(seed, res, density):
    rng = np.random.default_rng(seed)
    n = 14
    g = GridGeometry(res, (rng.uniform(-5, 5), rng.uniform(-5, 5)), (n, n + 3))
    occ = rng.random(g.shape) < density
    free = np.argwhere(~occ)
    iy, ix = free[rng.integers(len(free))]
    q = np.array(g.origin_m) + (np.array([ix, iy]) + rng.random(2)) * res
    r = rng.uniform(1.0, 9.0) * res
    got = field_of_view(occ, g, q, r)
    want = brute_force_fov(occ, g, q, r)
    np.testing.assert_array_equal(got, want)


def test_wall_blocks_view_and_its_face_is_seen():
    g = GridGeometry(1.0, (0.0, 0.0), (20, 20))
    occ = np.zeros(g.shape, bool)
    occ[:, 10:12] = True  # a wall two cells thick at x in [10, 12)
    fov = field_of_view(occ, g, (5.5, 10.5), 12.0)
    ixy = g.unflat(fov)
    assert ixy[:, 0].max() == 10  # the wall face is seen, nothing behind it
    assert g.flat(np.array([10, 10])) in fov
    assert g.flat(np.array([11, 10])) not in fov
    # In open space the field of view is the disc of cell centres within range.
    fov_open = field_of_view(np.zeros(g.shape, bool), g, (10.5, 10.5), 3.0)
    centres = g.cell_to_world(g.unflat(fov_open))
    assert np.all(np.hypot(*(centres - 10.5).T) <= 3.0)
    assert len(fov_open) == 29  # lattice points within radius 3: Gauss circle N(3) = 29


def test_segment_cells_diagonal_through_corner_skips_touching_cells():
    ix, iy, valid = segment_cells(np.array([[0.5, 0.5]]), np.array([[2.5, 2.5]]))
    cells = list(zip(ix[valid].tolist(), iy[valid].tolist()))
    assert cells == [(0, 0), (1, 1), (2, 2)]


def test_field_of_view_rejects_position_off_map():
    g = GridGeometry(1.0, (0.0, 0.0), (5, 5))
    with pytest.raises(ConfigError, match="off the map"):
        field_of_view(np.zeros(g.shape, bool), g, (7.0, 1.0), 3.0)


def test_detections_statistics_match_the_model():
    g = GridGeometry(1.0, (0.0, 0.0), (30, 30))
    cells = np.zeros(g.shape, np.int8)
    cells[:, 20] = OCCUPIED
    fov = field_of_view(cells == OCCUPIED, g, (10.5, 15.5), 12.0)
    model = SensorModel(p_d=0.8, noise_var_m2=0.25, clutter_rate=0.0)
    inside = np.array([[10.2, 15.1], [14.0, 20.0]])
    outside = np.array([[25.0, 15.0]])  # behind the wall
    rng = np.random.default_rng(1)
    n, hits, errs = 4000, np.zeros(3), []
    for _ in range(n):
        z = detect(rng, model, g, cells, fov, np.concatenate([inside, outside]))
        for k, t in enumerate(np.concatenate([inside, outside])):
            close = np.linalg.norm(z - t, axis=1) < 2.5
            hits[k] += close.any()
            errs.extend((z[close] - t).tolist())
    assert abs(hits[0] / n - 0.8) < 0.03 and abs(hits[1] / n - 0.8) < 0.03
    assert hits[2] == 0
    assert abs(np.var(np.array(errs)[:, 0]) - 0.25) < 0.03


def test_clutter_is_poisson_and_inside_free_view():
    g = GridGeometry(1.0, (0.0, 0.0), (30, 30))
    cells = np.zeros(g.shape, np.int8)
    cells[:, 20] = OCCUPIED
    fov = field_of_view(cells == OCCUPIED, g, (10.5, 15.5), 12.0)
    model = SensorModel(p_d=0.8, clutter_rate=2.0)
    rng = np.random.default_rng(2)
    counts = []
    for _ in range(3000):
        z = detect(rng, model, g, cells, fov, np.zeros((0, 2)))
        counts.append(len(z))
        if len(z):
            flat = g.flat(g.world_to_cell(z))
            assert np.isin(flat, fov).all() and (cells.ravel()[flat] == FREE).all()
    assert abs(np.mean(counts) - 2.0) < 0.1 and abs(np.var(counts) - 2.0) < 0.25


@pytest.mark.parametrize("kw", [dict(range_m=0.0), dict(p_d=1.5), dict(noise_var_m2=-1.0), dict(clutter_rate=float("nan"))])
def test_sensor_model_rejects_impossible_values(kw):
    with pytest.raises(ConfigError):
        SensorModel(**kw)
