"""The world's pure core: ground truth, sensor readings and lock-step time.

:class:`World` owns the ground-truth map, the targets, the robots' true
poses and the run's one seeded ``numpy.random.Generator``. It has no I/O:
the world process (``world.io.process``) is a thin shell that serves
:meth:`World.reading` over Zenoh and feeds commands to :meth:`World.advance`.

Determinism: at the start of each step all readings are computed eagerly
for the live robots in increasing id order, and commands are applied in
increasing id order, so the random draws do not depend on the order in
which queries or commands arrive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol import paper
from protocol.errors import ConfigError
from protocol.messages import GroundTruth, SensorReading, WorldMap
from protocol.grid import FREE, OCCUPIED
from world.grid import OccupancyGrid
from world.metrics import explored_fraction
from world.motion import step_towards
from world.sensing import SensorModel, detect, field_of_view
from world.targets import TargetModel, Targets


@dataclass(frozen=True)
class WorldConfig:
    """Settings of the simulated world (paper Sec. IV defaults)."""

    dt_s: float = paper.DT_S  # length of one lock-step [s]
    robot_max_speed_mps: float = paper.ROBOT_MAX_SPEED_MPS  # v_max of every robot [m/s]
    radio_range_m: float = 30.0  # robots within this Euclidean range are reported as radio neighbours [m]
    # The range of step 0's radio list [m] (None: radio_range_m). A fleet spread over a building shares
    # out the prior PHD in its first diagram; robots that are not linked then both take the cells between
    # them, so the first links must reach every robot whose cell can border one's own (about twice the
    # spacing of the fleet), which the operator who placed it can see to.
    start_radio_range_m: float | None = None
    sensor: SensorModel = field(default_factory=SensorModel)
    targets: TargetModel = field(default_factory=TargetModel)
    # Optional per-robot sensor ranges for heterogeneous teams (robot id -> range [m]).
    sensor_range_by_robot: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt_s) and self.dt_s > 0):
            raise ConfigError(f"must be > 0, got {self.dt_s!r}", "world.dt_s")
        if not (np.isfinite(self.robot_max_speed_mps) and self.robot_max_speed_mps > 0):
            raise ConfigError(f"must be > 0, got {self.robot_max_speed_mps!r}", "world.robot_max_speed_mps")
        if not (self.radio_range_m > 0):
            raise ConfigError(f"must be > 0, got {self.radio_range_m!r}", "world.radio_range_m")
        if self.start_radio_range_m is not None and not (self.start_radio_range_m > 0):
            raise ConfigError(f"must be > 0, got {self.start_radio_range_m!r}", "world.start_radio_range_m")
        for rid, r in self.sensor_range_by_robot:
            if not (np.isfinite(r) and r > 0):
                raise ConfigError(f"robot {rid}: must be > 0, got {r!r}", "world.sensor_range_by_robot")

    def sensor_range_m(self, robot: int) -> float:
        return dict(self.sensor_range_by_robot).get(robot, self.sensor.range_m)


@dataclass(frozen=True)
class Scan:
    """What one robot's sensor returned at one step (before encoding)."""

    fov_flat: np.ndarray  # seen cells, sorted flat indices
    states: np.ndarray  # their true states (FREE / OCCUPIED)
    detections_m: np.ndarray  # measurement set Z (M, 2)


