"""Grid PHD filter: brute-force references, mass identities, the distributed corrector == centralised, estimates."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agents import phd
from agents.config import RobotConfig
from agents.phd import PhdModel
from helpers import fov_free_area_m2, measurement_support
from protocol.errors import ConfigError
from protocol.grid import GridGeometry

# -- fixtures -------------------------------------------------------------------------


def random_map(rng, res: float, size_m: float = 20.0):
    """A walled rectangle with 2-cell thick inner walls (each with a door) and an unknown patch."""
    n = int(round(size_m / res))
    g = GridGeometry(res, (-3.0, 2.0), (n, n + 3))
    occ = np.zeros(g.shape, bool)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    for _ in range(rng.integers(1, 4)):
        if rng.random() < 0.5:
            x = rng.integers(4, g.nx - 5)
            occ[:, x : x + 2] = True
            d = rng.integers(3, g.ny - 6)
            occ[d : d + 3, x : x + 2] = False
        else:
            y = rng.integers(4, g.ny - 5)
            occ[y : y + 2, :] = True
            d = rng.integers(3, g.nx - 6)
            occ[y : y + 2, d : d + 3] = False
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    free = ~occ
    # an unknown patch: neither free nor occupied as far as the robots know
    uy, ux = rng.integers(2, g.ny - 6), rng.integers(2, g.nx - 6)
    known = np.ones(g.shape, bool)
    known[uy : uy + 4, ux : ux + 4] = False
    return g, free & known, free


def nearest_seed_partition(rng, g: GridGeometry, free: np.ndarray, n_owners: int) -> np.ndarray:
    cells = np.flatnonzero(free.reshape(-1))
    seeds = rng.choice(cells, size=n_owners, replace=False)
    c = g.cell_to_world(g.unflat(cells))
    s = g.cell_to_world(g.unflat(seeds))
    owner = np.full(g.size, -1, np.int64)
    owner[cells] = np.argmin(np.sum((c[:, None] - s[None]) ** 2, axis=-1), axis=1) + 10  # ids 10, 11, ...
    return owner.reshape(g.shape)


def disc_fov(g: GridGeometry, free: np.ndarray, q, radius_m: float, with_walls: bool = True) -> np.ndarray:
    """Cells within radius of q; free ones, plus (optionally) the occupied ones, which the filter must ignore."""
    centres = g.centres_m().reshape(-1, 2)
    near = np.sum((centres - np.asarray(q)) ** 2, axis=1) <= radius_m**2
    keep = near if with_walls else near & free.reshape(-1)
    return np.flatnonzero(keep).astype(np.int64)


def scripted_measurements(rng, g, owner, fov, n: int) -> np.ndarray:
    """Measurements on cell corners between two owners (support spans owners), in cells, and stray."""
    fov_set = set(fov.tolist())
    border = []
    for c in fov:
        ix, iy = c % g.nx, c // g.nx
        for dx, dy in ((1, 0), (0, 1), (1, 1)):
            jx, jy = ix + dx, iy + dy
            if jx < g.nx and jy < g.ny and owner.flat[c] >= 0 and owner[jy, jx] >= 0 and owner[jy, jx] != owner.flat[c]:
                border.append((ix, iy))
    z = []
    if border:
        for k in rng.choice(len(border), size=min(n, len(border)), replace=False):
            ix, iy = border[k]
            corner = np.asarray(g.origin_m) + (np.array([ix, iy]) + 1.0) * g.resolution_m
            z.append(corner + rng.normal(0, 1e-3 * g.resolution_m, 2))
    cells = np.array(sorted(fov_set))
    for c in rng.choice(cells, size=n):
        z.append(g.cell_to_world(g.unflat(c)) + rng.uniform(-0.5, 0.5, 2) * g.resolution_m)
    z.append(g.cell_to_world(g.unflat(cells[0])) + np.array([30.0, 0.0]))  # far away: no support
    return np.asarray(z)


def split_grid(owner: np.ndarray, w_grid: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for o in np.unique(owner[owner >= 0]):
        cells = np.flatnonzero(owner.reshape(-1) == o)
        out[int(o)] = (cells, w_grid.reshape(-1)[cells].copy())
    return out


def union_grid(g: GridGeometry, parts: dict) -> np.ndarray:
    out = np.zeros(g.size)
    seen = np.zeros(g.size, bool)
    for cells, w in parts.values():
        assert not seen[cells].any(), "a cell is owned twice"
        seen[cells] = True
        out[cells] = w
    return out.reshape(g.shape)


def distributed_update(model, free, owner, parts, sensors):
    """The message rounds of Dames 2020, sensors in increasing id."""
    parts = dict(parts)
    for _, fov, Z in sorted(sensors, key=lambda s: s[0]):
        free_fov = fov[free.reshape(-1)[fov]]
        support = measurement_support(model, free_fov, Z)
        asked = set(owner.reshape(-1)[support].tolist()) - {-1}
        partial = np.zeros(len(Z))
        for o, (cells, w) in parts.items():
            p = phd.partial_normalisers(model, cells, w, fov, Z)
            if o in asked:
                partial = partial + p
            else:
                assert np.all(p == 0.0), "an owner without support cells must contribute nothing"
        eta = phd.total_normalisers(model, fov_free_area_m2(model, free, fov), Z, partial)
        meets = set(owner.reshape(-1)[fov].tolist()) - {-1}
        for o in meets:
            cells, w = parts[o]
            parts[o] = (cells, phd.apply_update(model, cells, w, fov, Z, eta))
    return parts


def border_cells(g, owner):
    o = owner
    right = (o[:, :-1] >= 0) & (o[:, 1:] >= 0) & (o[:, :-1] != o[:, 1:])
    up = (o[:-1, :] >= 0) & (o[1:, :] >= 0) & (o[:-1, :] != o[1:, :])
    mask = np.zeros(o.shape, bool)
    mask[:, :-1] |= right
    mask[:-1, :] |= up
    return np.flatnonzero(mask)


def make_sensors(rng, g, free, owner, n_sensors, with_walls=True):
    cells = np.flatnonzero(free.reshape(-1))
    sensors = []
    for k in range(n_sensors):
        # the first sensor sits on a border between owners and sees measurements there
        q = g.cell_to_world(g.unflat(rng.choice(border_cells(g, owner) if k == 0 else cells)))
        fov = disc_fov(g, free, q, rng.uniform(3.0, 7.0), with_walls=with_walls)
        Z = scripted_measurements(rng, g, owner, fov, int(rng.integers(2 if k == 0 else 0, 4)))
        sensors.append((int(rng.permutation(50)[k]), fov, Z))
    return sensors


# -- brute-force references -----------------------------------------------------------


def brute_kernel(model: PhdModel, free: np.ndarray) -> np.ndarray:
    """K[t, s] over all grid cells by BFS per source (independent of the vectorised code).

    The reachable set R(xi) is found here; the offset weights a(x - xi) are
    phd.displacement_weights (checked on their own against Monte Carlo below).
    """
    g = model.geometry
    R = model.motion_radius_m
    res = g.resolution_m
    K = np.zeros((g.size, g.size))
    a = phd.displacement_weights(model)
    h = a.shape[0] // 2  # the window's centre

    def ok(x, y):
        return 0 <= x < g.nx and 0 <= y < g.ny and free[y, x]

    for sy in range(g.ny):
        for sx in range(g.nx):
            if not free[sy, sx]:
                continue

            def in_disc(x, y):
                return ((x - sx) ** 2 + (y - sy) ** 2) * res * res <= R * R + 1e-9

            seen = {(sx, sy)}
            todo = deque([(sx, sy)])
            while todo:
                x, y = todo.popleft()
                for dx in (-1, 0, 1):
                    for dy in (-1, 0, 1):
                        nx_, ny_ = x + dx, y + dy
                        if (dx, dy) == (0, 0) or (nx_, ny_) in seen:
                            continue
                        if not (ok(nx_, ny_) and in_disc(nx_, ny_)):
                            continue
                        if dx and dy and not (ok(x + dx, y) or ok(x, y + dy)):
                            continue
                        seen.add((nx_, ny_))
                        todo.append((nx_, ny_))
            total = sum(a[y - sy + h, x - sx + h] for x, y in seen)
            for x, y in seen:
                K[y * g.nx + x, sy * g.nx + sx] = a[y - sy + h, x - sx + h] / total
    return K


def brute_update(model: PhdModel, free, w_grid, fov, Z):
    g = model.geometry
    w = w_grid.reshape(-1)
    F = [c for c in sorted(set(int(c) for c in fov)) if free.reshape(-1)[c]]
    var = model.noise_var_m2
    out = w.copy()

    def psi(z, c):
        cx, cy = g.cell_to_world(g.unflat(c))
        d2 = (z[0] - cx) ** 2 + (z[1] - cy) ** 2
        if d2 > model.gate_radius_m**2:
            return 0.0
        return model.p_d * math.exp(-d2 / (2 * var)) / (2 * math.pi * var)

    kappa = model.clutter_rate / (len(F) * g.resolution_m**2) if F else 0.0
    etas = [kappa + sum(psi(z, c) * w[c] for c in F) for z in Z]
    for c in F:
        out[c] = (1 - model.p_d) * w[c] + sum(psi(z, c) * w[c] / e for z, e in zip(Z, etas) if e > 0)
    return out.reshape(g.shape)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), res=st.sampled_from([1.0, 0.5]), speed=st.sampled_from([1.5, 1.0, 2.3, 0.4]),
       weighting=st.sampled_from(phd.KERNEL_WEIGHTINGS))
def test_motion_kernel_matches_bfs_reference(seed, res, speed, weighting):
    rng = np.random.default_rng(seed)
    g = GridGeometry(res, (0.0, 0.0), (9, 11))
    free = rng.random(g.shape) > 0.3
    model = PhdModel(g, max_speed_mps=speed, kernel_weighting=weighting)
    K = phd.motion_kernel(model, free)
    dense = np.zeros((g.size, g.size))
    cells = K.free_cells
    dense[np.ix_(cells, cells)] = K.matrix.toarray()
    np.testing.assert_allclose(dense, brute_kernel(model, free), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(K.matrix.sum(axis=0)).ravel(), 1.0, rtol=0, atol=1e-12)


def test_uniform_weighting_is_one_over_the_reachable_cells():
    g = GridGeometry(1.0, (0.0, 0.0), (7, 7))
    free = np.ones(g.shape, bool)
    a = phd.displacement_weights(PhdModel(g, kernel_weighting="uniform"))
    assert a.sum() == 9 and set(np.unique(a)) == {0.0, 1.0}
    K = phd.motion_kernel(PhdModel(g, kernel_weighting="uniform"), free).matrix.toarray()
    centre = 3 * 7 + 3
    np.testing.assert_allclose(K[K[:, centre] > 0, centre], 1.0 / 9, rtol=0, atol=1e-15)


@pytest.mark.parametrize("res,speed", [(1.0, 1.5), (0.5, 1.5), (1.0, 0.4), (0.5, 2.3)])
def test_speed_weights_are_the_cell_to_cell_displacement_probabilities(res, speed):
    """a(o) = P(a target uniform in a cell, moving one step at a uniform speed in [0, v) in a uniform
    direction, lands in the cell at offset o): compared with Monte Carlo of exactly that motion."""
    g = GridGeometry(res, (0.0, 0.0), (4, 4))
    model = PhdModel(g, max_speed_mps=speed)
    a = phd.displacement_weights(model)
    h = a.shape[0] // 2
    rng = np.random.default_rng(7)
    n = 400_000
    start = rng.random((n, 2)) * res
    v = rng.random(n) * speed
    t = rng.random(n) * 2 * np.pi
    end = start + np.stack([v * np.cos(t), v * np.sin(t)], axis=1) * model.dt_s
    off = np.floor(end / res).astype(int)
    _, disc = phd._disc(model)
    for dy, dx in np.argwhere(disc) - h:
        p = np.mean((off[:, 0] == dx) & (off[:, 1] == dy))
        assert a[dy + h, dx + h] == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / n) + 2e-4)
    assert np.all(a[~disc] == 0.0)
    np.testing.assert_allclose(a, a[::-1, :], atol=1e-15)  # symmetric
    np.testing.assert_allclose(a, a.T, atol=1e-15)
    assert a[h, h] == a.max()
    axis = a[h, h:]
    assert np.all(np.diff(axis[axis > 0]) < 0)  # falls with the distance
    # over every offset (not only the disc) the probabilities sum to 1
    full = phd._displacement_weights(speed * model.dt_s / res, int(math.ceil(speed * model.dt_s / res)) + 1)
    assert full.sum() == pytest.approx(1.0, abs=1e-9)
    assert a.sum() <= 1.0 and (a.sum() > 0.9 or disc.sum() == 1)  # slow targets: the disc is the cell itself


def test_speed_kernel_is_sharper_than_uniform_and_conserves_mass():
    g = GridGeometry(1.0, (0.0, 0.0), (9, 9))
    free = np.ones(g.shape, bool)
    free[:, 5] = False  # a wall one cell right of the source
    w = np.zeros(g.shape)
    w[4, 4] = 1.0
    outs = {}
    for weighting in phd.KERNEL_WEIGHTINGS:
        model = PhdModel(g, birth_per_step=0.0, kernel_weighting=weighting)
        out = phd.predict_grid(model, free, w)
        assert out.sum() == pytest.approx(1.0, abs=1e-12)
        assert out[:, 5:].sum() == 0.0
        assert np.count_nonzero(out) == 6  # the 3 x 3 disc minus its 3 wall cells
        outs[weighting] = out
    # 1 m cells, 1.5 m/s: the source keeps its weight 0.3155 over the sum of the six reachable weights
    assert outs["speed"][4, 4] == pytest.approx(0.3155 / (0.3155 + 3 * 0.1080 + 2 * 0.0508), abs=2e-3)
    assert outs["uniform"][4, 4] == pytest.approx(1 / 6)
    # open space: the speed kernel's mean squared step is far below the uniform one's
    model_s = PhdModel(g, birth_per_step=0.0)
    model_u = PhdModel(g, birth_per_step=0.0, kernel_weighting="uniform")
    open_free = np.ones(g.shape, bool)
    c = g.centres_m()
    d2 = np.sum((c - c[4, 4]) ** 2, axis=-1)
    msd_s = (phd.predict_grid(model_s, open_free, w) * d2).sum()
    msd_u = (phd.predict_grid(model_u, open_free, w) * d2).sum()
    assert msd_u == pytest.approx(12 / 9)
    assert msd_s < 0.7 * msd_u  # 0.88 m^2 vs 1.33 m^2
    with pytest.raises(ConfigError):
        PhdModel(g, kernel_weighting="gaussian")


def test_kernel_never_jumps_a_one_metre_wall_at_half_metre_cells():
    g = GridGeometry(0.5, (0.0, 0.0), (10, 12))
    free = np.ones(g.shape, bool)
    free[:, 5:7] = False  # 1 m thick wall, thinner than the 1.5 m motion disc
    model = PhdModel(g, birth_per_step=0.0)
    w = np.zeros(g.shape)
    w[4, 4] = 1.0  # just left of the wall
    out = phd.predict_grid(model, free, w)
    assert out[:, 7:].sum() == 0.0
    assert out[:, :5].sum() == pytest.approx(1.0, abs=1e-12)
    # the 29-cell disc: 18 cells this side, 10 in the wall, and (7, 4) beyond it, free but unreachable
    assert np.count_nonzero(out) == 18
    # unknown cells receive nothing either
    known = free.copy()
    known[4, 3] = False
    out = phd.predict_grid(model, known, np.where(known, w, 0.0))
    assert out[4, 3] == 0.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_update_grid_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    g, free, _ = random_map(rng, 1.0, size_m=14.0)
    model = PhdModel(g, clutter_rate=float(rng.choice([0.0, 0.1, 2.0])))
    w = np.where(free, rng.random(g.shape), 0.0)
    q = g.cell_to_world(g.unflat(rng.choice(np.flatnonzero(free))))
    fov = disc_fov(g, free, q, 5.0)
    Z = g.cell_to_world(g.unflat(rng.choice(fov, size=int(rng.integers(0, 5))))) + rng.normal(0, 0.5, (1, 2))
    np.testing.assert_allclose(
        phd.update_grid(model, free, w, fov, Z), brute_update(model, free, w, fov, Z), rtol=1e-12, atol=1e-15
    )


# -- model ---------------------------------------------------------------------------------


def test_model_defaults_and_validation():
    m = PhdModel(GridGeometry(0.5, (0, 0), (4, 4)))
    assert m.prior_per_cell == pytest.approx(phd.DEFAULT_PRIOR_DENSITY_M2 * 0.25)
    assert m.birth_per_step == pytest.approx(phd.DEFAULT_BIRTH_DENSITY_M2 * 0.25)
    assert (m.p_d, m.noise_var_m2, m.clutter_rate, m.survival_prob) == (0.8, 0.25, 0.1, 1.0)
    assert m.motion_radius_m == 1.5 and m.motion_radius_cells == 3 and m.gate_radius_m == 2.0
    assert PhdModel(GridGeometry(1.0, (0, 0), (4, 4))).birth_per_step == pytest.approx(1e-5)
    hash(m)
    for bad in ({"p_d": 1.5}, {"survival_prob": -0.1}, {"noise_var_m2": 0.0}, {"clutter_rate": float("nan")},
                {"max_speed_mps": -1.0}, {"birth_per_step": -1e-3}, {"gate_sigmas": 0}, {"p_d": True}):
        with pytest.raises(ConfigError):
            PhdModel(m.geometry, **bad)


# -- mass identities ------------------------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), res=st.sampled_from([1.0, 0.5]))
def test_prediction_mass(seed, res):
    rng = np.random.default_rng(seed)
    g, free, _ = random_map(rng, res)
    w = np.where(free, rng.random(g.shape), 0.0)
    n_free = int(free.sum())
    m0 = PhdModel(g, birth_per_step=0.0)
    assert phd.predict_grid(m0, free, w).sum() == pytest.approx(w.sum(), rel=1e-12)
    mb = PhdModel(g, birth_per_step=3e-3)
    assert phd.predict_grid(mb, free, w).sum() - w.sum() == pytest.approx(3e-3 * n_free, rel=1e-9)
    ms = PhdModel(g, birth_per_step=3e-3, survival_prob=0.7)
    assert phd.predict_grid(ms, free, w).sum() == pytest.approx(0.7 * w.sum() + 3e-3 * n_free, rel=1e-12)
    assert np.all(phd.predict_grid(ms, free, w)[~free] == 0.0)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_update_mass_identities(seed):
    rng = np.random.default_rng(seed)
    g, free, _ = random_map(rng, 1.0)
    model = PhdModel(g)
    w = np.where(free, rng.random(g.shape) * 0.1, 0.0)
    q = g.cell_to_world(g.unflat(rng.choice(np.flatnonzero(free))))
    fov = disc_fov(g, free, q, 6.0)
    in_fov = w.reshape(-1)[fov].sum()  # non-free cells carry 0
    missed = w.sum() - model.p_d * in_fov
    assert phd.update_grid(model, free, w, fov, np.zeros((0, 2))).sum() == pytest.approx(missed, rel=1e-12)
    Z = g.cell_to_world(g.unflat(rng.choice(fov, size=5))) + rng.normal(0, 0.3, (5, 2))
    gained = phd.update_grid(model, free, w, fov, Z).sum() - missed
    assert -1e-12 <= gained <= len(Z) + 1e-12
    for z in Z:  # each measurement adds at most 1
        assert phd.update_grid(model, free, w, fov, z[None]).sum() - missed <= 1.0 + 1e-12
    # no clutter and a measurement on top of mass: it adds exactly 1
    m0 = PhdModel(g, clutter_rate=0.0)
    z = g.cell_to_world(g.unflat(fov[free.reshape(-1)[fov]][:1]))
    assert phd.update_grid(m0, free, w, fov, z).sum() - missed == pytest.approx(1.0, rel=1e-12)


# -- distributed == centralised ----------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), res=st.sampled_from([1.0, 0.5]), n_owners=st.integers(3, 5),
       n_sensors=st.integers(2, 4))
def test_distributed_equals_centralised(seed, res, n_owners, n_sensors):
    rng = np.random.default_rng(seed)
    g, free, _ = random_map(rng, res)
    model = PhdModel(g, birth_per_step=float(rng.choice([0.0, 1e-3])), survival_prob=float(rng.choice([1.0, 0.9])))
    owner = nearest_seed_partition(rng, g, free, n_owners)
    w = np.where(free, rng.random(g.shape) * rng.choice([0.01, 1.0]), 0.0)
    sensors = make_sensors(rng, g, free, owner, n_sensors)
    # the scripted border measurements really do span several owners
    spans = [len(set(owner.reshape(-1)[measurement_support(model, f[free.reshape(-1)[f]], z)].tolist()) - {-1})
             for _, f, Z in sensors for z in Z]
    assert max(spans) >= 2

    central = phd.centralised_step(model, free, w, sensors)
    parts = split_grid(owner, phd.predict_grid(model, free, w))  # (the robot's push-form prediction: its own test)
    parts = distributed_update(model, free, owner, parts, sensors)
    np.testing.assert_allclose(union_grid(g, parts), central, rtol=0, atol=1e-9)
    assert np.max(np.abs(union_grid(g, parts) - central)) <= 1e-12 * max(1.0, central.max())


def test_kernel_cache_hits_and_misses():
    rng = np.random.default_rng(0)
    g, free, truth = random_map(rng, 1.0)
    model = PhdModel(g)
    cache = phd.KernelCache(max_entries=2)
    k1 = cache.full(model, free)
    assert cache.full(model, free.copy()) is k1  # the same known map: a hit
    k2 = cache.full(model, truth)
    assert k2 is not k1 and cache.full(model, truth) is k2
    cache.full(model, np.zeros_like(free))
    assert cache.full(model, free) is not k1  # evicted (two entries max)


def test_a_robot_holding_no_cells_updates_nothing_and_contributes_nothing():
    rng = np.random.default_rng(5)
    g, free, _ = random_map(rng, 0.5)
    model = PhdModel(g)
    everything = np.flatnonzero(free.reshape(-1))
    none = np.zeros(0, np.int64)
    assert phd.apply_update(model, none, [], everything, [[1.0, 5.0]], [1.0]).size == 0
    assert phd.partial_normalisers(model, none, [], everything, [[1.0, 5.0]]).tolist() == [0.0]


# -- estimates ---------------------------------------------------------------------------


def blob(g, centre, mass, sigma=0.5):
    c = g.centres_m()
    d2 = np.sum((c - np.asarray(centre)) ** 2, axis=-1)
    b = np.exp(-d2 / (2 * sigma**2))
    b[d2 > (4 * sigma) ** 2] = 0.0
    return mass * b / b.sum()


@pytest.mark.parametrize("res", [1.0, 0.5, 0.25])
def test_extract_estimates_two_blobs(res):
    g = GridGeometry(res, (0.0, 0.0), (int(20 / res), int(24 / res)))
    model = PhdModel(g)
    b1, b2 = blob(g, (5.3, 6.7), 1.0), blob(g, (14.2, 13.9), 1.0)
    w = (model.prior_per_cell + b1 + b2).reshape(-1)
    cells = np.arange(g.size)
    pos, mass = phd.extract_estimates(g, cells, w)
    assert pos.shape == (2, 2) and mass.shape == (2,)
    c = g.centres_m().reshape(-1, 2)
    for b in (b1, b2):
        mean = (b.reshape(-1)[:, None] * c).sum(0) / b.sum()
        d = np.linalg.norm(pos - mean, axis=1)
        assert d.min() < 0.05 * res + 0.02
        assert np.linalg.norm(mean - np.array([5.3, 6.7])) < 0.1 or np.linalg.norm(mean - np.array([14.2, 13.9])) < 0.1
    np.testing.assert_allclose(mass, 1.0, atol=0.1)


def test_extract_estimates_counts_and_ownership():
    g = GridGeometry(0.5, (0.0, 0.0), (40, 40))
    cells = np.arange(g.size)
    # a double-mass blob gives two estimates, a faint one none, the background none
    w = (blob(g, (5.0, 5.0), 2.0) + blob(g, (15.0, 15.0), 0.3) + 1e-3).reshape(-1)
    pos, mass = phd.extract_estimates(g, cells, w)
    assert len(pos) == 2
    np.testing.assert_allclose(pos, [[5.0, 5.0], [5.0, 5.0]], atol=0.2)
    assert phd.extract_estimates(g, cells, np.full(g.size, 1e-3))[0].shape == (0, 2)
    assert phd.extract_estimates(g, np.zeros(0, np.int64), np.zeros(0))[0].shape == (0, 2)
    # a blob across two owners: each holds all cells (own + halo), only the peak's owner reports it
    w = blob(g, (10.1, 10.2), 1.0).reshape(-1)
    left = cells[g.cell_to_world(g.unflat(cells))[:, 0] < 10.0]
    right = cells[g.cell_to_world(g.unflat(cells))[:, 0] >= 10.0]
    n_left = len(phd.extract_estimates(g, cells, w, owned_cells=left)[0])
    n_right = len(phd.extract_estimates(g, cells, w, owned_cells=right)[0])
    assert (n_left, n_right) == (0, 1)


@pytest.mark.parametrize("res", [1.0, 0.5])
@pytest.mark.parametrize("weighting", phd.KERNEL_WEIGHTINGS)
def test_extract_estimates_keeps_a_target_after_a_missed_detection(res, weighting):
    """A detected target, predicted once and missed: 0.2 of its mass, still one estimate at the robots' min_mass."""
    g = GridGeometry(res, (0.0, 0.0), (int(20 / res), int(20 / res)))
    model = PhdModel(g, kernel_weighting=weighting)
    free = np.ones(g.shape, bool)
    cells = np.arange(g.size)
    everything = np.flatnonzero(free)
    min_mass = RobotConfig().estimate_min_mass
    assert min_mass <= 0.15
    for centre in [(10.0, 10.0), (10.3, 9.8), (10.5, 10.5)]:  # on a cell corner, off-centre, on a centre
        w = model.prior_per_cell * 0.01 + blob(g, centre, 1.0)
        w = phd.update_grid(model, free, phd.predict_grid(model, free, w), everything, np.zeros((0, 2)))
        assert w.sum() == pytest.approx(0.2, abs=0.01)
        assert w.max() / res**2 >= 0.02  # the default peak density
        pos, mass = phd.extract_estimates(g, cells, w.reshape(-1), min_mass=min_mass)
        assert pos.shape == (1, 2)
        # (the 2 m region is centred on the peak cell, so a blob on a cell corner is pulled towards it)
        assert np.linalg.norm(pos[0] - centre) < 0.3 * res + 0.05
        assert 0.15 <= mass[0] <= 0.2 + 1e-12  # the region misses a little of the predicted spread
        assert phd.extract_estimates(g, cells, w.reshape(-1))[0].shape == (0, 2)  # min_mass 0.5: lost
        # a second miss (0.04 left) is not reported
        w2 = phd.update_grid(model, free, phd.predict_grid(model, free, w), everything, np.zeros((0, 2)))
        assert phd.extract_estimates(g, cells, w2.reshape(-1), min_mass=min_mass)[0].shape == (0, 2)


