"""The mission as real processes: placement-independence, neighbour-only traffic, recording, a killed robot."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from deploy import scenario as scen
from deploy.launch import spawn, stop, wait_for_endpoint
from deploy.run import run_mission
from helpers import assert_nothing_left, pids_of_role, processes_mentioning, start_cli_run, stop_all, wait_for_steps
from protocol.errors import ConfigError

pytestmark = pytest.mark.process

DETERMINISTIC = ("final_ospa_m", "mean_ospa_last_1000s_m", "final_explored_fraction", "time_to_99pct_explored_s",
                 "messages_per_robot", "bytes_per_robot", "steps_evaluated")


def _scenario(**mission):
    base = dict(map="procedural:3", robots=4, targets=6, duration_s=120.0, seed=2, log_every_steps=20)
    base.update(mission)
    return scen.from_dict({"mission": base})


def test_run_is_the_same_whatever_the_placement_and_only_neighbours_talk(tmp_path):
    one = run_mission(_scenario(neighbour_audit="full"), tmp_path / "one", run_id="p1")
    two = run_mission(_scenario(agents_per_process=2, neighbour_audit="full"), tmp_path / "two", run_id="p2")
    for s in (one, two):
        assert s["world_exit_code"] == 0 and all(c == 0 for c in s["robot_exit_codes"])
        assert s["steps_evaluated"] == 120
        assert s["neighbour_violations"] == 0, s["neighbour_violation_examples"]
        assert sum(s["messages_per_robot"].values()) > 1000
        # The full audit saw every message the robots say they sent, and checked each one.
        audit = s["neighbour_audit"]
        assert audit["messages_seen_per_robot"] == s["messages_per_robot"]
        assert audit["bytes_seen_per_robot"] == s["bytes_per_robot"]
        assert audit["messages_checked"] == sum(s["messages_per_robot"].values())
        assert sorted(s["robot_stats"]) == ["0", "1", "2", "3"]
        assert sum(r["fields_adopted"] for r in s["robot_stats"].values()) > 0  # shared distance fields were used
    assert len(two["robot_exit_codes"]) == 2
    assert {k: one[k] for k in DETERMINISTIC} == {k: two[k] for k in DETERMINISTIC}
    # Output files: metrics per step, targets per step, scenario copy, merged recording.
    out = tmp_path / "one"
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("time_s,step,ospa_m") and len(rows) == 121
    assert "truth" in (out / "targets.csv").read_text()
    assert scen.load(out / "scenario.toml").mission.robots == 4
    assert one["recording_error"] is None


def _read_rrd(path) -> tuple[set[str], list[str]]:
    """Entity paths and recording ids of an .rrd file (a collector's file has no footer: Rerun warns)."""
    import rerun.chunk as rc

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = rc.RrdReader(str(path))
        return {str(ch.entity_path) for ch in reader.stream()}, [r.recording_id for r in reader.recordings()]


def _assert_every_process(entities: set[str], robots: int) -> None:
    assert any(e.startswith("/world/map") for e in entities)  # world process
    assert any(e.startswith("/world/targets") for e in entities)
    assert any(e.startswith("/metrics/ospa") for e in entities)  # supervisor
    for i in range(robots):  # every robot process
        assert f"/robots/{i}/pose" in entities and f"/robots/{i}/cell" in entities


def test_merged_recording_has_every_process(tmp_path):
    s = run_mission(_scenario(robots=3, duration_s=25.0, log_every_steps=5), tmp_path, run_id="rec1")
    entities, ids = _read_rrd(tmp_path / "recording.rrd")
    _assert_every_process(entities, 3)
    assert ids == ["rec1"]
    assert s["world_exit_code"] == 0


RERUN = str(Path(sys.executable).with_name("rerun"))


@pytest.fixture
def rerun_env(tmp_path, monkeypatch):
    """The rerun CLI's config and data in tmp_path, analytics off (as deploy/run.py does for merging)."""
    cfg = tmp_path / "rerun-cfg"
    cfg.mkdir()
    monkeypatch.setenv("XDG_CONFIG_HOME", str(cfg))
    monkeypatch.setenv("XDG_DATA_HOME", str(cfg))
    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=60, start_new_session=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _collector_command(save_to: Path) -> list[str]:
    """A headless Rerun gRPC server that writes everything it receives to ``save_to`` (no display needed)."""
    return [RERUN, "--serve-grpc", "--bind", "127.0.0.1", "--save", str(save_to)]


def _wait_listening(port: int, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.5).close()
            return
        except OSError:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"collector exited with code {proc.returncode}") from None
            if time.monotonic() > deadline:
                raise RuntimeError(f"nothing listening on port {port} after {timeout_s} s") from None
            time.sleep(0.05)