class World:
    """Ground truth and lock-step simulated time.

    ``robot_starts_m`` (n, 2) gives robot ``i`` its start pose. Robots that
    die are :meth:`retire`-d: they stop sensing and are left out of the
    ground truth.
    """

    def __init__(self, grid: OccupancyGrid, robot_starts_m: np.ndarray, config: WorldConfig | None = None,
                 seed: int = 0) -> None:
        self.grid = grid
        self.config = config or WorldConfig()
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        g = grid.geometry
        self.geometry = g
        # Unknown cells of a map (a ROS map's grey: outside, or never seen by the mapper) are simulated
        # as walls: they stop motion, block the lidar and are seen, and reported, as occupied.
        self.blocked = grid.cells != FREE
        self.occupied = self.blocked  # what blocks the view
        self._sensed_states = np.where(grid.cells == FREE, FREE, OCCUPIED).astype(np.int8)
        self.reachable = grid.reachable_free() if grid.start_m is not None else grid.free
        self.known = np.zeros(g.shape, dtype=bool)
        starts = np.asarray(robot_starts_m, dtype=float).reshape(-1, 2)
        if not grid.is_free(starts).all():
            bad = starts[~grid.is_free(starts)]
            raise ConfigError(f"robot starts must be in free space, not {bad.tolist()}", "robot_starts_m")
        self.poses_m: dict[int, np.ndarray] = {i: starts[i].copy() for i in range(len(starts))}
        self.targets = Targets.spawn(self.rng, self.config.targets, g, self.blocked,
                                     np.flatnonzero(self.reachable.ravel()))
        self.step = 0
        self.attempt = 0  # the try of the current step (redo_step): the same truth, fewer robots
        self.retired: list[int] = []  # robots that died, in the order they were retired
        self.scans: dict[int, Scan] = {}
        # robot -> (waypoint, new pose, field of view there): the step's motion worked out early (prepare).
        self._prepared: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._retire_after_step: set[int] = set()  # died after their command of this step (retire)
        self._sense_all()

    # --- queries -------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self.step * self.config.dt_s

    @property
    def robots(self) -> list[int]:
        return sorted(self.poses_m)

    def radio_neighbours(self, robot: int) -> np.ndarray:
        q = self.poses_m[robot]
        start = self.config.start_radio_range_m
        r2 = (self.config.radio_range_m if self.step > 0 or start is None else start) ** 2
        ids = np.array(self.robots, dtype=np.int32)
        d2 = np.sum((np.array([self.poses_m[j] for j in ids.tolist()]) - q) ** 2, axis=1)  # (one call, not one a robot)
        return ids[(d2 <= r2) & (ids != robot)]

    def reading(self, robot: int) -> SensorReading:
        """The sensor reading robot ``robot`` gets at the current step."""
        if robot not in self.poses_m:
            raise ConfigError(f"no live robot {robot} in the world", "robot")
        s = self.scans[robot]
        return SensorReading(
            step=self.step, robot=robot, pose_m=self.poses_m[robot].copy(),
            seen_cells=s.fov_flat.astype(np.int32), seen_states=s.states.astype(np.int8),
            detections_m=s.detections_m, radio_neighbours=self.radio_neighbours(robot),
            sensor_range_m=self.config.sensor_range_m(robot),
            retired=np.array(sorted(self.retired), dtype=np.int32), attempt=self.attempt)

    def explored_fraction(self) -> float:
        """Fraction of reachable free space some robot has seen so far."""
        return explored_fraction(self.known, self.reachable)

    def truth(self) -> GroundTruth:
        ids = self.robots
        return GroundTruth(
            step=self.step, time_s=self.time_s, target_ids=self.targets.ids.copy(),
            target_positions_m=self.targets.positions_m.copy(), robot_ids=np.array(ids, dtype=np.int32),
            robot_poses_m=np.array([self.poses_m[i] for i in ids]).reshape(-1, 2),
            explored_fraction=self.explored_fraction(), attempt=self.attempt)

    def world_map(self) -> WorldMap:
        g = self.geometry
        start = self.grid.start_m if self.grid.start_m is not None else (np.nan, np.nan)
        return WorldMap(resolution_m=g.resolution_m, origin_m=np.array(g.origin_m),
                        cells=self.grid.cells.copy(), start_m=np.array(start, dtype=float))

    # --- time ----------------------------------------------------------
    def retire(self, robot: int, after_step: bool = False) -> None:
        """Remove a robot that died: it no longer senses, moves or appears in the truth.

        ``after_step``: it died after its command of the current step, so the
        step stands with it: :meth:`advance` still applies its command and
        senses for it at the next step's start, then retires it. The next step
        thus begins as it would if the robot had died in it before its
        command (:meth:`redo_step`), whatever side of the step's end the
        death fell on.
        """
        if after_step and robot in self.poses_m:
            self._retire_after_step.add(robot)
            return
        if robot in self.poses_m:
            self.retired.append(robot)
        self.poses_m.pop(robot, None)
        self.scans.pop(robot, None)
        self._prepared.pop(robot, None)

    def redo_step(self) -> None:
        """Try the current step again (``attempt + 1``): a robot died before it commanded the step.

        The targets and the live robots' poses and readings stay those of
        the step; only the retired robots are gone. Every robot restarts the
        step from its own state at the step's start (``agents.core``), so
        the step's outcome does not depend on the moment of the death.
        """
        self.attempt += 1
        self._prepared.clear()
        for i in sorted(self._retire_after_step):  # their command was of the try that is given up
            self.retire(i)
        self._retire_after_step.clear()

    def _move(self, robot: int, waypoint_m: np.ndarray) -> np.ndarray:
        cfg = self.config
        return step_towards(self.blocked, self.geometry, self.poses_m[robot][None], waypoint_m[None],
                            cfg.robot_max_speed_mps * cfg.dt_s)[0]

    def prepare(self, robot: int, waypoint_m: np.ndarray) -> None:
        """Work out robot ``robot``'s move and its next field of view now, before :meth:`advance`.

        Only saves time: a world process calls it as each command arrives,
        while other robots still compute, so that little is left to do
        between the last command and the next step. Neither the move nor the
        field of view draws random numbers, and :meth:`advance` uses the
        prepared ones only for the same waypoint, so the run is the same with
        or without it. Unknown robots are ignored.
        """
        if robot not in self.poses_m:
            return
        wp = np.array(waypoint_m, dtype=float).reshape(2)
        early = self._prepared.get(robot)
        if early is not None and np.array_equal(early[0], wp):
            return  # a repeated command
        pose = self._move(robot, wp)
        fov = field_of_view(self.occupied, self.geometry, pose, self.config.sensor_range_m(robot))
        self._prepared[robot] = (wp, pose, fov)

    def advance(self, waypoints_m: dict[int, np.ndarray]) -> None:
        """Apply the step's motion commands, move the targets, start the next step.

        Robots without a command stay where they are. Unknown robot ids are
        ignored (the process layer rejects them before they get here). Each
        robot moves on its own (walls stop it, other robots do not), so the
        moves are worked out one robot at a time, as :meth:`prepare` does.
        """
        prepared, self._prepared = self._prepared, {}
        fovs: dict[int, np.ndarray] = {}
        for i in [i for i in self.robots if i in waypoints_m]:
            wp = np.asarray(waypoints_m[i], dtype=float).reshape(2)
            early = prepared.get(i)
            if early is not None and np.array_equal(early[0], wp):
                self.poses_m[i], fovs[i] = early[1], early[2]
            else:
                self.poses_m[i] = self._move(i, wp)
        self.targets.step(self.rng, self.config.dt_s)
        self.step += 1
        self.attempt = 0
        self._sense_all(fovs)
        for i in sorted(self._retire_after_step):
            self.retire(i)
        self._retire_after_step.clear()

    def _sense_all(self, fovs: dict[int, np.ndarray] | None = None) -> None:
        cfg = self.config
        cells = self.grid.cells
        sensed = self._sensed_states.ravel()
        self.scans = {}
        for i in self.robots:
            fov = (fovs or {}).get(i)
            if fov is None:
                fov = field_of_view(self.occupied, self.geometry, self.poses_m[i], cfg.sensor_range_m(i))
            z = detect(self.rng, cfg.sensor, self.geometry, cells, fov, self.targets.positions_m)
            states = sensed[fov]
            self.scans[i] = Scan(fov, states, z)
            self.known.ravel()[fov] = True
