"""The TOMB/P filter's equations (agents/tomb.py) against independent math on small cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.linalg

from agents import phd as phdlib
from agents import tomb as tb
from protocol.errors import ConfigError
from protocol.grid import GridGeometry


def _tracks(r, m, P) -> tb.Tracks:
    r = np.asarray(r, float)
    return tb.Tracks(r, np.asarray(m, float).reshape(-1, 4), np.asarray(P, float).reshape(-1, 4, 4),
                     np.stack([np.zeros(r.size, np.int64), np.zeros(r.size, np.int64), np.arange(r.size)], axis=1))


def _exact_marginals(psi: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marginals by enumerating every joint association (each track at most one measurement and the
    reverse): weight prod_i psi_i(a_i) (1 for a miss) times prod of c_j over the measurements no track took."""
    n, M = psi.shape
    p = np.zeros((n, M + 1))
    p_free = np.zeros(M)
    total = 0.0
    for a in itertools.product(range(M + 1), repeat=n):
        taken = [j - 1 for j in a if j]
        if len(taken) != len(set(taken)):
            continue
        w = math.prod(psi[i, j - 1] for i, j in enumerate(a) if j)
        w *= math.prod(c[j] for j in range(M) if j not in taken)
        total += w
        for i, j in enumerate(a):
            p[i, j] += w
        for j in range(M):
            if j not in taken:
                p_free[j] += w
    return p / total, p_free / total


def test_cv_matrices_match_the_continuous_white_noise_acceleration_model():
    # Van Loan's method: the discretisation of dx = A x dt + G dw with E[dw dw^T] = q I dt.
    dt, q = 0.7, 0.3
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    G = np.zeros((4, 2))
    G[2, 0] = G[3, 1] = 1.0
    big = np.zeros((8, 8))
    big[:4, :4] = -A
    big[:4, 4:] = G @ (q * np.eye(2)) @ G.T
    big[4:, 4:] = A.T
    B = scipy.linalg.expm(big * dt)
    F_ref = B[4:, 4:].T
    Q_ref = F_ref @ B[:4, 4:]
    F, Q = tb.cv_matrices(dt, q)
    np.testing.assert_allclose(F, F_ref, atol=1e-12)
    np.testing.assert_allclose(Q, Q_ref, atol=1e-12)


def test_a_certain_detection_is_the_kalman_update_in_information_form():
    P0 = np.diag([0.5, 0.8, 0.3, 0.4])
    P0[0, 2] = P0[2, 0] = 0.1
    t = _tracks([0.6], [1.0, 2.0, 0.5, -0.2], P0)
    z = np.array([[1.4, 1.7]])
    var = 0.25
    _, _, K = tb.track_likelihoods(t, z, var, 4.0)
    p = np.array([[0.0, 1.0]])
    out = tb.update_tracks(t, np.array([0.8]), z, p, K, var)
    H = np.eye(2, 4)
    Rinv = np.eye(2) / var
    P_ref = np.linalg.inv(np.linalg.inv(P0) + H.T @ Rinv @ H)
    m_ref = P_ref @ (np.linalg.inv(P0) @ t.m[0] + H.T @ Rinv @ z[0])
    assert out.r[0] == pytest.approx(1.0)
    np.testing.assert_allclose(out.m[0], m_ref, atol=1e-12)
    np.testing.assert_allclose(out.P[0], P_ref, atol=1e-12)


def test_a_miss_lowers_existence_as_a_bernoulli_and_keeps_the_state():
    t = _tracks([0.99], [3.0, 4.0, 1.0, 0.0], np.eye(4))
    out = tb.update_tracks(t, np.array([0.8]), np.zeros((0, 2)), np.array([[1.0]]), np.zeros((1, 4, 2)), 0.25)
    assert out.r[0] == pytest.approx(0.99 * 0.2 / (1 - 0.99 * 0.8))  # 0.952 (the PHD keeps 0.2)
    assert out.r[0] == pytest.approx(0.952, abs=5e-4)
    np.testing.assert_allclose(out.m, t.m)
    np.testing.assert_allclose(out.P, t.P)


