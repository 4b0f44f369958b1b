"""The paper's mission with every robot core under the in-memory router, and the world's pure modules.

No processes, no network. :class:`InMemoryRun` steps a mission by hand (tests,
``scout bench robot``); :func:`run_inmemory` is the in-memory engine of
``scout run`` and of studies, with the process engine's outputs.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.config import RobotConfig
from agents.core import RobotCore
from agents.geodesic import GraphCache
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
    def create(cls, world: World, config: RobotConfig | None = None, share_graphs: bool = True) -> "InMemoryRun":
        """The run of ``world``'s robots; their cores share one graph cache (``agents.geodesic.GraphCache``)
        unless ``share_graphs`` is False (each then has its own, as a robot alone in its process)."""
        graphs = GraphCache() if share_graphs else None
        cores = {i: RobotCore(i, world.geometry, config, graphs) for i in world.robots}
        return cls(world, InMemoryRouter(cores))

    def redo(self, dead: list[int]) -> dict:
        """The step's next try without the robots ``dead`` (what the world process does): its readings."""
        for i in dead:
            self.world.retire(i)
        self.world.redo_step()
        return {i: self.world.reading(i) for i in self.router.cores}

    def readings(self) -> dict:
        """The readings of a new step; robots that died (router.kill) after their last step are retired first:
        they no longer sense or move."""
        for i in [i for i in self.world.robots if i not in self.router.cores]:
            self.world.retire(i)
        return {i: self.world.reading(i) for i in self.router.cores}

    def step(self, ospa_c_m: float = 10.0, ospa_p: float = 1.0) -> StepMetrics:
        w, r = self.world, self.router
        results = r.run_step(self.readings(), redo=self.redo)
        est = np.concatenate([res.estimates.positions_m for res in results.values()] or [np.zeros((0, 2))])
        truth = w.targets.positions_m
        m = StepMetrics(time_s=w.time_s, explored=w.explored_fraction(), ospa_m=ospa(truth, est, ospa_c_m, ospa_p),
                        true_count=len(truth), est_count=len(est),
                        strategies=dict(Counter(res.strategy for res in results.values())))
        self.metrics.append(m)
        w.advance({i: res.command.waypoint_m for i, res in results.items()})
        return m


@dataclass
class InMemoryKills:
    """The scenario's kills (``kill``, ``kill-random``), carried out under the in-memory router.

    A kill of step ``S`` acts at a delivery of that step drawn, from the
    faults' own seeded generator, uniformly among as many deliveries as the
    previous step had (the first delivery in step 0), as the process engine
    draws a moment inside the previous step's wall time. A step that is over
    before that moment ends with the robot still alive: it is killed then,
    having finished the step, so the step stands and it is retired from the
    next (a process killed after its command). With no processes, a kill
    takes that one robot only. What was done is listed in ``done``.
    """

    faults: list  # (kind, robot, step, seconds), by step
    seed: int
    done: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._pending: list[tuple[int, int]] = []  # (delivery count, robot) of this step's kills
        self._step = -1
        self._step_began = 0  # router.delivered when this step began

    def begin_step(self, step: int, router: InMemoryRouter) -> None:
        """Step ``step`` begins: draw the moments of its kills."""
        span = max(1, router.delivered - self._step_began) if step > 0 else 1
        self._step, self._step_began = step, router.delivered
        self._pending = [(router.delivered + 1 + int(self._rng.uniform(0.0, span)), robot)
                         for _kind, robot, at, _s in self.faults if at == step]

    def on_delivery(self, router: InMemoryRouter, count: int) -> None:
        for at, robot in [p for p in self._pending if p[0] <= count]:
            self._pending.remove((at, robot))
            self._kill(router, robot, count)

    def end_step(self, router: InMemoryRouter) -> None:
        """The step is over: its kills whose moment never came act now."""
        for _at, robot in self._pending:
            self._kill(router, robot, router.delivered)
        self._pending = []

    def _kill(self, router: InMemoryRouter, robot: int, count: int) -> None:
        if robot not in router.cores:
            self.done.append(dict(kind="kill", robot=robot, step=self._step, result="already dead"))
            return
        router.kill(robot)
        self.done.append(dict(kind="kill", robot=robot, step=self._step, planned_step=self._step,
                              delivery=count - self._step_began))


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) stopped an in-memory run; its outputs so far are written, and ``summary`` is what
    ``summary.json`` holds (``"interrupted": true``). A ``KeyboardInterrupt``: a loop of runs stops too."""

    def __init__(self, summary: dict) -> None:
        super().__init__(f"interrupted after {summary.get('steps_evaluated', 0)} step(s)")
        self.summary = summary


class _StopRequest:
    """Ctrl-C and SIGTERM during a run (main thread only): the first asks the step loop to stop after the
    step in progress (``requested``), and puts the earlier handlers back, so that a second one acts at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested = False
        self._old: dict | None = None

    def __enter__(self) -> "_StopRequest":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.getsignal(s) for s in self.SIGNALS}
            for s in self.SIGNALS:
                signal.signal(s, self._on_signal)
        return self

    def _on_signal(self, signum, frame) -> None:
        self.requested = True
        self._restore()

    def _restore(self) -> None:
        old, self._old = self._old, None
        for s, handler in (old or {}).items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)

    def __exit__(self, *exc) -> None:
        self._restore()


