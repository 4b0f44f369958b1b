"""The lidar-like sensor: field of view, what each seen cell is, detections.

Field of view F_i (paper Sec. II): the cells whose centre lies within the
sensor range ``r`` of the robot at ``q`` and whose centre can be reached from
``q`` by a straight segment that passes through no occupied cell other than
the cell itself (so wall faces are seen, what is behind them is not). The
robot's own cell is always seen. See ``world.raycast`` for "passes through".

Detections (paper Sec. IV): each target whose cell is a *free* cell of F_i
is detected with probability ``p_d`` (0.8); a detection is the true
position plus Gaussian noise of covariance ``noise_var_m2 * I`` (0.25 m^2).
False alarms: a Poisson number with mean ``clutter_rate`` per scan, uniform
over the free cells of F_i. The paper does not state its clutter rate; we
use 0.1 per scan by default (configurable), so the filter's clutter
intensity is ``kappa = clutter_rate / area(free F_i)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol import paper
from protocol.errors import ConfigError
from protocol.grid import FREE, GridGeometry
from world.raycast import segment_cells

__all__ = ["SensorModel", "field_of_view", "detect"]


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the isotropic range sensor (paper Sec. IV)."""

    range_m: float = paper.SENSOR_RANGE_M  # sensing radius r [m]
    p_d: float = paper.P_D  # detection probability inside the field of view
    noise_var_m2: float = paper.NOISE_VAR_M2  # measurement covariance sigma^2 per axis [m^2]
    clutter_rate: float = paper.CLUTTER_RATE  # expected false alarms per scan

    def __post_init__(self) -> None:
        if not (np.isfinite(self.range_m) and self.range_m > 0):
            raise ConfigError(f"must be > 0, got {self.range_m!r}", "sensor.range_m")
        if not (0.0 <= self.p_d <= 1.0):
            raise ConfigError(f"must be in [0, 1], got {self.p_d!r}", "sensor.p_d")
        if not (np.isfinite(self.noise_var_m2) and self.noise_var_m2 > 0):
            raise ConfigError(f"must be > 0, got {self.noise_var_m2!r}", "sensor.noise_var_m2")
        if not (np.isfinite(self.clutter_rate) and self.clutter_rate >= 0):
            raise ConfigError(f"must be >= 0, got {self.clutter_rate!r}", "sensor.clutter_rate")


def _candidates(geometry: GridGeometry, q_m: np.ndarray, range_m: float) -> np.ndarray:
    """(ix, iy) of on-grid cells whose centre is within ``range_m`` of ``q_m``."""
    res = geometry.resolution_m
    ixq, iyq = geometry.world_to_cell(q_m)
    k = int(np.ceil(range_m / res)) + 1
    xs = np.arange(max(ixq - k, 0), min(ixq + k + 1, geometry.nx))
    ys = np.arange(max(iyq - k, 0), min(iyq + k + 1, geometry.ny))
    gx, gy = np.meshgrid(xs, ys)
    cells = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    centres = geometry.cell_to_world(cells)
    near = np.sum((centres - q_m) ** 2, axis=1) <= range_m**2
    own = (cells[:, 0] == ixq) & (cells[:, 1] == iyq)
    return cells[near | own]


def field_of_view(occupied: np.ndarray, geometry: GridGeometry, q_m, range_m: float) -> np.ndarray:
    """Flat indices (sorted, int64) of the cells the sensor at ``q_m`` sees.

    ``occupied[iy, ix]`` blocks the view. ``q_m`` must be on the grid.
    """
    q_m = np.asarray(q_m, dtype=float)
    ixy_q = geometry.world_to_cell(q_m)
    if not geometry.inside(ixy_q):
        raise ConfigError(f"sensor position {q_m.tolist()} is off the map", "q_m")
    cand = _candidates(geometry, q_m, range_m)
    res = geometry.resolution_m
    a_u = (q_m - np.asarray(geometry.origin_m)) / res
    b_u = cand + 0.5
    ix, iy, valid = segment_cells(np.broadcast_to(a_u, b_u.shape), b_u)
    # A cell blocks a ray when it is occupied and is not the ray's own end cell.
    is_end = (ix == cand[:, :1]) & (iy == cand[:, 1:])
    blocks = valid & ~is_end & occupied[np.clip(iy, 0, geometry.ny - 1), np.clip(ix, 0, geometry.nx - 1)]
    seen = cand[~blocks.any(axis=1)]
    return np.sort(geometry.flat(seen))


def detect(
    rng: np.random.Generator,
    model: SensorModel,
    geometry: GridGeometry,
    cells: np.ndarray,
    fov_flat: np.ndarray,
    target_positions_m: np.ndarray,
) -> np.ndarray:
    """One scan's measurement set Z (M, 2) [m]: noisy detections, then clutter.

    Uses ``rng`` in a fixed order (detection draws, noise, clutter count,
    clutter cells, positions in cells) so a seed reproduces the scan.
    """
    fov_flat = np.asarray(fov_flat, dtype=np.int64)
    states = cells.ravel()[fov_flat]
    free_fov = fov_flat[states == FREE]
    targets = np.asarray(target_positions_m, dtype=float).reshape(-1, 2)
    ixy = geometry.world_to_cell(targets)
    on = geometry.inside(ixy)
    flat_t = np.where(on, geometry.flat(np.where(on[:, None], ixy, 0)), -1)
    in_view = np.isin(flat_t, free_fov)
    detected = in_view & (rng.random(len(targets)) < model.p_d)
    sigma = np.sqrt(model.noise_var_m2)
    z_true = targets[detected] + rng.normal(0.0, sigma, size=(int(detected.sum()), 2))
    n_clutter = int(rng.poisson(model.clutter_rate)) if len(free_fov) else 0
    pick = free_fov[rng.integers(0, len(free_fov), size=n_clutter)] if n_clutter else np.zeros(0, np.int64)
    z_clutter = geometry.cell_to_world(geometry.unflat(pick)) + (rng.random((n_clutter, 2)) - 0.5) * geometry.resolution_m
    return np.concatenate([z_true, z_clutter.reshape(-1, 2)], axis=0)
