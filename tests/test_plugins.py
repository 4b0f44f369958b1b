"""The plug-in points (agents.plugins): a researcher's planner, partition or filter in the same fleet.

- Conformance: every planner (the paper's and the example's) and every
  partition, built-in or not, keeps the interface's rules on a real step.
- Loading: a scenario names one by a built-in name or ``module:Class``; a
  name that leads nowhere is one clear ConfigError.
- Payloads: a plug-in's typed payload travels in RobotState, is validated
  like a message, and a bad one reaches the neighbour as None.
- The examples (tests/plugins/: a greedy planner, a grid PHD that notes its
  mass in payloads) run through both engines, with a robot killed, and both
  give the same results to the byte.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents import plugins
from agents.config import RobotConfig
from agents.core import RobotCore
from agents.router import InMemoryRouter
from plugins.greedy import GreedyClaim
from protocol.codec import decode, encode, pack_payloads, unpack_payload
from protocol.errors import ConfigError, ProtocolError
from protocol.messages import RobotState

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
GREEDY = "plugins.greedy:GreedyPlanner"


def _mission(planner: str = "paper", partition: str = "power", steps: int = 12, robots: int = 4,
             target_filter: str = "phd"):
    """The world and in-memory cores of a small seeded mission after ``steps`` steps."""
    from deploy import scenario as scen
    from deploy.inmemory import InMemoryRun
    from deploy.maps import fleet_starts, load_map
    from world.sim import World

    sc = scen.with_overrides(scen.Scenario(), mission=dict(map="procedural:3", robots=robots, targets=4, seed=3),
                             robot=dict(planner=planner, partition=partition, filter=target_filter))
    sc, _ = scen.resolve_map(sc)
    m = sc.mission
    grid = load_map(m.map, m.resolution_m, m.start_m)
    world = World(grid, fleet_starts(grid, m.robots), sc.world_config(), seed=m.seed)
    cores = {i: RobotCore(i, grid.geometry, sc.robot_config(), team_size=robots) for i in world.robots}
    run = InMemoryRun(world, InMemoryRouter(dict(cores)))
    for _ in range(steps):
        run.step(m.ospa_c_m, m.ospa_p)
    return world, cores


@pytest.mark.parametrize("spec", ["paper", GREEDY])
def test_every_planner_keeps_the_interface_on_real_steps(spec):
    world, cores = _mission(planner=spec)
    for i, core in cores.items():
        r = core.result
        assert r.strategy in plugins.STRATEGIES
        assert r.beta_m >= 0 and np.isfinite(r.goal_m).all() and r.goal_m.shape == (2,)
        # The goal is a cell the robot can reach, and the waypoint one step along the way toward it.
        assert np.linalg.norm(r.command.waypoint_m - core.pose_m) <= core.config.max_speed_mps * core.config.dt_s + 1e-9
        assert core.planner_payload is None or isinstance(core.planner_payload, core.planner.payload_type)


@pytest.mark.parametrize("spec", ["power", "voronoi", "tests_partition:HalfRadii"])
def test_every_partition_owns_each_known_free_cell_once_and_keeps_its_robot(spec, tmp_path, monkeypatch):
    (tmp_path / "tests_partition.py").write_text(
        "import numpy as np\nfrom agents.partition import NuscPowerPartition\n"
        "class HalfRadii(NuscPowerPartition):\n"
        "    def radii_m(self, sites):\n        return 0.5 * super().radii_m(sites)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    world, cores = _mission(partition=spec)
    for i, core in cores.items():
        free = core.states == 0
        ix, iy = core.geometry.world_to_cell(core.pose_m)
        assert core.owner[iy, ix] == i  # a robot's own cell holds it
        assert (core.owner[free] >= 0).all()
        assert set(np.unique(core.owner[free]).tolist()) <= {i, *core.result.links}


def test_the_partition_changes_the_cells_and_the_planner_changes_the_goals():
    _, power = _mission(partition="power")
    _, voronoi = _mission(partition="voronoi")
    _, greedy = _mission(planner=GREEDY)
    assert any(not np.array_equal(power[i].owner, voronoi[i].owner) for i in power)
    assert any(not np.array_equal(power[i].result.goal_m, greedy[i].result.goal_m) for i in power)


def test_a_scenario_names_a_plug_in_by_name_or_module_and_class():
    assert RobotConfig(planner=GREEDY).planner == GREEDY
    assert plugins.resolve("planner", "paper").__name__ == "PaperPlanner"
    assert plugins.resolve("partition", "voronoi").__name__ == "VoronoiPartition"
    for spec, why in [("nowhere.at.all:Planner", "cannot import module 'nowhere.at.all'"),
                      ("plugins.greedy:NoSuch", "has no class 'NoSuch'"),
                      ("plugins.greedy:GreedyClaim", "is no Planner: it has no payload_type, plan"),
                      ("greedy", "must be a built-in name"),
                      ("", "must be a built-in name")]:
        with pytest.raises(ConfigError, match="robot.planner") as err:
            RobotConfig(planner=spec)
        assert why in str(err.value)
    with pytest.raises(ConfigError, match="robot.partition: .*is no Partition"):
        RobotConfig(partition="plugins.greedy:GreedyPlanner")


def test_a_plug_in_with_a_bad_payload_type_or_constructor_is_refused_when_the_scenario_loads(tmp_path, monkeypatch):
    (tmp_path / "bad_plugins.py").write_text(
        "from plugins.greedy import GreedyPlanner\n"
        "class IntPayload(GreedyPlanner):\n    payload_type = int\n"
        "class NoArgs(GreedyPlanner):\n    def __init__(self):\n        pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match="robot.planner: bad_plugins:IntPayload.payload_type: .*Payload"):
        RobotConfig(planner="bad_plugins:IntPayload")
    with pytest.raises(ConfigError, match=r"robot.planner: bad_plugins:NoArgs cannot be built as NoArgs\(config\)"):
        RobotConfig(planner="bad_plugins:NoArgs")


def test_a_payload_travels_typed_and_validated():
    field = pack_payloads({"planner": GreedyClaim(goal_m=np.array([3.0, -1.5]))})
    got = unpack_payload(field, "planner", GreedyClaim)
    assert isinstance(got, GreedyClaim) and got.goal_m.tolist() == [3.0, -1.5]
    assert unpack_payload(field, "filter", GreedyClaim) is None  # no payload of that role
    assert unpack_payload(np.zeros(0, np.uint8), "planner", GreedyClaim) is None
    assert pack_payloads({}).size == 0  # the built-ins add no byte to the wire
    with pytest.raises(ProtocolError, match=r"payload.planner.goal_m: must contain only finite values"):
        pack_payloads({"planner": GreedyClaim(goal_m=np.array([np.inf, 0.0]))})
    with pytest.raises(ProtocolError, match=r"payload.planner.goal_m: must have shape \(2,\)"):
        pack_payloads({"planner": GreedyClaim(goal_m=np.zeros(3))})
    # Bytes from a peer: never anything but ProtocolError, whatever they hold.
    rng = np.random.default_rng(0)
    for _ in range(300):
        junk = field.copy()
        junk[rng.integers(0, junk.size, size=rng.integers(1, 4))] = rng.integers(0, 256, dtype=np.uint8)
        try:
            got = unpack_payload(junk, "planner", GreedyClaim)
        except ProtocolError:
            continue
        assert got is None or (isinstance(got, GreedyClaim) and np.isfinite(got.goal_m).all())
    # And it survives a RobotState's round trip on the wire.
    from test_protocol import good_robot_state

    msg = good_robot_state(2)
    st = dataclasses.replace(msg, payload=field)
    assert unpack_payload(decode(encode(st)).payload, "planner", GreedyClaim).goal_m.tolist() == [3.0, -1.5]


def test_a_neighbours_bad_payload_reaches_the_planner_as_none_with_the_reason_recorded():
    world, cores = _mission(planner=GREEDY, steps=3)
    core = cores[0]
    j = min(core.links)
    good = _last_state(cores[j], 0)
    bad = dataclasses.replace(good, payload=np.frombuffer(b"\x81\xa7planner\x92\xacgreedy_claim\x80", np.uint8))
    before = core.rejections
    assert core._payload_of(good, "planner", GreedyClaim) is not None
    assert core._payload_of(bad, "planner", GreedyClaim) is None  # missing field goal_m
    assert core.rejections == before + 1 and "goal_m: missing field" in core.rejected[-1]


def _last_state(sender: RobotCore, to: int) -> RobotState:
    """The RobotState ``sender`` would send ``to`` now (its planner's payload of its last step in it)."""
    return dict(sender._send_states())[to]


def test_a_planner_that_breaks_the_rules_is_named():
    class Bad:
        payload_type = None

        def plan(self, view):
            return plugins.Plan(goal_m=np.array([np.nan, 0.0]), strategy=1, beta_m=0.0)

    with pytest.raises(ValueError, match="planner Bad: goal_m must be 2 finite numbers"):
        plugins.check_plan(Bad().plan(None), Bad(), 4)
    with pytest.raises(ValueError, match="strategy must be one of"):
        plugins.check_plan(plugins.Plan(np.zeros(2), 7, 0.0), Bad(), 4)
    with pytest.raises(ValueError, match="payload must be a None, got GreedyClaim"):
        plugins.check_plan(plugins.Plan(np.zeros(2), 1, 0.0, GreedyClaim(np.zeros(2))), Bad(), 4)


def _same_in_both_engines(tmp_path: Path, scenario: Path, robot: int, step: int) -> dict:
    """Run ``scenario`` with ``robot`` killed at a random moment of ``step`` through the robot processes (one
    robot each, tests/ on their PYTHONPATH, where the example plug-ins are), then in memory with the kill in
    the step the processes' run lost it from; check both wrote the same results, byte for byte, and return
    the process engine's summary.

    A kill at a moment of step S loses the robot from S (it had not commanded S: S is tried again without
    it) or, on a busy machine, from S + 1 (it had: S stands). Either way the run is that of the robot gone
    from the first step it is missing from (docs/design.md), which is what the in-memory kill reproduces.
    """
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(TESTS), os.environ.get("PYTHONPATH", "")])}

    def run(engine: str, kill_step: int, *extra: str) -> dict:
        out = tmp_path / engine
        res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--scenario", str(scenario), "--engine",
                              engine, "--fault", f"kill:{robot}@{kill_step}", "--out", str(out), *extra],
                             cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-3000:]
        return json.loads((out / "summary.json").read_text())

    processes = run("processes", step, "--agents-per-process", "1")
    lost = [(d["robot"], d["step"]) for d in processes["faults"]["robots_lost"]]
    assert len(lost) == 1 and lost[0][0] == robot and lost[0][1] in (step, step + 1), lost
    inmemory = run("inmemory", lost[0][1])
    assert [(d["robot"], d["step"]) for d in inmemory["faults"]["robots_lost"]] == lost
    for name in ("metrics.csv", "targets.csv"):
        assert (tmp_path / "processes" / name).read_bytes() == (tmp_path / "inmemory" / name).read_bytes(), name
    return processes