class _Progress:
    """The process engine's progress line (``deploy.run._supervise``): every 0.5 s on a terminal, rewritten
    in place, every 10 s otherwise, from the first evaluated step. By the wall clock: for the eyes only."""

    def __init__(self, steps: int, dt_s: float) -> None:
        self.steps, self.dt_s = steps, dt_s
        self.tty = sys.stdout.isatty()
        self.t0 = time.perf_counter()
        self.last = -math.inf

    def show(self, records: list) -> None:
        from deploy.monitor import progress_line

        now = time.perf_counter()
        if records and now - self.last > (0.5 if self.tty else 10.0):
            self.last = now
            line = progress_line(records[-1], self.steps, self.dt_s, now - self.t0, 0.0)
            print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", flush=True)

    def close(self) -> None:
        if self.tty and self.last > -math.inf:
            print(flush=True)  # the line rewritten in place ends


def run_inmemory(sc, out: Path, force: bool = False) -> dict:
    """``scout run --engine inmemory``: the mission with every robot core in this process.

    The world and the robots are built exactly as the world and robot
    processes build them, from the scenario file this writes; the robot
    cores talk through the in-memory router (every message through the real
    codec), and the supervisor's :class:`~deploy.monitor.Monitor` evaluates
    the same ground truth, estimates and statuses. So ``metrics.csv`` and
    ``targets.csv`` are byte-identical to the process engine's for the same
    scenario, and for the same deaths: kills are carried out at a delivery
    inside their step (:class:`InMemoryKills`), and a robot that dies
    before it finished its step makes the step be tried again without it,
    as the world does. The monitor audits the neighbour traffic as the
    supervisor does (every message, or the sampled steps). There is no
    recording and no process: freezes and message faults (which act on
    processes and the network) are refused. As in the process engine, ``out``
    holds this run alone (an earlier run there is refused unless ``force``
    replaces it), and a robot lost without an injected fault is named in the
    summary's ``"failed"``.

    As the process engine's supervisor does, it prints a progress line
    (:func:`~deploy.monitor.progress_line`) every 0.5 s on a terminal, every
    10 s otherwise (by the wall clock: printing changes no result). Ctrl-C or
    SIGTERM stops the run after the step in progress (a second one, at once):
    the steps done are written (``metrics.csv``, ``targets.csv``,
    ``summary.json`` with ``"interrupted": true``), then :class:`RunInterrupted`
    (a ``KeyboardInterrupt``: ``scout run`` exits with 130) carries the summary.
    """

    from deploy.run import write_summary

    sc, mission_map = _claim(sc, out, force)
    mission = _Mission.build(sc, out)
    t0, cpu0 = time.perf_counter(), time.process_time()
    interrupted = False
    try:
        interrupted = mission.run_steps()
    except KeyboardInterrupt:  # a second Ctrl-C, in the middle of a step: what was evaluated is written
        interrupted = True
        raise
    finally:
        mission.progress.close()
        mission.csv_sink.close()
        summary = mission.summary(mission_map, time.perf_counter() - t0, time.process_time() - cpu0, interrupted)
        write_summary(out, summary)
    if interrupted:
        print(f"scout run: interrupted after {len(mission.mon.records)} step(s); what was done so far: "
              f"{out}/summary.json, metrics.csv, targets.csv", file=sys.stderr, flush=True)
        raise RunInterrupted(summary)
    return summary


def _claim(sc, out: Path, force: bool):
    """The scenario as every process of the process engine reads it (written to ``out``), and its map."""
    from deploy import scenario as scen
    from deploy.run import claim_output_folder
    from protocol.errors import ConfigError

    sc, mission_map = scen.resolve_map(sc)
    f = sc.faults
    if f.freezes or f.messages.active:
        raise ConfigError(f"the in-memory engine carries out kills only (no processes to freeze, no network "
                          f"to fault), got {list(f.specs)}", "faults")
    claim_output_folder(out, force)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(sc.to_toml())
    return scen.load(out / "scenario.toml"), mission_map


