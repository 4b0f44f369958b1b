"""The paper's mission with every robot core under the in-memory router, and the world's pure modules.

No processes, no network. :class:`InMemoryRun` steps a mission by hand (tests,
``scout bench robot``); :func:`run_inmemory` is the in-memory engine of
``scout run`` and of studies, with the process engine's outputs.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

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

    @classmethod
    def create(cls, world: World, config: RobotConfig | None = None) -> "InMemoryRun":
        cores = {i: RobotCore(i, world.geometry, config) for i in world.robots}
        return cls(world, InMemoryRouter(cores))

    def redo(self, dead: list[int]) -> dict:
        """The step's next try without the robots ``dead`` (what the world process does): its readings."""
        for i in dead:
            self.world.retire(i)
        self.world.redo_step()
        return {i: self.world.reading(i) for i in self.router.cores}

    def step(self, ospa_c_m: float = 10.0, ospa_p: float = 1.0) -> StepMetrics:
        w, r = self.world, self.router
        for i in w.robots:
            if i not in r.cores:
                w.retire(i)  # died (router.kill): it no longer senses or moves
        readings = {i: w.reading(i) for i in r.cores}
        results = r.run_step(readings, redo=self.redo)
        est = np.concatenate([res.estimates.positions_m for res in results.values()] or [np.zeros((0, 2))])
        truth = w.targets.positions_m
        m = StepMetrics(time_s=w.time_s, explored=w.explored_fraction(), ospa_m=ospa(truth, est, ospa_c_m, ospa_p),
                        true_count=len(truth), est_count=len(est),
                        strategies=dict(Counter(res.strategy for res in results.values())))
        self.metrics.append(m)
        w.advance({i: res.command.waypoint_m for i, res in results.items()})
        return m


def run_inmemory(sc, out: Path) -> dict:
    """``scout run --engine inmemory``: the mission with every robot core in this process.

    The world and the robots are built exactly as the world and robot
    processes build them, from the scenario file this writes; the robot
    cores talk through the in-memory router (every message through the real
    codec), and the supervisor's :class:`~deploy.monitor.Monitor` evaluates
    the same ground truth, estimates and statuses. So ``metrics.csv`` and
    ``targets.csv`` are byte-identical to the process engine's for the same
    scenario. There is no recording and no process: process and message
    faults are refused.
    """
    from dataclasses import asdict

    from deploy import scenario as scen
    from deploy.maps import fleet_starts, load_map
    from deploy.monitor import CsvSink, Monitor
    from deploy.run import _finite, _json_default, code_version
    from protocol import codec, keys
    from protocol.errors import ConfigError

    sc, mission_map = scen.resolve_map(sc)
    if sc.faults.specs:
        raise ConfigError(f"the in-memory engine injects no faults, got {list(sc.faults.specs)}", "faults")
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(sc.to_toml())
    sc = scen.load(out / "scenario.toml")  # what every process of the process engine reads
    m = sc.mission
    grid = load_map(m.map, m.resolution_m, m.start_m)
    world = World(grid, fleet_starts(grid, m.robots), sc.world_config(), seed=m.seed)
    cores = {i: RobotCore(i, grid.geometry, sc.robot_config()) for i in world.robots}
    router = InMemoryRouter(cores)
    csv_sink = CsvSink(out)
    mon = Monitor(sc, sinks=[csv_sink])
    run_id = f"inmemory{m.seed}"
    code = code_version()
    t0 = time.perf_counter()
    try:
        for _ in range(sc.steps):
            mon.on_truth(keys.truth_key(run_id), codec.encode(world.truth()))
            results = router.run_step({i: world.reading(i) for i in sorted(cores)})
            for i, r in results.items():
                mon.on_estimates(keys.est_key(run_id, i), codec.encode(r.estimates))
                status = cores[i].status(*router.sent.get(i, (0, 0)))
                mon.on_status(keys.status_key(run_id, i), codec.encode(status))
            world.advance({i: r.command.waypoint_m for i, r in results.items()})
        mon.on_truth(keys.truth_key(run_id), codec.encode(world.truth()))
    finally:
        csv_sink.close()
        wall = time.perf_counter() - t0
        summary = {
            "scenario": {"mission": asdict(m), "world": asdict(sc.world), "robot": asdict(sc.robot_config())},
            "code": code,
            "engine": "inmemory",
            "seed": m.seed,
            "interrupted": False,
            "stalled": None,
            "failed": None,
            "map": mission_map.report(),
            **mon.summary(),
            "wall_time_s": wall,
            "sim_time_s": mon.records[-1].time_s if mon.records else 0.0,
            "speed_vs_real_time": (mon.records[-1].time_s / wall) if mon.records and wall > 0 else 0.0,
        }
        (out / "summary.json").write_text(json.dumps(_finite(summary), indent=2, default=_json_default,
                                                     allow_nan=False))
    return summary