def test_the_example_plug_in_gives_the_same_run_in_both_engines_with_a_robot_killed(tmp_path):
    # Six robots for 60 s with robot 2 killed at step 11, through the robot processes (one robot each) and
    # in memory: the same files, byte for byte.
    scenario = tmp_path / "greedy.toml"
    scenario.write_text(f'[mission]\nmap = "procedural:3"\nrobots = 6\ntargets = 6\nduration_s = 60.0\nseed = 4\n'
                        f'[robot]\nplanner = "{GREEDY}"\n')
    s = _same_in_both_engines(tmp_path, scenario, robot=2, step=11)
    assert s["failed"] is None
    assert s["scenario"]["robot"]["planner"] == GREEDY


NOTED = "plugins.noted_phd:NotedPhd"


def test_a_filter_plug_in_exchanges_its_payloads_and_keeps_the_interface():
    from plugins.noted_phd import MassNote, NotedPhd

    _, paper = _mission(steps=10)
    _, noted = _mission(steps=10, target_filter=NOTED)
    for i in paper:
        flt = noted[i].target_filter
        assert isinstance(flt, NotedPhd) and flt.notes_checked >= 10 * len(noted[i].links) > 0
        assert all(isinstance(m.payload, MassNote) and m.payload.mass == pytest.approx(float(m.weights.sum()))
                   for m in flt.mirrors.values()) and flt.mirrors
        # Only the payloads are new: the grid PHD's targets, to the bit.
        np.testing.assert_array_equal(noted[i].weights, paper[i].weights)
        np.testing.assert_array_equal(noted[i].result.estimates.positions_m, paper[i].result.estimates.positions_m)
    with pytest.raises(ConfigError, match="robot.filter: .*is no TargetFilter: it has no adopt"):
        RobotConfig(filter="plugins.greedy:GreedyPlanner")


def test_the_filter_plug_in_gives_the_same_run_in_both_engines_with_a_robot_killed(tmp_path):
    scenario = tmp_path / "noted.toml"
    scenario.write_text(f'[mission]\nmap = "procedural:3"\nrobots = 5\ntargets = 5\nduration_s = 40.0\nseed = 2\n'
                        f'[robot]\nfilter = "{NOTED}"\n')
    s = _same_in_both_engines(tmp_path, scenario, robot=1, step=9)
    assert s["failed"] is None and s["stalled"] is None and s["scenario"]["robot"]["filter"] == NOTED