def test_the_mixture_of_a_miss_and_a_detection_has_the_mixture_moments():
    P0 = np.eye(4) * 0.6
    t = _tracks([0.7], [0.0, 0.0, 0.2, 0.1], P0)
    z = np.array([[0.5, -0.3]])
    pd, var = 0.8, 0.25
    _, _, K = tb.track_likelihoods(t, z, var, 4.0)
    p = np.array([[0.35, 0.65]])
    out = tb.update_tracks(t, np.array([pd]), z, p, K, var)
    r_miss = 0.7 * 0.2 / (1 - 0.7 * 0.8)
    w0, w1 = 0.35 * r_miss, 0.65
    H = np.eye(2, 4)
    S = H @ P0 @ H.T + var * np.eye(2)
    Kr = P0 @ H.T @ np.linalg.inv(S)
    m1 = t.m[0] + Kr @ (z[0] - H @ t.m[0])
    P1 = (np.eye(4) - Kr @ H) @ P0
    a0, a1 = w0 / (w0 + w1), w1 / (w0 + w1)
    m = a0 * t.m[0] + a1 * m1
    P = a0 * (P0 + np.outer(t.m[0] - m, t.m[0] - m)) + a1 * (P1 + np.outer(m1 - m, m1 - m))
    assert out.r[0] == pytest.approx(w0 + w1)
    np.testing.assert_allclose(out.m[0], m, atol=1e-12)
    np.testing.assert_allclose(out.P[0], P, atol=1e-12)


def test_likelihood_is_the_innovation_gaussian_and_zero_beyond_the_gate():
    P0 = np.diag([0.3, 0.2, 1.0, 1.0])
    t = _tracks([1.0], [0.0, 0.0, 0.0, 0.0], P0)
    z = np.array([[0.4, -0.2], [5.0, 0.0]])
    g, S, _ = tb.track_likelihoods(t, z, 0.25, 4.0)
    from scipy.stats import multivariate_normal

    assert g[0, 0] == pytest.approx(multivariate_normal(mean=[0, 0], cov=S[0]).pdf(z[0]), rel=1e-12)
    assert g[0, 1] == 0.0  # 5 m away: far beyond 4 sigmas


def _lbp(psi, c, rounds):
    """Belief propagation as the team runs it: each round's eta, then the marginals of every row."""
    etas = tb.round_normalisers(psi, c, rounds)
    return tb.replayed_marginals(psi, etas), etas