@dataclass
class _Mission:
    """One in-memory mission: the world, the cores behind the router, the kills and the monitor."""

    sc: object
    world: World
    cores: dict
    router: InMemoryRouter
    kills: InMemoryKills
    mon: object
    csv_sink: object
    run: InMemoryRun
    progress: _Progress
    run_id: str
    robot_steps: int = 0
    failed_world: str = ""  # why the world could not go on (every robot died)

    @classmethod
    def build(cls, sc, out: Path) -> _Mission:
        from deploy.maps import fleet_starts, load_map
        from deploy.monitor import CsvSink, Monitor

        m = sc.mission
        grid = load_map(m.map, m.resolution_m, m.start_m)
        world = World(grid, fleet_starts(grid, m.robots, m.deployment), sc.world_config(), seed=m.seed)
        graphs = GraphCache()  # the cores share graphs and fields (a memo: results are the same)
        cores = {i: RobotCore(i, grid.geometry, sc.robot_config(), graphs, team_size=m.robots) for i in world.robots}
        kills = InMemoryKills(sc.faults.process_faults(m.robots, sc.steps, sc.faults_seed), sc.faults_seed)
        router = InMemoryRouter(dict(cores), on_delivery=kills.on_delivery)  # (a kill takes a core out of it)
        csv_sink = CsvSink(out)
        mission = cls(sc, world, cores, router, kills, Monitor(sc, sinks=[csv_sink]), csv_sink,
                      InMemoryRun(world, router), _Progress(sc.steps, sc.world.dt_s), f"inmemory{m.seed}")
        router.watch = mission.audit
        return mission

    def audit(self, frm: int, to: int, msg) -> None:
        """The supervisor's neighbour audit, on the same steps (every message, or the sampled ones)."""
        from deploy.monitor import audit_window
        from protocol import codec, keys

        if self.sc.mission.neighbour_audit == "full" or audit_window(msg.step):
            self.mon.on_nbr(keys.nbr_key(self.run_id, to, frm, msg.KIND), codec.seal(codec.encode(msg)))

    def publish_truth(self) -> None:
        """What the world publishes after each tick (a step's every try)."""
        from protocol import codec, keys

        self.mon.on_truth(keys.truth_key(self.run_id), codec.encode(self.world.truth()))

    def redo(self, dead: list[int]) -> dict:
        """The world's next try of the step, without the dead."""
        readings = self.run.redo(dead)
        self.publish_truth()
        return readings

    def run_steps(self) -> bool:
        """Every step of the mission, or those before a Ctrl-C or SIGTERM: whether it was interrupted."""
        from protocol import codec, keys

        with _StopRequest() as stop:
            for step in range(self.sc.steps):
                if stop.requested:  # Ctrl-C or SIGTERM: the steps done so far are the run
                    return True
                readings = self.run.readings()  # (a robot killed after it finished the previous step is retired)
                if not readings:  # nobody left to sense, move or estimate: no mission (as the world process)
                    self.failed_world = f"every robot ({self.sc.mission.robots}) died by step {step}"
                    break
                self.kills.begin_step(step, self.router)
                self.publish_truth()  # (step - 1 is evaluated now)
                self.progress.show(self.mon.records)
                results = self.router.run_step(readings, redo=self.redo)
                for i, r in results.items():
                    self.mon.on_estimates(keys.est_key(self.run_id, i), codec.encode(r.estimates))
                    status = self.cores[i].status(*self.router.sent.get(i, (0, 0)))
                    self.mon.on_status(keys.status_key(self.run_id, i), codec.encode(status))
                self.kills.end_step(self.router)
                self.robot_steps += len(results)
                self.world.advance({i: r.command.waypoint_m for i, r in results.items()})
            self.publish_truth()
        return False

    def summary(self, mission_map, wall_s: float, cpu_s: float, interrupted: bool) -> dict:
        """``summary.json``: the shared mission summary with this engine's faults, CPU and traffic."""
        from deploy.run import code_version, explained_losses, mission_summary, traffic_by_kind, unexplained_losses

        sc, mon, kills, f = self.sc, self.mon, self.kills, self.sc.faults
        faults = {"specs": list(f.specs), "seed": sc.faults_seed, "process_faults": kills.done,
                  "robots_lost": [{"robot": r, "step": k, "phd_mass_held": mass} for r, k, mass in mon.robots_lost],
                  "steps_tried_again": {str(k): a for k, a in sorted(mon.tries.items())},
                  "redone_steps": self.router.redone_steps}
        failed = unexplained_losses([(r, k) for r, k, _mass in mon.robots_lost], explained_losses(kills.done))
        if self.failed_world:
            failed["world"] = self.failed_world
        return {
            **mission_summary(sc, code_version(), mon, mission_map, wall_s, interrupted=interrupted, stalled=None,
                              failed=failed, faults=faults),
            "engine": "inmemory",
            "cpu_s": cpu_s,
            "robot_steps": self.robot_steps,
            "traffic_by_kind": traffic_by_kind([self.router.sent_by_kind], self.robot_steps),
        }