def test_extract_estimates_low_min_mass_rounds_up_and_ignores_flat_mass():
    g = GridGeometry(1.0, (0.0, 0.0), (30, 30))
    cells = np.arange(g.size)
    w = (blob(g, (5.0, 5.0), 0.3) + blob(g, (15.0, 15.0), 1.3) + blob(g, (25.0, 25.0), 2.6)).reshape(-1)
    pos, mass = phd.extract_estimates(g, cells, w, min_mass=0.15)
    assert len(pos) == 1 + 1 + 3
    np.testing.assert_allclose(np.sort(mass), np.sort([0.3, 1.3] + [2.6 / 3] * 3), atol=0.02)
    assert len(phd.extract_estimates(g, cells, w, min_mass=0.5)[0]) == 1 + 3  # the plain rounding
    # at the robots' min_mass, flat mass below the peak density gives nothing, though 2 m regions of
    # it would hold 0.2, and a one-step clutter spike on the background (about 0.02) is no target
    min_mass = RobotConfig().estimate_min_mass
    flat = np.full(g.size, 0.015)
    assert 13 * 0.015 >= min_mass
    assert phd.extract_estimates(g, cells, flat, min_mass=min_mass)[0].shape == (0, 2)
    spike = flat * 0.001 + blob(g, (12.0, 20.0), 0.02).reshape(-1)
    assert phd.extract_estimates(g, cells, spike, min_mass=min_mass)[0].shape == (0, 2)