@pytest.mark.parametrize("seed", range(6))
def test_belief_propagation_is_exact_on_a_tree(seed):
    rng = np.random.default_rng(seed)
    # One track and several measurements, then several tracks and one measurement: trees.
    for n, M in ((1, 4), (4, 1)):
        psi = rng.uniform(0.01, 5.0, (n, M))
        c = rng.uniform(0.01, 2.0, M)
        p, etas = _lbp(psi, c, 200)
        p_ref, free_ref = _exact_marginals(psi, c)
        np.testing.assert_allclose(p, p_ref, atol=1e-12)
        np.testing.assert_allclose(c / etas[-1], free_ref, atol=1e-12)
    # A chain: track 0 - z0 - track 1 - z1 - track 2 (no loop).
    psi = np.array([[2.0, 0.0], [1.5, 0.7], [0.0, 3.0]])
    c = np.array([0.4, 0.9])
    p, etas = _lbp(psi, c, 200)
    p_ref, free_ref = _exact_marginals(psi, c)
    np.testing.assert_allclose(p, p_ref, atol=1e-12)
    np.testing.assert_allclose(c / etas[-1], free_ref, atol=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_belief_propagation_is_close_to_the_exact_marginals_with_loops(seed):
    rng = np.random.default_rng(100 + seed)
    psi = rng.uniform(0.0, 3.0, (3, 3)) * (rng.random((3, 3)) < 0.8)
    c = rng.uniform(0.1, 1.0, 3)
    p, etas = _lbp(psi, c, 500)
    p_ref, free_ref = _exact_marginals(psi, c)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    assert np.max(np.abs(etas[-1] - etas[-2])) < 1e-13  # converged
    assert np.max(np.abs(p - p_ref)) < 0.08
    assert np.max(np.abs(c / etas[-1] - free_ref)) < 0.08


@pytest.mark.parametrize("seed", range(4))
def test_each_rounds_eta_lets_a_holder_replay_its_tracks_marginals(seed):
    """The sensing robot's rounds over all rows give the eta of the textbook iteration (every message of
    every track, written out here), and any subset of the rows replayed with those eta gets its rows of the
    marginals: a tree with 200 rounds reaches the exact ones."""
    rng = np.random.default_rng(seed)
    psi = rng.uniform(0.0, 3.0, (5, 4)) * (rng.random((5, 4)) < 0.7)
    c = rng.uniform(0.1, 1.0, 4)
    for rounds in (1, 3):
        mu = np.ones_like(psi)  # Williams & Lau 2014, Eqs. (30)-(31), message by message
        for _ in range(rounds):
            nu = np.array([[psi[i, j] / (1.0 + sum(psi[i, k] * mu[i, k] for k in range(4) if k != j))
                            for j in range(4)] for i in range(5)])
            mu = np.array([[1.0 / (c[j] + sum(nu[k, j] for k in range(5) if k != i)) for j in range(4)]
                           for i in range(5)])
        denom = 1.0 + (psi * mu).sum(axis=1, keepdims=True)
        p = np.concatenate([1.0 / denom, psi * mu / denom], axis=1)
        etas = tb.round_normalisers(psi, c, rounds)
        np.testing.assert_allclose(etas[-1], c + nu.sum(axis=0), rtol=1e-13)
        for rows in ([0, 3], [1, 2, 4]):
            np.testing.assert_allclose(tb.replayed_marginals(psi[rows], etas), p[rows], rtol=0, atol=1e-13)
    chain = np.array([[2.0, 0.0], [1.5, 0.7], [0.0, 3.0]])
    c = np.array([0.4, 0.9])
    p_ref, _ = _exact_marginals(chain, c)
    np.testing.assert_allclose(tb.replayed_marginals(chain[1:2], tb.round_normalisers(chain, c, 200)), p_ref[1:2],
                               atol=1e-12)


def test_new_tracks_take_the_undetected_density_given_the_measurement():
    g = GridGeometry(shape=(12, 14), resolution_m=1.0, origin_m=(0.0, 0.0))
    model = phdlib.PhdModel(geometry=g, p_d=0.8, noise_var_m2=0.25, clutter_rate=2.0)
    tomb = tb.TombModel()
    cells = np.arange(g.nx * g.ny, dtype=np.int64)
    rng = np.random.default_rng(3)
    D = rng.uniform(0.0, 0.01, cells.size)
    Z = np.array([[6.3, 5.6], [2.2, 9.1]])
    eta = np.array([0.05, 0.02])
    moments = tb.undetected_moments(model, cells, D, Z)
    out = tb.new_tracks(model, tomb, Z, moments, eta, step=7, sensor=2)
    centres = g.cell_to_world(g.unflat(cells))
    for j in range(2):
        w = np.array([D[k] * 0.8 * math.exp(-0.5 * np.sum((Z[j] - centres[k]) ** 2) / 0.25) / (2 * math.pi * 0.25)
                      if np.sum((Z[j] - centres[k]) ** 2) <= model.gate_radius_m**2 else 0.0
                      for k in range(cells.size)])
        lam = w.sum()
        mean = (w[:, None] * centres).sum(axis=0) / lam
        cov = sum(w[k] * np.outer(centres[k] - mean, centres[k] - mean) for k in range(cells.size)) / lam
        cov += np.eye(2) / 12.0
        assert moments[j, 0] == pytest.approx(lam, rel=1e-12)
        assert out.r[j] == pytest.approx(lam / eta[j], rel=1e-12)
        np.testing.assert_allclose(out.m[j], [*mean, 0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(out.P[j][:2, :2], cov, atol=1e-12)
        assert out.P[j][2, 2] == out.P[j][3, 3] == pytest.approx(tomb.new_speed_var_m2_s2)
    np.testing.assert_array_equal(out.label, [[7, 2, 0], [7, 2, 1]])
    # Moments are sums over cells: those of two halves add up to the whole's.
    halves = [tb.undetected_moments(model, cells[k::2], D[k::2], Z) for k in (0, 1)]
    np.testing.assert_allclose(halves[0] + halves[1], moments, rtol=1e-12, atol=1e-15)


def test_a_track_is_detectable_where_its_cell_is_in_view_and_its_cell_avoids_walls():
    g = GridGeometry(shape=(6, 8), resolution_m=1.0, origin_m=(0.0, 0.0))
    free = np.ones(48, bool)
    free[2 * 8 + 3] = False  # a wall cell at (ix 3, iy 2)
    fov = np.zeros(48, bool)
    fov[[2 * 8 + 2, 1 * 8 + 5]] = True
    t = _tracks([0.9, 0.9, 0.9, 0.9], [[3.5, 2.5, 0, 0], [5.2, 1.7, 0, 0], [0.5, 0.5, 0, 0], [-3.0, 9.0, 0, 0]],
                np.stack([np.eye(4)] * 4))
    cells = tb.track_cells(t, g, free)
    # In the wall: the first free neighbour in _NEAR's order, (0, -1) then (-1, 0): (3, 1) is free.
    assert cells.tolist() == [1 * 8 + 3, 1 * 8 + 5, 0, 5 * 8 + 0]  # the last: off the grid, clipped
    np.testing.assert_array_equal(tb.detection_probabilities(t, 0.8, g, free, fov), [0.0, 0.8, 0.0, 0.0])
    free[1 * 8 + 3] = False  # (3, 1) now a wall too: (2, 2) is next
    assert tb.track_cells(t, g, free)[0] == 2 * 8 + 2
    assert tb.detection_probabilities(t, 0.8, g, free, fov)[0] == 0.8


def test_a_track_too_spread_goes_back_into_the_undetected_intensity():
    g = GridGeometry(shape=(20, 20), resolution_m=1.0, origin_m=(0.0, 0.0))
    free = np.ones(400, bool)
    free[(np.arange(400) % 20) == 9] = False  # a wall along x = 9..10 m
    tomb = tb.TombModel(recycle_sigma_m=2.0)
    P_wide = np.diag([6.0, 2.0, 1.0, 1.0])  # sigma 2.45 m along x: recycled
    P_narrow = np.diag([3.0, 3.9, 1.0, 1.0])  # sigma 1.97 m: kept
    t = _tracks([0.8, 0.6], [[8.2, 10.4, 0, 0], [4.0, 4.0, 0, 0]], np.stack([P_wide, P_narrow]))
    kept, add = tb.recycle(t, tomb, g, free)
    np.testing.assert_array_equal(kept.label, t.label[1:])
    assert add.sum() == pytest.approx(0.8, rel=1e-12) and (add[~free] == 0).all()
    # By hand: the free cells within 3 sigmas, weighted by the Gaussian at their centres.
    half = 3 * math.sqrt(6.0)
    w = np.zeros(400)
    for k in np.flatnonzero(free):
        iy, ix = divmod(int(k), 20)
        if math.floor(8.2 - half) <= ix <= math.floor(8.2 + half) and math.floor(10.4 - half) <= iy <= math.floor(10.4 + half):
            dx, dy = ix + 0.5 - 8.2, iy + 0.5 - 10.4
            w[k] = math.exp(-0.5 * (dx * dx / 6.0 + dy * dy / 2.0))
    np.testing.assert_allclose(add, 0.8 * w / w.sum(), rtol=0, atol=1e-15)


def test_a_track_less_likely_than_recycle_below_goes_back_onto_its_gaussian():
    """A track of existence 0.05 (below 0.1) with a narrow covariance leaves 0.05 on the cells within 3
    sigmas of its mean, weighted by its Gaussian at their centres; one of 0.1 stays a track."""
    g = GridGeometry(shape=(20, 20), resolution_m=1.0, origin_m=(0.0, 0.0))
    free = np.ones(400, bool)
    P = np.diag([0.25, 0.25, 0.375, 0.375])  # a new track's: sigma 0.5 m
    t = _tracks([0.05, 0.1], [[5.3, 6.6, 0, 0], [12.0, 12.0, 0, 0]], np.stack([P, P]))
    kept, add = tb.recycle(t, tb.TombModel(recycle_below=0.1), g, free)
    np.testing.assert_array_equal(kept.label, t.label[1:])
    w = np.zeros(400)
    for k in range(400):
        iy, ix = divmod(k, 20)
        if 3 <= ix <= 6 and 5 <= iy <= 8:  # floor(5.3 -+ 1.5), floor(6.6 -+ 1.5)
            dx, dy = ix + 0.5 - 5.3, iy + 0.5 - 6.6
            w[k] = math.exp(-0.5 * (dx * dx + dy * dy) / 0.25)
    np.testing.assert_allclose(add, 0.05 * w / w.sum(), rtol=0, atol=1e-15)
    assert tb.recycle(t, tb.TombModel(recycle_below=0.0), g, free)[0].label.tolist() == t.label.tolist()


def test_a_constant_velocity_target_is_kept_through_misses_and_its_velocity_learnt():
    g = GridGeometry(shape=(60, 60), resolution_m=1.0, origin_m=(0.0, 0.0))
    free = np.ones((60, 60), bool)
    model = phdlib.PhdModel(geometry=g, p_d=0.8, noise_var_m2=0.25, clutter_rate=0.5)
    tomb = tb.TombModel()
    F, Q = tb.cv_matrices(1.0, tomb.accel_psd_m2_s3)
    kernel = phdlib.motion_kernel(model, free)
    rng = np.random.default_rng(5)
    tracks, D = tb.Tracks.empty(), phdlib.prior_grid(model, free).ravel()
    all_cells = np.arange(3600)
    x, v = np.array([10.0, 12.0]), np.array([0.6, 0.3])
    lowest, velocities = 1.0, []
    for k in range(60):
        x = x + v
        seen = k not in (24, 30, 31, 38, 45, 52)  # single misses, and two in a row at 30-31
        Z = (x + rng.normal(0, 0.5, 2))[None] if seen else np.zeros((0, 2))
        tracks, D = tb.predict(model, tomb, tracks, D, free, kernel, F, Q)
        tracks, D = tb.scan_update(model, tomb, tracks, D, free.ravel(), all_cells, Z, k)
        if k >= 20:
            best = int(np.argmax(tracks.r))
            lowest = min(lowest, tracks.r[best])
            velocities.append(tracks.m[best, 2:])
    est = tb.estimates(tracks, tomb)
    assert len(est) == 1
    assert np.linalg.norm(est[0] - x) < 1.0
    np.testing.assert_allclose(np.mean(velocities, axis=0), v, atol=0.1)
    assert lowest > 0.5  # reported through the two misses (the PHD would keep 0.04 of the mass)


@pytest.mark.parametrize("field, value", [("accel_psd_m2_s3", 0.0), ("track_survival", 1.5), ("report_above", 1.0),
                                          ("recycle_below", -0.1), ("lbp_rounds", 0), ("gate_sigmas", float("nan"))])
def test_impossible_settings_are_refused_by_name(field, value):
    with pytest.raises(ConfigError) as e:
        tb.TombModel(**{field: value})
    assert field in str(e.value)


@pytest.mark.parametrize("seed", range(4))
def test_robots_holding_parts_of_the_tracks_and_cells_get_the_centralised_scan_by_exchanging_sums(seed):
    """The scan update split among robots: each holds some tracks and some cells of the undetected intensity,
    and sends the moments of its cells per measurement and the association rows of its tracks; the sensing
    robot sums the moments, runs the rounds of belief propagation over the rows (each round's eta) and
    opens the first detections' tracks; each robot replays the rounds for its own tracks with those eta.
    Equal to the centralised update."""
    rng = np.random.default_rng(seed)
    g = GridGeometry(shape=(30, 30), resolution_m=1.0, origin_m=(0.0, 0.0))
    model = phdlib.PhdModel(geometry=g, p_d=0.8, noise_var_m2=0.25, clutter_rate=1.5)
    rounds = 3
    tomb = tb.TombModel(lbp_rounds=rounds)
    free = np.ones(900, bool)
    fov = np.flatnonzero((np.arange(900) % 30) < 20)
    n = 8
    m = np.column_stack([rng.uniform(2, 18, n), rng.uniform(2, 28, n), rng.normal(0, 0.5, (n, 2))])
    P = np.stack([np.diag(rng.uniform(0.1, 0.6, 4)) for _ in range(n)])
    tracks = tb.Tracks(rng.uniform(0.2, 1.0, n), m, P,
                       np.stack([np.zeros(n, np.int64), np.zeros(n, np.int64), np.arange(n)], axis=1))
    Z = np.concatenate([m[:5, :2] + rng.normal(0, 0.5, (5, 2)), rng.uniform(0, 20, (3, 2))])
    D = rng.uniform(0, 0.003, 900)
    central, und_c = tb.scan_update(model, tomb, tracks, D, free, fov, Z, step=4)

    area = fov.size * model.cell_area_m2
    kappa = model.clutter_rate / area
    owner_track = rng.integers(0, 3, n)  # three robots
    owner_cell = rng.integers(0, 3, 900)
    fov_mask = np.zeros(900, bool)
    fov_mask[fov] = True
    parts = []
    for k in range(3):
        mine = tracks.select(owner_track == k)
        pd = tb.detection_probabilities(mine, model.p_d, g, free, fov_mask)
        lik, _, K = tb.track_likelihoods(mine, Z, model.noise_var_m2, tomb.gate_sigmas)
        cells = fov[owner_cell[fov] == k]
        parts.append(dict(tracks=mine, pd=pd, K=K, psi=tb.association_weights(mine, pd, lik),
                          moments=tb.undetected_moments(model, cells, D[cells], Z)))
    rows = np.concatenate([p["psi"][p["psi"].any(axis=1)] for p in parts])  # the shares' rows
    etas = tb.round_normalisers(rows, kappa + sum(p["moments"][:, 0] for p in parts), rounds)  # the sensing robot
    assert etas.shape == (rounds, len(Z)) and len(rows) < n  # (a track far from every measurement sends no row)
    updated = [tb.update_tracks(p["tracks"], p["pd"], Z, tb.replayed_marginals(p["psi"], etas), p["K"],
                                model.noise_var_m2) for p in parts]
    born = tb.new_tracks(model, tomb, Z, sum(p["moments"] for p in parts), etas[-1], step=4)  # the sensing robot
    team = tb.Tracks.concat([*updated, born])
    team = team.select(team.r >= tomb.prune_below)
    np.testing.assert_array_equal(team.label, central.label)
    np.testing.assert_allclose(team.r, central.r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(team.m, central.m, rtol=0, atol=1e-11)
    np.testing.assert_allclose(team.P, central.P, rtol=0, atol=1e-11)
    assert len(born) > 0 and len(central) > n  # the scan opened tracks
