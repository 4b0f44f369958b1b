"""Every tunable of one robot, declared once with its default, unit and meaning.

Defaults follow the paper (Chen, Ma, Dames, Sec. IV) where it gives a
value; the others are documented choices. The paper's Fig. 4 ablations are
settings too: ``partition`` ("power" or "voronoi"), ``d_f_m`` (50, inf, 20)
and ``strategy`` ("full", "coverage", "tracking"). ``planner``,
``partition`` and ``filter`` also name a researcher's own class
(``module:Class``, :mod:`agents.plugins`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from agents import phd, planner, plugins
from protocol import paper
from protocol.errors import ConfigError

EXPLORE_GOALS = ("cell", "frontier")
STRATEGY_MODES = ("full", "coverage", "tracking")
LINK_DISCOVERY = ("start", "radio")  # RobotConfig.link_discovery
FIELD_FORMATS = ("tree", "full")  # how a shared distance field travels (RobotConfig.field_format)


@dataclass(frozen=True)
class RobotConfig:
    # Motion and sensing (paper Sec. IV).
    max_speed_mps: float = paper.ROBOT_MAX_SPEED_MPS  # v_max [m/s]
    dt_s: float = paper.DT_S  # lock-step length [s]
    p_d: float = paper.P_D  # detection probability inside the field of view
    noise_var_m2: float = paper.NOISE_VAR_M2  # measurement covariance sigma^2 per axis [m^2]
    clutter_rate: float = paper.CLUTTER_RATE  # expected false alarms per scan (paper: unstated)
    # PHD filter (Dames 2020 / TempleRAIL defaults).
    target_max_speed_mps: float = paper.TARGET_MAX_SPEED_MPS  # bounds the random-walk motion model [m/s]
    p_s: float = 1.0  # survival probability per step
    birth_per_m2: float = phd.DEFAULT_BIRTH_DENSITY_M2  # b(x) of Eq. (1) [targets / m^2 / step]
    # The initial, uniform PHD [targets / m^2] over the whole grid (the paper: "no prior knowledge of
    # the target distribution"). A setting the team chooses before it enters, not a fact of the run.
    prior_per_m2: float = phd.DEFAULT_PRIOR_DENSITY_M2
    # PHD mass of a peak region needed to report a target (a region of at least this mass reports
    # max(1, round(mass)) targets). Not 0.5: a target that the last sensor of the iterated corrector
    # missed keeps (1 - p_d) = 0.2 of its mass for that step, which happens to 20 % of the targets in
    # view at every step (p_d = 0.8); at 0.5 they all vanish from the estimate and come back at the
    # next detection. The estimates do not steer the robots, so the threshold is tuned on recorded
    # runs: on the tuning seeds 100-104 (800 s, mean OSPA over 300-800 s, birth 1e-5) 0.05 beat 0.1
    # on every seed (1.94 against 1.97 m), and below 0.05 nothing changes, since a peak needs 0.02
    # per m^2 anyway (docs/benchmarks.md).
    estimate_min_mass: float = 0.05
    # NUSC (Eqs. 5-7) and the power diagram (Eq. 8).
    # The partition (agents.plugins.Partition): "power", radii from NUSC; "voronoi", all radii zero
    # (ablation); or "module:Class".
    partition: str = "power"
    nusc_mu: float = 2.0  # mu: 1 / (the highest PHD per cell expected, ~0.5 for a localised target)
    nusc_radius_scale_m: float = 12.0  # power radius r_i = |U_i| * scale [m]
    # Links: robots this close exchange messages even if their cells do not touch, because their
    # fields of view can overlap the other's cell (Dames 2020 sends measurements to every robot
    # whose cell meets the footprint). Default: twice the 12 m sensor range.
    link_range_m: float = 24.0
    # A link stays for this many steps after the last step that justified it (cells touching, within
    # link range, or an introduction). A robot watching a target has U near 0 and a small cell, which
    # can lose and regain its border with a neighbour from one step to the next as U changes; two
    # robots whose cells touch again must still be linked, or both claim the cells between them.
    link_hold_steps: int = 3
    # How a robot finds robots it is not linked to: "start" (the world's radio list at step 0, then
    # introductions by links, as in the paper's runs) or "radio" (the world's radio list at every step
    # as well, so that two robots that come within radio range link even if nobody introduces them:
    # a fleet that starts spread out over a building, whose robots lose their links before their
    # cells meet, needs it).
    link_discovery: str = "start"
    # How far [m] a robot's power diagram reaches (H): the diagram only where a nearby robot's power
    # d^2 - r^2 is at most H^2 (its cell: the part of P_i, Eq. 8, there), exact there from fields
    # searched only as far as their robot could win a cell, so its cost follows its neighbourhood, not
    # the building (the paper's "constant per-robot requirements"; agents.partition.power_diagram).
    # inf (the default): the whole explored map, exact.
    # With a horizon, fields are not shared (share_fields is ignored): a field searched to one
    # robot's horizon is not the one its links need.
    cell_horizon_m: float = math.inf
    # The target filter (agents.plugins.TargetFilter): "phd", the paper's grid PHD (the settings above),
    # "tomb", Bernoulli tracks over the grid PHD of undetected targets (agents.tomb_filter), or "module:Class".
    filter: str = "phd"
    # The "tomb" filter's tracks (agents.tomb.TombModel): a track's survival per step, and how spread [m]
    # (its position's larger standard deviation) a track may grow, out of view, before it goes back into
    # the undetected intensity.
    track_survival: float = 0.999
    track_recycle_sigma_m: float = 2.0
    # Planner (agents.plugins.Planner): "paper" (Algorithm 1, with the settings below) or "module:Class".
    planner: str = "paper"
    d_f_m: float = 50.0  # frontier-distance threshold of Strategy 3 [m]
    strategy: str = "full"  # "full" (Algorithm 1), "coverage" (always S2), "tracking" (always S3)
    # Strategy 3 when the PHD-weighted centroid lies outside P_i: "coverage" (the paper: the coverage
    # goal, Eq. 11) or "nearest" (the Euclidean-nearest cell of P_i, which can lie across a wall).
    track_outside: str = "coverage"
    kde_bandwidth_m: float = 3.0  # h_x = h_y of the frontier KDE, Eq. (10) [m]
    # Where Strategy 1 looks for the frontier density's maximum, Eq. (9): "cell" (the paper: over the
    # whole power cell) or "frontier" (over the cell's frontier points only, so the robot ends on a
    # frontier and sees past it). On a cluttered SLAM map the cell's peak can lie where no frontier is
    # in view: the robot reaches it, its map stops changing, and it stays (docs/benchmarks.md).
    explore_goal: str = "cell"
    centre_sources: int = 6  # farthest-point sources used for the geodesic centre, Eq. (11)
    # Send this robot's own geodesic distance field to its links in RobotState, and use a link's
    # field instead of computing it when both know the same free space (the field is then
    # bit-identical: results do not change); off, this robot neither sends nor takes fields and
    # computes them all (one Dijkstra per link and step).
    share_fields: bool = True
    # How a shared field travels, which changes only bytes and CPU, never results (tested):
    # "tree", its shortest-path tree, compact (about 300 bytes on the paper map), which the receiver
    # rebuilds in about two thirds of a Dijkstra; "full", the float64 field (68 KB on the paper map),
    # which costs the receiver almost nothing: for loopback and studies in memory, not for a radio.
    field_format: str = "tree"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float):
                if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
                    raise ConfigError(f"must be a number, got {v!r}", f"robot.{f.name}")
        positive = ("max_speed_mps", "dt_s", "noise_var_m2", "target_max_speed_mps", "kde_bandwidth_m",
                    "nusc_radius_scale_m", "nusc_mu", "d_f_m", "link_range_m", "track_recycle_sigma_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"must be > 0, got {getattr(self, name)!r}", f"robot.{name}")
        if not 0.0 < self.track_survival <= 1.0:
            raise ConfigError(f"must be in (0, 1], got {self.track_survival!r}", "robot.track_survival")
        for name in ("p_d", "p_s"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"must be in [0, 1], got {getattr(self, name)!r}", f"robot.{name}")
        for name in ("clutter_rate", "birth_per_m2", "prior_per_m2", "estimate_min_mass"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"must be a finite number >= 0, got {v!r}", f"robot.{name}")
        for role in ("planner", "partition", "filter"):
            plugins.resolve(role, getattr(self, role))
        if self.explore_goal not in EXPLORE_GOALS:
            raise ConfigError(f"must be one of {EXPLORE_GOALS}, got {self.explore_goal!r}", "robot.explore_goal")
        if self.track_outside not in planner.TRACK_OUTSIDE:
            raise ConfigError(f"must be one of {planner.TRACK_OUTSIDE}, got {self.track_outside!r}",
                              "robot.track_outside")
        if self.strategy not in STRATEGY_MODES:
            raise ConfigError(f"must be one of {STRATEGY_MODES}, got {self.strategy!r}", "robot.strategy")
        if not isinstance(self.share_fields, bool):
            raise ConfigError(f"must be true or false, got {self.share_fields!r}", "robot.share_fields")
        if self.field_format not in FIELD_FORMATS:
            raise ConfigError(f"must be one of {FIELD_FORMATS}, got {self.field_format!r}", "robot.field_format")
        if self.link_discovery not in LINK_DISCOVERY:
            raise ConfigError(f"must be one of {LINK_DISCOVERY}, got {self.link_discovery!r}",
                              "robot.link_discovery")
        if not self.cell_horizon_m > 0:
            raise ConfigError(f"must be > 0 (inf: no horizon), got {self.cell_horizon_m!r}", "robot.cell_horizon_m")
        if not (isinstance(self.link_hold_steps, int) and self.link_hold_steps >= 0):
            raise ConfigError(f"must be an integer >= 0, got {self.link_hold_steps!r}", "robot.link_hold_steps")
        if not (isinstance(self.centre_sources, int) and self.centre_sources >= 2):
            raise ConfigError(f"must be an integer >= 2, got {self.centre_sources!r}", "robot.centre_sources")

    @property
    def fields_shared(self) -> bool:
        """Are distance fields sent and taken (``share_fields``, and no ``cell_horizon_m``)?"""
        return self.share_fields and math.isinf(self.cell_horizon_m)

    def phd_model(self, geometry) -> phd.PhdModel:
        """The grid PHD's model (Eqs. 1-2) of these settings on ``geometry``'s cells."""
        res2 = geometry.resolution_m**2
        return phd.PhdModel(
            geometry=geometry, survival_prob=self.p_s, max_speed_mps=self.target_max_speed_mps, dt_s=self.dt_s,
            birth_per_step=self.birth_per_m2 * res2, prior_per_cell=self.prior_per_m2 * res2, p_d=self.p_d,
            noise_var_m2=self.noise_var_m2, clutter_rate=self.clutter_rate)