def _wait_file_settled(path: Path, timeout_s: float = 10.0) -> None:
    """Until the collector has written what it received (size unchanged for 0.5 s), at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        size = path.stat().st_size if path.exists() else -1
        if size != last:
            last, since = size, time.monotonic()
        elif size > 0 and time.monotonic() - since >= 0.5:
            return
        time.sleep(0.1)


def _group_alive(pgid: int) -> bool:
    """Whether any live (non-zombie) process is in process group ``pgid``."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path("/proc", d, "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # state ppid pgrp ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def test_connect_streams_every_process_to_a_running_viewer_and_still_saves(tmp_path, rerun_env):
    """`scout run --connect URL` with a headless collector in the viewer's place."""
    port = _free_port()
    live = tmp_path / "live.rrd"
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    collector = spawn([*_collector_command(live), "--port", str(port)], str(tmp_path / "collector.log"))
    try:
        _wait_listening(port, 30.0, collector)
        s = run_mission(_scenario(robots=3, duration_s=25.0, log_every_steps=5), tmp_path / "out", run_id="live1",
                        connect_url=url)
        _wait_file_settled(live)
    finally:
        stop([collector])  # SIGINT, SIGTERM, SIGKILL to its process group (a Python wrapper and the binary)
    assert not _group_alive(collector.pid)
    assert s["world_exit_code"] == 0 and all(c == 0 for c in s["robot_exit_codes"])
    entities, ids = _read_rrd(live)  # what the viewer got: every process, one recording
    _assert_every_process(entities, 3)
    assert ids == ["live1"]
    # The run also saved and merged its parts, as without --connect.
    assert s["recording"] == str(tmp_path / "out" / "recording.rrd") and s["recording_error"] is None
    assert s["recording_streamed_to"] == url and s["viewer_pid"] is None
    entities, ids = _read_rrd(tmp_path / "out" / "recording.rrd")
    _assert_every_process(entities, 3)
    assert ids == ["live1"]
    assert not list((tmp_path / "out" / "parts").glob("*.rrd"))


def test_viewer_option_starts_the_viewer_command_and_streams_to_it(tmp_path, rerun_env):
    """`--viewer` with a headless collector as the viewer command (the real viewer needs a display)."""
    from deploy import run

    port = _free_port()
    live = tmp_path / "live.rrd"
    before = len(run.VIEWERS)
    try:
        s = run_mission(_scenario(robots=2, duration_s=15.0, log_every_steps=5), tmp_path / "out", run_id="view1",
                        viewer=True, viewer_command=_collector_command(live), viewer_port=port)
        viewer = run.VIEWERS[before]
        assert s["viewer_pid"] == viewer.pid and viewer.poll() is None  # left running for the user
        _wait_file_settled(live)
    finally:
        started = run.VIEWERS[before:]
        stop(started)
        del run.VIEWERS[before:]
    assert len(started) == 1 and not _group_alive(started[0].pid)
    assert s["recording_streamed_to"] == f"rerun+http://127.0.0.1:{port}/proxy"
    entities, ids = _read_rrd(live)
    _assert_every_process(entities, 2)
    assert ids == ["view1"]
    assert s["recording_error"] is None and (tmp_path / "out" / "recording.rrd").exists()


def test_killing_a_robot_process_mid_run_still_finishes(tmp_path):
    sc = scen.with_overrides(_scenario(robots=4, duration_s=80.0), faults=["kill:3@20"])
    s = run_mission(sc, tmp_path, run_id="kill1")
    assert [f["robot"] for f in s["faults"]["process_faults"]] == [3] and s["world_exit_code"] == 0
    assert s["steps_evaluated"] == 80
    assert s["robot_exit_codes"][3] != 0 and all(c == 0 for c in s["robot_exit_codes"][:3])
    assert "robot 3 died" in (tmp_path / "world.log").read_text()
    assert s["neighbour_violations"] == 0
    # The default sampled audit checked the traffic of its first window (steps 0-9) only.
    audit = s["neighbour_audit"]
    assert audit["mode"] == "sampled" and "messages_seen_per_robot" not in audit
    assert 5 <= audit["steps_checked"] <= 11  # steps 0-9, and 10 for the checkpoints sent in step 9
    assert 0 < audit["messages_checked"] < sum(s["messages_per_robot"].values())


