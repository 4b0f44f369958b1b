"""Ground-truth targets: random motion that never crosses walls, birth and death.

Targets (paper Sec. IV) move with random velocities below ``max_speed_mps``
(1.5 m/s) in random directions and change direction at random (on average
every ``1 / turn_rate_per_s`` seconds). A move that would enter a blocked
cell is replaced by a fresh random velocity (up to ``_RETRIES`` tries), else
the target waits this step. Optional birth (Poisson, uniform over the
reachable free space) and death (per-target probability per second) let the
number of targets change over time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol import paper
from protocol.errors import ConfigError
from protocol.grid import GridGeometry
from world.motion import clear_fraction

_RETRIES = 4


@dataclass(frozen=True)
class TargetModel:
    """How the ground-truth targets behave."""

    count: int = 20  # initial number of targets
    max_speed_mps: float = paper.TARGET_MAX_SPEED_MPS  # speeds are uniform in [0, max) [m/s]
    turn_rate_per_s: float = 0.1  # mean rate of random direction changes [1/s]
    static: bool = False  # targets never move
    birth_rate_per_s: float = 0.0  # expected new targets per second
    death_prob_per_s: float = 0.0  # per-target probability of vanishing per second

    def __post_init__(self) -> None:
        if not (isinstance(self.count, int) and self.count >= 0):
            raise ConfigError(f"must be an integer >= 0, got {self.count!r}", "targets.count")
        for name in ("max_speed_mps", "turn_rate_per_s", "birth_rate_per_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"must be >= 0, got {v!r}", f"targets.{name}")
        if not (0.0 <= self.death_prob_per_s <= 1.0):
            raise ConfigError(f"must be in [0, 1], got {self.death_prob_per_s!r}", "targets.death_prob_per_s")


def uniform_free_points(rng: np.random.Generator, geometry: GridGeometry, free_flat: np.ndarray, n: int) -> np.ndarray:
    """``n`` points uniform over the union of the given free cells [m]."""
    if n == 0:
        return np.zeros((0, 2))
    pick = free_flat[rng.integers(0, len(free_flat), size=n)]
    centres = geometry.cell_to_world(geometry.unflat(pick))
    return centres + (rng.random((n, 2)) - 0.5) * geometry.resolution_m


@dataclass
class Targets:
    """Mutable ground-truth target set: ids, positions [m], velocities [m/s]."""

    model: TargetModel
    geometry: GridGeometry
    blocked: np.ndarray  # cells targets may not enter
    free_flat: np.ndarray  # flat indices of the reachable free cells (birth region)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    velocities_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    next_id: int = 0

    @classmethod
    def spawn(cls, rng: np.random.Generator, model: TargetModel, geometry: GridGeometry,
              blocked: np.ndarray, free_flat: np.ndarray) -> "Targets":
        t = cls(model, geometry, blocked, np.asarray(free_flat, dtype=np.int64))
        t._add(rng, model.count)
        return t

    def _random_velocities(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.model.static or n == 0:
            return np.zeros((n, 2))
        speed = rng.random(n) * self.model.max_speed_mps
        heading = rng.random(n) * 2 * np.pi
        return np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=-1)

    def _add(self, rng: np.random.Generator, n: int) -> None:
        pos = uniform_free_points(rng, self.geometry, self.free_flat, n)
        vel = self._random_velocities(rng, n)
        self.ids = np.concatenate([self.ids, np.arange(self.next_id, self.next_id + n, dtype=np.int64)])
        self.positions_m = np.concatenate([self.positions_m, pos])
        self.velocities_mps = np.concatenate([self.velocities_mps, vel])
        self.next_id += n

    def step(self, rng: np.random.Generator, dt_s: float) -> None:
        """Advance the targets by ``dt_s`` seconds (death, motion, birth, in that order)."""
        m = self.model
        if m.death_prob_per_s > 0 and len(self.ids):
            keep = rng.random(len(self.ids)) >= min(1.0, m.death_prob_per_s * dt_s)
            self.ids, self.positions_m, self.velocities_mps = self.ids[keep], self.positions_m[keep], self.velocities_mps[keep]
        n = len(self.ids)
        if not m.static and n:
            turn = rng.random(n) < min(1.0, m.turn_rate_per_s * dt_s)
            self.velocities_mps[turn] = self._random_velocities(rng, int(turn.sum()))
            pending = np.arange(n)
            for _ in range(_RETRIES + 1):
                a = self.positions_m[pending]
                b = a + self.velocities_mps[pending] * dt_s
                ok = clear_fraction(self.blocked, self.geometry, a, b) >= 1.0
                self.positions_m[pending[ok]] = b[ok]
                pending = pending[~ok]
                if not len(pending):
                    break
                self.velocities_mps[pending] = self._random_velocities(rng, len(pending))
        if m.birth_rate_per_s > 0:
            self._add(rng, int(rng.poisson(m.birth_rate_per_s * dt_s)))
