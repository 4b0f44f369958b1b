"""The paper's mission with every robot core under the in-memory router, and the world's pure modules.

No processes, no network: used by tests and by ``scout bench robot`` to
measure the robot's per-step cost and the mission's outcome.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from agents.config import RobotConfig
from agents.core import RobotCore
from agents.router import InMemoryRouter
from world.metrics import ospa
from world.sim import World


@dataclass
class StepMetrics:
    time_s: float
    explored: float
    ospa_m: float
    true_count: int
    est_count: int
    strategies: dict[int, int]


@dataclass
class InMemoryRun:
    world: World
    router: InMemoryRouter
    metrics: list[StepMetrics] = field(default_factory=list)
    core_seconds: list[float] = field(default_factory=list)  # wall time of all cores per step

    @classmethod
    def create(cls, world: World, config: RobotConfig | None = None) -> "InMemoryRun":
        cores = {i: RobotCore(i, world.geometry, config) for i in world.robots}
        return cls(world, InMemoryRouter(cores))

    def step(self, ospa_c_m: float = 10.0, ospa_p: float = 1.0) -> StepMetrics:
        w, r = self.world, self.router
        for i in w.robots:
            if i not in r.cores:
                w.retire(i)  # died (router.kill): it no longer senses or moves
        readings = {i: w.reading(i) for i in r.cores}
        t = time.perf_counter()
        results = r.run_step(readings)
        self.core_seconds.append(time.perf_counter() - t)
        est = np.concatenate([res.estimates.positions_m for res in results.values()] or [np.zeros((0, 2))])
        truth = w.targets.positions_m
        m = StepMetrics(time_s=w.time_s, explored=w.explored_fraction(), ospa_m=ospa(truth, est, ospa_c_m, ospa_p),
                        true_count=len(truth), est_count=len(est),
                        strategies=dict(Counter(res.strategy for res in results.values())))
        self.metrics.append(m)
        w.advance({i: res.command.waypoint_m for i, res in results.items()})
        return m