def test_bad_scenario_fails_before_anything_starts(tmp_path):
    with pytest.raises(ConfigError, match="mission.robots"):
        scen.from_dict({"mission": {"robots": 0}})
    with pytest.raises(ConfigError, match="robot.partition"):
        scen.from_dict({"robot": {"partition": "hexagons"}})
    with pytest.raises(ConfigError, match="mission.bogus"):
        scen.from_dict({"mission": {"bogus": 1}})
    with pytest.raises(ConfigError, match="mission.neighbour_audit"):
        scen.from_dict({"mission": {"neighbour_audit": "some"}})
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


def test_the_robots_know_nothing_of_the_true_target_count():
    """The robots' configuration is what a team knows before it enters: the same whatever the truth."""
    few = scen.from_dict({"mission": {"targets": 10, "seed": 0}})
    many = scen.from_dict({"mission": {"targets": 40, "seed": 0}})
    assert few.world_config().targets.count != many.world_config().targets.count
    assert few.robot_config() == many.robot_config()
    # The initial PHD is a density over the grid, so its expected count depends on the map, not the truth.
    assert few.robot_config().prior_per_m2 * 100 * 100 == pytest.approx(20.0)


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


def test_ctrl_c_stops_every_process_even_a_hung_one_and_keeps_what_was_recorded(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    proc = start_cli_run(out)
    try:
        wait_for_steps(out, proc, 15)
        assert len(processes_mentioning(str(out))) == 6  # the supervisor, its zygote, the world and 3 robots
        os.kill(pids_of_role(out, "robot")[0], 19)  # SIGSTOP: a robot that hangs must be killed too
        proc.send_signal(2)  # SIGINT, as Ctrl-C in a terminal
        assert proc.wait(60) == 130
        assert_nothing_left(out)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["interrupted"] is True
        assert 15 <= summary["steps_evaluated"] < 5000
        rows = (out / "metrics.csv").read_text().splitlines()
        assert len(rows) - 1 == summary["steps_evaluated"]
        assert (out / "recording.rrd").stat().st_size > 0 and summary["recording_error"] is None
    finally:
        stop_all(proc, out)


def test_a_crashed_world_stops_the_run_cleanly(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    proc = start_cli_run(out)
    try:
        wait_for_steps(out, proc, 10)
        world = pids_of_role(out, "world")
        assert len(world) == 1
        os.kill(world[0], 9)
        assert proc.wait(60) == 1  # the world did not exit 0
        assert_nothing_left(out)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["world_exit_code"] == -9
        assert summary["steps_evaluated"] >= 10
        assert summary["recording_error"] is None
    finally:
        stop_all(proc, out)


def test_profile_dir_gets_a_cprofile_dump_per_process(tmp_path):
    import pstats

    env = {**os.environ, "SCOUT_PROFILE_DIR": str(tmp_path)}
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "visibility", "--repeats", "3"], env=env,
                         capture_output=True, timeout=120)
    assert res.returncode == 0, res.stderr.decode()[-500:]
    dumps = list(tmp_path.glob("bench-*.prof"))
    assert len(dumps) == 1
    names = {fn for (_file, _line, fn) in pstats.Stats(str(dumps[0])).stats}
    assert "field_of_view" in names


@pytest.mark.parametrize("which", ["tracking", "estimators", "phd-floor"])
def test_a_bench_with_no_step_to_measure_is_refused_in_one_line(which):
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", which, "--steps", "5", "--skip", "5"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "scout bench: error: bench.skip: the figures are taken over steps --skip..--steps-1: need 0 <= skip < "
        "steps, got skip 5 and steps 5"]


def test_the_wait_for_a_slow_world_to_listen_is_reported_and_ends_when_it_dies(tmp_path):
    # A busy machine can take minutes to import: the wait is reported meanwhile.
    sock = tmp_path / "router.sock"
    slow = subprocess.Popen([sys.executable, "-c", f"import time; time.sleep(1.0); open({str(sock)!r}, 'w')"])
    reports = []
    wait_for_endpoint(slow, f"unixsock-stream/{sock}", 60.0, report=reports.append, report_every_s=0.2)
    assert sock.exists() and reports and reports == sorted(reports)
    slow.wait(10)
    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(4)"])
    with pytest.raises(RuntimeError, match="exited with code 4 before listening"):
        wait_for_endpoint(dead, f"unixsock-stream/{tmp_path / 'never.sock'}", 600.0)
