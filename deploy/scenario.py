"""A mission's scenario: every setting of a run, from a TOML file and the command line.

A scenario file has up to three tables; every key is optional and defaults to
the paper's scenario (Sec. IV)::

    [mission]                 # what is run
    map = "paper"             # paper | procedural:SEED | path/to/map.yaml (ROS)
    resolution_m = 0.25       # mission cell size [m]; default 1.0 for built-in maps, and for a ROS map
                              # the coarsest multiple of its resolution that keeps its building
                              # (world.resolution)
    start_m = [14.5, 12.0]    # where the team enters [m]; default: the most open free cell of the
                              # largest free region (the map's own start for built-in maps)
    robots = 20
    deployment = "entrance"   # entrance: packed around start_m | spread: over the whole building (with
                              # a start_radio_range_m that links every robot whose cell can border one's own)
    targets = 20
    duration_s = 4000.0
    seed = 0
    agents_per_process = 1    # robot tasks per process
    ospa_c_m = 10.0           # OSPA cut-off c [m]
    ospa_p = 1.0              # OSPA order p
    log_every_steps = 20      # heavy Rerun layers (view, cell, PHD, path) every this many steps
    neighbour_audit = "sampled"  # full | sampled: the monitor checks every message, or 10 steps in 100
    stall_timeout_s = 300.0   # the watchdog ends a run in which no step completes for this long [s]
                              # (60 s more before the first step: the processes are starting)

    [world]                   # world.sim.WorldConfig, sensor and targets
    dt_s = 1.0
    robot_max_speed_mps = 2.0
    radio_range_m = 30.0
    start_radio_range_m = 48.0  # step 0's radio range (default: radio_range_m; see deployment)
    sensor_range_m = 12.0
    p_d = 0.8
    noise_var_m2 = 0.25
    clutter_rate = 0.1
    target_max_speed_mps = 1.5
    target_turn_rate_per_s = 0.1
    static_targets = false
    birth_rate_per_s = 0.0
    death_prob_per_s = 0.0

    [robot]                   # agents.config.RobotConfig (partition, d_f_m, strategy, ...)
    partition = "power"
    d_f_m = 50.0              # "inf" for the d_f = infinity ablation
    strategy = "full"

    [faults]                  # fault injection (protocol.faults); --fault adds to it
    inject = ["kill:3@100", "drop:0.1"]
    seed = 0                  # the faults' own generator (default: the mission's seed)

The robots' sensing and motion settings (p_d, noise, clutter, speeds, dt)
follow the world's unless the [robot] table sets them. A bad value fails
before anything starts, with a :class:`ConfigError` naming the setting.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from agents.config import RobotConfig
from protocol import faults as faults_mod
from protocol.errors import ConfigError
from protocol.faults import FaultPlan
from world.sensing import SensorModel
from world.sim import WorldConfig
from world.targets import TargetModel


#: How much neighbour traffic the supervisor's monitor checks (see ``deploy.run``).
NEIGHBOUR_AUDITS = ("full", "sampled")
#: Where the robots start (``deploy.maps.fleet_starts``).
DEPLOYMENTS = ("entrance", "spread")


@dataclass(frozen=True)
class MissionSettings:
    map: str = "paper"
    resolution_m: float | None = None  # None: 1.0 m for built-in maps, the coarsest that keeps a ROS map's building
    start_m: tuple[float, float] | None = None  # None: the map's own start, or the default (deploy.maps)
    robots: int = 20
    deployment: str = "entrance"  # "entrance": packed around start_m; "spread": over the whole building
    targets: int = 20
    duration_s: float = 4000.0
    seed: int = 0
    agents_per_process: int = 1
    ospa_c_m: float = 10.0
    ospa_p: float = 1.0
    log_every_steps: int = 20
    neighbour_audit: str = "sampled"
    stall_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if self.deployment not in DEPLOYMENTS:
            raise ConfigError(f"must be one of {DEPLOYMENTS}, got {self.deployment!r}", "mission.deployment")
        if self.neighbour_audit not in NEIGHBOUR_AUDITS:
            raise ConfigError(f"must be one of {NEIGHBOUR_AUDITS}, got {self.neighbour_audit!r}",
                              "mission.neighbour_audit")
        for name in ("robots", "agents_per_process", "log_every_steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(f"must be an integer >= 1, got {v!r}", f"mission.{name}")
        if not (isinstance(self.targets, int) and self.targets >= 0):
            raise ConfigError(f"must be an integer >= 0, got {self.targets!r}", "mission.targets")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0):
            raise ConfigError(f"must be an integer >= 0, got {self.seed!r}", "mission.seed")
        for name in ("resolution_m", "duration_s", "ospa_c_m", "stall_timeout_s"):
            v = getattr(self, name)
            if v is None and name == "resolution_m":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"must be a positive number, got {v!r}", f"mission.{name}")
        if not (isinstance(self.ospa_p, (int, float)) and self.ospa_p >= 1):
            raise ConfigError(f"must be >= 1, got {self.ospa_p!r}", "mission.ospa_p")
        if not isinstance(self.map, str) or not self.map:
            raise ConfigError(f"must be a map name or a .yaml path, got {self.map!r}", "mission.map")
        if self.start_m is not None:
            v = self.start_m
            if isinstance(v, str) or not hasattr(v, "__len__") or len(v) != 2 or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
                raise ConfigError(f"must be two finite numbers [x, y] in metres, got {v!r}", "mission.start_m")
            object.__setattr__(self, "start_m", (float(v[0]), float(v[1])))


@dataclass(frozen=True)
class WorldSettings:
    """The ``[world]`` table, flat: its defaults are those of ``WorldConfig``, ``SensorModel`` and ``TargetModel``."""

    dt_s: float = WorldConfig.dt_s
    robot_max_speed_mps: float = WorldConfig.robot_max_speed_mps
    radio_range_m: float = WorldConfig.radio_range_m
    start_radio_range_m: float | None = None  # step 0's radio range [m] (None: radio_range_m)
    sensor_range_m: float = SensorModel.range_m
    p_d: float = SensorModel.p_d
    noise_var_m2: float = SensorModel.noise_var_m2
    clutter_rate: float = SensorModel.clutter_rate
    target_max_speed_mps: float = TargetModel.max_speed_mps
    target_turn_rate_per_s: float = TargetModel.turn_rate_per_s
    static_targets: bool = TargetModel.static
    birth_rate_per_s: float = TargetModel.birth_rate_per_s
    death_prob_per_s: float = TargetModel.death_prob_per_s


@dataclass(frozen=True)
class Scenario:
    mission: MissionSettings = field(default_factory=MissionSettings)
    world: WorldSettings = field(default_factory=WorldSettings)
    robot: dict[str, Any] = field(default_factory=dict)  # overrides of RobotConfig fields
    faults: FaultPlan = field(default_factory=FaultPlan)
    fault_seed: int | None = None  # None: the mission's seed

    @property
    def faults_seed(self) -> int:
        return self.mission.seed if self.fault_seed is None else self.fault_seed

    # --- derived configurations -------------------------------------------
    @property
    def steps(self) -> int:
        return int(round(self.mission.duration_s / self.world.dt_s))

    def world_config(self) -> WorldConfig:
        w = self.world
        return WorldConfig(
            dt_s=w.dt_s, robot_max_speed_mps=w.robot_max_speed_mps, radio_range_m=w.radio_range_m,
            start_radio_range_m=w.start_radio_range_m,
            sensor=SensorModel(range_m=w.sensor_range_m, p_d=w.p_d, noise_var_m2=w.noise_var_m2,
                               clutter_rate=w.clutter_rate),
            targets=TargetModel(count=self.mission.targets, max_speed_mps=w.target_max_speed_mps,
                                turn_rate_per_s=w.target_turn_rate_per_s, static=w.static_targets,
                                birth_rate_per_s=w.birth_rate_per_s, death_prob_per_s=w.death_prob_per_s))

    def robot_config(self) -> RobotConfig:
        w = self.world
        base = dict(max_speed_mps=w.robot_max_speed_mps, dt_s=w.dt_s, p_d=w.p_d, noise_var_m2=w.noise_var_m2,
                    clutter_rate=w.clutter_rate, target_max_speed_mps=w.target_max_speed_mps)
        base.update(self.robot)
        return RobotConfig(**base)

    def validate(self) -> "Scenario":
        """Build every derived configuration once so that a bad value fails now, by name."""
        self.world_config()
        self.robot_config()
        if self.steps < 1:
            raise ConfigError("must last at least one step", "mission.duration_s")
        self.faults.process_faults(self.mission.robots, self.steps, self.faults_seed)
        return self

    # --- files -------------------------------------------------------------
    def to_toml(self) -> str:
        lines = ["# scout scenario (written by scout run; reload with --scenario)", "", "[mission]"]
        lines += [f"{f.name} = {_toml_value(getattr(self.mission, f.name))}" for f in fields(self.mission)
                  if getattr(self.mission, f.name) is not None]  # (None: the default, which TOML cannot say)
        lines += ["", "[world]"]
        lines += [f"{f.name} = {_toml_value(getattr(self.world, f.name))}" for f in fields(self.world)
                  if getattr(self.world, f.name) is not None]
        lines += ["", "[robot]"]
        rc = self.robot_config()
        lines += [f"{f.name} = {_toml_value(getattr(rc, f.name))}" for f in fields(rc)]
        lines += ["", "[faults]", "inject = [" + ", ".join(_toml_value(x) for x in self.faults.specs) + "]"]
        if self.fault_seed is not None:
            lines.append(f"seed = {self.fault_seed}")
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    return str(v)


def _coerce(table: str, cls, raw: dict[str, Any]) -> dict[str, Any]:
    known = {f.name: f for f in fields(cls)}
    out = {}
    for k, v in raw.items():
        if k not in known:
            raise ConfigError(f"unknown setting (known: {', '.join(sorted(known))})", f"{table}.{k}")
        default = known[k].default
        if default is None and k in ("resolution_m", "start_radio_range_m"):
            default = 1.0  # a number (None is only the default)
        if default is None and k == "start_m":
            if isinstance(v, str):  # "X,Y" from the command line
                try:
                    v = [float(x) for x in v.split(",")]
                except ValueError:
                    raise ConfigError(f"must be X,Y in metres, got {v!r}", f"{table}.{k}") from None
            out[k] = v  # checked by MissionSettings
            continue
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"must be true or false, got {v!r}", f"{table}.{k}")
        elif isinstance(default, float):
            if isinstance(v, str) and v.strip().lower() in ("inf", "infinity"):
                v = math.inf
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"must be a number, got {v!r}", f"{table}.{k}")
            v = float(v)
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"must be an integer, got {v!r}", f"{table}.{k}")
        elif isinstance(default, str) and not isinstance(v, str):
            raise ConfigError(f"must be a string, got {v!r}", f"{table}.{k}")
        out[k] = v
    return out


def from_dict(data: dict[str, Any]) -> Scenario:
    """A validated scenario from the tables of a TOML document."""
    unknown = set(data) - {"mission", "world", "robot", "faults"}
    if unknown:
        raise ConfigError(f"unknown table(s) {sorted(unknown)}; use [mission], [world], [robot], [faults]",
                          "scenario")
    for t in ("mission", "world", "robot", "faults"):
        if t in data and not isinstance(data[t], dict):
            raise ConfigError("must be a table", t)
    mission = MissionSettings(**_coerce("mission", MissionSettings, data.get("mission", {})))
    world = WorldSettings(**_coerce("world", WorldSettings, data.get("world", {})))
    robot = _coerce("robot", RobotConfig, data.get("robot", {}))
    f = dict(data.get("faults", {}))
    extra = set(f) - {"inject", "seed"}
    if extra:
        raise ConfigError(f"unknown setting(s) {sorted(extra)} (known: inject, seed)", "faults")
    inject = f.get("inject", [])
    if not isinstance(inject, list):
        raise ConfigError(f"must be a list of fault strings, got {inject!r}", "faults.inject")
    seed = f.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ConfigError(f"must be an integer >= 0, got {seed!r}", "faults.seed")
    return Scenario(mission, world, robot, faults_mod.parse(inject), seed).validate()


def resolve_map(sc: Scenario):
    """The scenario with its map's resolution and start made explicit, and the mission map (deploy.maps).

    Every process of a run loads the map from the resolved values, so all
    simulate and map the same grid.
    """
    from deploy.maps import load_mission_map

    m = sc.mission
    mm = load_mission_map(m.map, m.resolution_m, m.start_m)
    mission = dataclasses.replace(m, resolution_m=mm.grid.resolution_m, start_m=mm.grid.start_m)
    return dataclasses.replace(sc, mission=mission), mm


def load(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read {p}: {e.strerror}", "scenario") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p} is not valid TOML: {e}", "scenario") from None
    return from_dict(data)


def with_overrides(sc: Scenario, mission: dict[str, Any] | None = None, world: dict[str, Any] | None = None,
                   robot: dict[str, Any] | None = None, faults: list[str] | None = None) -> Scenario:
    """The scenario with command-line overrides (None values are ignored; faults add up), validated."""
    m = {k: v for k, v in (mission or {}).items() if v is not None}
    w = {k: v for k, v in (world or {}).items() if v is not None}
    r = {k: v for k, v in (robot or {}).items() if v is not None}
    m = _coerce("mission", MissionSettings, m)
    w = _coerce("world", WorldSettings, w)
    r = _coerce("robot", RobotConfig, r)
    plan = faults_mod.parse([*sc.faults.specs, *(faults or [])])
    return Scenario(dataclasses.replace(sc.mission, **m), dataclasses.replace(sc.world, **w),
                    {**sc.robot, **r}, plan, sc.fault_seed).validate()