# -- NUSC ------------------------------------------------------------------------------


# -- edge cases of the update pieces ----------------------------------------------------


def test_update_pieces_edge_cases():
    g = GridGeometry(1.0, (0.0, 0.0), (6, 6))
    model = PhdModel(g, clutter_rate=0.0)
    own = np.arange(6, 12)
    w = np.zeros(6)
    fov = np.arange(0, 18)
    Z = np.array([[2.5, 1.5]])
    part = phd.partial_normalisers(model, own, w, fov, Z)
    eta = phd.total_normalisers(model, 18.0, Z, part)
    assert eta[0] == 0.0
    np.testing.assert_array_equal(phd.apply_update(model, own, w, fov, Z, eta), 0.0)  # 0/0 is 0, no NaN
    assert phd.total_normalisers(PhdModel(g), 0.0, Z, [0.0])[0] == 0.0
    # no measurements: only the (1 - p_d) factor, only inside the FOV, input untouched
    w = np.ones(6)
    out = phd.apply_update(model, own, w, [7, 9, 40], np.zeros((0, 2)), np.zeros(0))
    np.testing.assert_allclose(out, [1, 0.2, 1, 0.2, 1, 1])
    assert np.all(w == 1.0)
    support = measurement_support(model, fov, Z)
    c = g.cell_to_world(g.unflat(support))
    assert np.all(np.linalg.norm(c - Z[0], axis=1) <= model.gate_radius_m)
    assert measurement_support(model, fov, np.zeros((0, 2))).size == 0


