"""Several hosts: robots on a second router peered with the world's, with the run's credentials and rules."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from deploy import scenario as scen
from deploy.launch import scout_command, spawn, stop, wait_all
from deploy.run import run_mission
from protocol.io.credentials import load_credentials

pytestmark = pytest.mark.process


def _scenario(**mission):
    base = dict(map="procedural:3", robots=4, targets=6, duration_s=30.0, seed=2, log_every_steps=20,
                agents_per_process=2, neighbour_audit="full")
    base.update(mission)
    return scen.from_dict({"mission": base})


def _digest(out: Path) -> tuple[str, str]:
    return tuple(hashlib.sha256((out / f).read_bytes()).hexdigest() for f in ("metrics.csv", "targets.csv"))


def test_two_peered_routers_give_the_same_results_as_one_host(tmp_path):
    """Host A: router A, the world, the supervisor and robots 0-1; host B: router B (peered with A) and
    robots 2-3, started by hand as the README says. The same seed gives the same files as one host."""
    sc = _scenario()
    local = run_mission(sc, tmp_path / "one-host", run_id="mesh")
    assert local["failed"] is None and local["steps_evaluated"] == 30

    creds_dir = tmp_path / "creds"
    made = spawn(scout_command("credentials", "--run", "mesh", "--robots", "4", "--agents-per-process", "2",
                               "--routers", "2", "--out", str(creds_dir)), str(tmp_path / "credentials.log"))
    assert wait_all([made], 60.0) == [0], (tmp_path / "credentials.log").read_text()
    creds = load_credentials(creds_dir)
    a, b = f"unixsock-stream/{tmp_path}/a.sock", f"unixsock-stream/{tmp_path}/b.sock"
    rules = ["--users", str(creds.users_file), "--access", str(creds.access_file)]
    procs = [spawn(scout_command("router", "--listen", a, *rules, "--credentials", str(creds.file_of("router-0"))),
                   str(tmp_path / "router-a.log"))]
    try:
        procs.append(spawn(scout_command("router", "--listen", b, "--connect", a, *rules,
                                         "--credentials", str(creds.file_of("router-1"))),
                           str(tmp_path / "router-b.log")))
        scenario_file = tmp_path / "scenario.toml"
        scenario_file.write_text(sc.to_toml())
        procs.append(spawn(scout_command("robot", "--run", "mesh", "--ids", "2,3", "--scenario", str(scenario_file),
                                         "--connect", b, "--credentials", str(creds.file_of("robots-2"))),
                           str(tmp_path / "robots-2.log")))
        two = run_mission(sc, tmp_path / "two-hosts", router_endpoint=a, credentials=creds,
                          remote_robots=frozenset({2, 3}))
        assert wait_all(procs[2:], 30.0) == [0], (tmp_path / "robots-2.log").read_text()[-2000:]
    finally:
        stop(procs)
    assert two["failed"] is None and two["stalled"] is None and two["steps_evaluated"] == 30
    assert len(two["robot_exit_codes"]) == 1  # robots 0-1 only were started by the supervisor
    assert two["neighbour_violations"] == 0
    assert _digest(tmp_path / "two-hosts") == _digest(tmp_path / "one-host")
    assert "robots [2, 3] done" in (tmp_path / "robots-2.log").read_text()
