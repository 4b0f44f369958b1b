"""The oracle: the floor of the tracking error, a tracker whose detection, clutter and association are perfect.

Pure functions, no I/O.

The oracle measures every target in every step, with the sensor's noise
(covariance ``noise_var_m2 * I``), and filters each target by a
constant-velocity Kalman filter on its true associations. Its OSPA
(:mod:`world.metrics`) over a run's true tracks is the floor that the
study (``scout experiment``) and the benchmarks (``scout bench tracking``,
``scout bench phd-floor``) compare with. With ``p_d < 1`` it misses
measurements as the sensor does and predicts through them: a tracker that
never loses a missed target.

The state of a target is ``x = (x, y, vx, vy)``; with ``dt`` the step and
``q`` the acceleration's spectral density per axis::

    F = [[I, dt I], [0, I]]
    Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]
    H = [I, 0],   R = noise_var_m2 I
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ORACLE_ACCEL_PSD", "oracle_estimates"]

#: The oracle's Kalman filter: white-noise acceleration of this spectral density per axis [m^2/s^3]. The
#: targets keep a random velocity (speed uniform below 1.5 m/s, so E|v|^2 = 0.75 m^2/s^2) and draw a new
#: one at 0.1 per second: E|dv|^2 = 2 * 0.75 per change, 0.15 m^2/s^3 in all, 0.075 per axis.
ORACLE_ACCEL_PSD = 0.075


def oracle_estimates(tracks: dict[int, tuple[np.ndarray, np.ndarray]], noise_var_m2: float, dt_s: float,
                     rng: np.random.Generator, accel_psd: float = ORACLE_ACCEL_PSD,
                     p_d: float = 1.0) -> dict[float, np.ndarray]:
    """The floor: every target measured in every step (noise covariance ``noise_var_m2`` I), each filtered by
    a constant-velocity Kalman filter on its true associations. Returns {time_s: (K, 2) estimates}.

    ``tracks``: the true tracks, id -> (times (T,), positions (T, 2)).
    With ``p_d < 1`` each measurement after a track's first is missed with probability ``1 - p_d`` (drawn
    after the noise), and the filter predicts through the miss: a tracker that never loses a missed target."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt_s
    q1 = accel_psd * np.array([[dt_s**3 / 3, dt_s**2 / 2], [dt_s**2 / 2, dt_s]])
    Q = np.zeros((4, 4))
    Q[np.ix_([0, 2], [0, 2])] = q1
    Q[np.ix_([1, 3], [1, 3])] = q1
    H = np.eye(2, 4)
    R = noise_var_m2 * np.eye(2)
    out: dict[float, list] = {}
    for tid in sorted(tracks):
        times, pos = tracks[tid]
        z = pos + rng.normal(0.0, math.sqrt(noise_var_m2), pos.shape)
        seen = rng.random(len(pos)) < p_d if p_d < 1.0 else np.ones(len(pos), bool)
        x = np.array([z[0, 0], z[0, 1], 0.0, 0.0])
        P = np.diag([noise_var_m2, noise_var_m2, 1.0, 1.0])  # speed below 1.5 m/s: about 1 m/s a priori
        for k, t in enumerate(times):
            if k:
                x, P = F @ x, F @ P @ F.T + Q
            if k and seen[k]:
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                x = x + K @ (z[k] - H @ x)
                P = (np.eye(4) - K @ H) @ P
            out.setdefault(float(t), []).append(x[:2].copy())
    return {t: np.array(v) for t, v in out.items()}