# -- pushing from the held cells only --------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), res=st.sampled_from([1.0, 0.5]), share=st.floats(0.01, 1.0),
       weighting=st.sampled_from(["speed", "uniform"]))
def test_pushing_from_the_held_cells_is_bit_identical_to_the_full_kernel(seed, res, share, weighting):
    """K @ w from the kernel entries of the sources alone equals the full kernel's sparse product bit
    for bit, on partial maps: a source's kernel does not depend on which other sources there are."""
    rng = np.random.default_rng(seed)
    g, free = random_map(rng, res)[:2]
    free = free & (rng.random(free.shape) > 0.15)  # scattered unknown cells: blocked windows everywhere
    model = PhdModel(g, kernel_weighting=weighting, survival_prob=0.97)
    cells = np.flatnonzero(free)
    src = np.sort(rng.choice(cells, max(1, int(share * cells.size)), replace=False))
    w = np.zeros(g.size)
    w[src] = rng.random(src.size) * 10.0 ** rng.integers(-30, 1, src.size)
    k = phd.motion_kernel(model, free)
    full = np.zeros(g.size)
    full[k.free_cells] = model.survival_prob * (k.matrix @ w[k.free_cells])
    assert np.array_equal(model.survival_prob * phd.push_from(model, free, w, src), full)
    cache = phd.KernelCache(max_entries=2)
    assert np.array_equal(cache.push(model, free, w, src), full)  # a new mask: from the sources
    assert np.array_equal(cache.push(model, free, w, src), full)  # the same mask again: the full kernel


