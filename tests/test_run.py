"""The mission as real processes: placement-independence, neighbour-only traffic, recording, a killed robot."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from deploy import scenario as scen
from deploy.run import run_mission
from protocol.errors import ConfigError

pytestmark = pytest.mark.process

DETERMINISTIC = ("final_ospa_m", "mean_ospa_last_1000s_m", "final_explored_fraction", "time_to_99pct_explored_s",
                 "messages_per_robot", "bytes_per_robot", "steps_evaluated")


def _scenario(**mission):
    base = dict(map="procedural:3", robots=4, targets=6, duration_s=120.0, seed=2, log_every_steps=20)
    base.update(mission)
    return scen.from_dict({"mission": base})


def test_run_is_the_same_whatever_the_placement_and_only_neighbours_talk(tmp_path):
    one = run_mission(_scenario(), tmp_path / "one", run_id="p1")
    two = run_mission(_scenario(agents_per_process=2), tmp_path / "two", run_id="p2")
    for s in (one, two):
        assert s["world_exit_code"] == 0 and all(c == 0 for c in s["robot_exit_codes"])
        assert s["steps_evaluated"] == 120
        assert s["neighbour_violations"] == 0, s["neighbour_violation_examples"]
        assert sum(s["messages_per_robot"].values()) > 1000
    assert len(two["robot_exit_codes"]) == 2
    assert {k: one[k] for k in DETERMINISTIC} == {k: two[k] for k in DETERMINISTIC}
    # Output files: metrics per step, targets per step, scenario copy, merged recording.
    out = tmp_path / "one"
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("time_s,step,ospa_m") and len(rows) == 121
    assert "truth" in (out / "targets.csv").read_text()
    assert scen.load(out / "scenario.toml").mission.robots == 4
    assert one["recording_error"] is None


def test_merged_recording_has_every_process(tmp_path):
    s = run_mission(_scenario(robots=3, duration_s=25.0, log_every_steps=5), tmp_path, run_id="rec1")
    import rerun.chunk as rc

    reader = rc.RrdReader(str(tmp_path / "recording.rrd"))
    entities = {str(ch.entity_path) for ch in reader.stream()}
    assert any(e.startswith("/world/map") for e in entities)  # world process
    assert any(e.startswith("/world/targets") for e in entities)
    assert any(e.startswith("/metrics/ospa") for e in entities)  # supervisor
    for i in range(3):  # every robot process
        assert f"/robots/{i}/pose" in entities and f"/robots/{i}/cell" in entities
    assert [r.recording_id for r in reader.recordings()] == ["rec1"]
    assert s["world_exit_code"] == 0


def test_killing_a_robot_process_mid_run_still_finishes(tmp_path):
    s = run_mission(_scenario(robots=4, duration_s=80.0), tmp_path, run_id="kill1", kill_robot_process_at=(3, 20))
    assert s["killed_by_fault_injection"] and s["world_exit_code"] == 0
    assert s["steps_evaluated"] == 80
    assert s["robot_exit_codes"][3] != 0 and all(c == 0 for c in s["robot_exit_codes"][:3])
    assert "robot 3 died" in (tmp_path / "world.log").read_text()
    assert s["neighbour_violations"] == 0


def test_bad_scenario_fails_before_anything_starts(tmp_path):
    with pytest.raises(ConfigError, match="mission.robots"):
        scen.from_dict({"mission": {"robots": 0}})
    with pytest.raises(ConfigError, match="robot.partition"):
        scen.from_dict({"robot": {"partition": "hexagons"}})
    with pytest.raises(ConfigError, match="mission.bogus"):
        scen.from_dict({"mission": {"bogus": 1}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission\nrobots = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        scen.load(bad)
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--robots", "-2", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "mission.robots" in res.stderr
    assert not (tmp_path / "o").exists()


def test_scenario_round_trips_through_toml(tmp_path):
    sc = scen.from_dict({"mission": {"robots": 7, "seed": 3}, "robot": {"d_f_m": "inf", "strategy": "coverage"}})
    p = tmp_path / "s.toml"
    p.write_text(sc.to_toml())
    back = scen.load(p)
    assert back.mission == sc.mission and back.world == sc.world
    assert back.robot_config() == sc.robot_config()
    assert back.robot_config().d_f_m == float("inf")
    json.dumps(back.mission.__dict__)


def test_mission_through_a_separate_router_process(tmp_path):
    """The multi-host set-up on loopback: a `scout router` process, everything else its clients."""
    import socket

    from deploy.launch import scout_command, spawn, stop

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(scout_command("router", "--listen", endpoint), str(tmp_path / "router.log"))
    try:
        s = run_mission(_scenario(robots=3, duration_s=30.0), tmp_path / "out", run_id="viarouter",
                        router_endpoint=endpoint)
    finally:
        stop([router])
    assert s["world_exit_code"] == 0 and s["steps_evaluated"] == 30
    assert s["neighbour_violations"] == 0
    assert "router listening" in (tmp_path / "router.log").read_text()