def test_a_push_keeps_its_kernel_when_the_map_changes_far_from_the_sources_only():
    """The kept kernel is that of the sources' box: a change of the map outside the box and its motion
    reach keeps it (and the product stays the full kernel's, bit for bit); a change inside does not."""
    g = GridGeometry(1.0, (0.0, 0.0), (80, 80))
    free = np.ones(g.shape, bool)
    free[:, 40] = False
    model = PhdModel(g, survival_prob=0.97)
    src = np.sort(np.ravel_multi_index(np.nonzero(np.pad(np.ones((6, 6), bool), ((5, 69), (5, 69)))), g.shape))
    w = np.zeros(g.size)
    w[src] = np.linspace(0.1, 1.0, src.size)
    cache = phd.KernelCache(max_entries=2)
    cache.push(model, free, w, src)
    first = cache.push(model, free, w, src)  # the same neighbourhood twice: its kernel is built and kept
    kept = dict(cache._store)
    far = free.copy()
    far[70, 70] = False  # far from the sources
    again = cache.push(model, far, w, src)
    assert dict(cache._store) == kept  # a hit: nothing built
    k = phd.motion_kernel(model, far)
    full = np.zeros(g.size)
    full[k.free_cells] = model.survival_prob * (k.matrix @ w[k.free_cells])
    assert np.array_equal(again, full) and np.array_equal(first, again)
    near = free.copy()
    near[8, 11] = False  # next to the sources: their kernel changes
    changed = cache.push(model, near, w, src)
    k = phd.motion_kernel(model, near)
    full = np.zeros(g.size)
    full[k.free_cells] = model.survival_prob * (k.matrix @ w[k.free_cells])
    assert np.array_equal(changed, full) and not np.array_equal(changed, first)
