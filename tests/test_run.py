"""The mission as real processes: placement-independence, neighbour-only traffic, recording, a killed robot."""

from __future__ import annotations

import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from deploy import scenario as scen
from deploy.launch import group_alive, scout_command, spawn, stop, wait_for_endpoint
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
        # What the same bytes need: the code and the Python and package versions it ran on.
        assert s["versions"]["python"] == platform.python_version()
        assert s["versions"]["packages"]["numpy"] == np.__version__ and None not in s["versions"]["packages"].values()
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
    """A headless Rerun gRPC server that writes everything it receives to ``save_to`` (no display needed).

    Without ``--bind``: a run gives its viewer command the address to listen on (Rerun takes ``--bind``
    once only)."""
    return [RERUN, "--serve-grpc", "--save", str(save_to)]


def _listening_on(port: int) -> set[str]:
    """The local addresses of the TCP sockets listening on ``port`` (``/proc/net/tcp`` and ``tcp6``)."""
    found = set()
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            address, hex_port = local.split(":")
            if state != "0A" or int(hex_port, 16) != port:  # 0A: LISTEN
                continue
            raw = b"".join(bytes.fromhex(address[k:k + 8])[::-1] for k in range(0, len(address), 8))
            found.add(socket.inet_ntop(family, raw))
    return found


def _other_interface_address() -> str | None:
    """An IPv4 address of this machine that is not loopback (None when it has none)."""
    import fcntl
    import struct

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _index, name in socket.if_nameindex():
            try:  # SIOCGIFADDR: the interface's IPv4 address
                packed = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))
            except OSError:
                continue
            address = socket.inet_ntoa(packed[20:24])
            if not address.startswith("127."):
                return address
    return None


def _reachable(host: str, port: int) -> bool:
    try:
        socket.create_connection((host, port), 2.0).close()
        return True
    except OSError:
        return False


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


def test_connect_streams_every_process_to_a_running_viewer_and_still_saves(tmp_path, rerun_env):
    """`scout run --connect URL` with a headless collector in the viewer's place."""
    port = _free_port()
    live = tmp_path / "live.rrd"
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    collector = spawn([*_collector_command(live), "--bind", "127.0.0.1", "--port", str(port)],
                      str(tmp_path / "collector.log"))
    try:
        _wait_listening(port, 30.0, collector)
        s = run_mission(_scenario(robots=3, duration_s=25.0, log_every_steps=5), tmp_path / "out", run_id="live1",
                        connect_url=url)
        _wait_file_settled(live)
    finally:
        stop([collector])  # SIGINT, SIGTERM, SIGKILL to its process group (a Python wrapper and the binary)
    assert not group_alive(collector.pid)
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
    """`--viewer` with a headless collector as the viewer command (the real viewer needs a display): the
    run binds it to loopback, where it is the only listener on its port."""
    from deploy import run

    port = _free_port()
    live = tmp_path / "live.rrd"
    before = len(run.VIEWERS)
    try:
        s = run_mission(_scenario(robots=2, duration_s=15.0, log_every_steps=5), tmp_path / "out", run_id="view1",
                        viewer=True, viewer_command=_collector_command(live), viewer_port=port)
        viewer = run.VIEWERS[before]
        assert s["viewer_pid"] == viewer.pid and viewer.poll() is None  # left running for the user
        assert viewer.args[-4:] == ["--bind", "127.0.0.1", "--port", str(port)]
        assert _listening_on(port) == {"127.0.0.1"}
        other = _other_interface_address()
        if other is not None:
            assert not _reachable(other, port), f"the viewer answers on {other}"
        _wait_file_settled(live)
    finally:
        started = run.VIEWERS[before:]
        stop(started)
        del run.VIEWERS[before:]
    assert len(started) == 1 and not group_alive(started[0].pid)
    assert s["recording_streamed_to"] == f"rerun+http://127.0.0.1:{port}/proxy"
    entities, ids = _read_rrd(live)
    _assert_every_process(entities, 2)
    assert ids == ["view1"]
    assert s["recording_error"] is None and (tmp_path / "out" / "recording.rrd").exists()


def test_the_viewer_listens_on_loopback_unless_another_address_is_asked_for(tmp_path, rerun_env):
    """The real `rerun` (its headless gRPC server) as the run starts its viewer: on loopback by default, so
    another interface of this machine does not reach it; on the address given with ``--viewer-bind``."""
    from deploy import run
    from deploy.cli import make_parser
    from deploy.run import _start_viewer, viewer_url

    other = _other_interface_address()
    if other is None:
        pytest.skip("this machine has no network interface besides loopback to try the viewer from")
    assert make_parser().parse_args(["run"]).viewer_bind == "127.0.0.1"
    assert make_parser().parse_args(["run", "--viewer-bind", "0.0.0.0"]).viewer_bind == "0.0.0.0"
    for bind, listening, reached in (("127.0.0.1", {"127.0.0.1"}, False), ("0.0.0.0", {"0.0.0.0"}, True)):
        port = _free_port()
        out = tmp_path / bind
        out.mkdir()
        viewer = _start_viewer(out, [RERUN, "--serve-grpc"], port, bind)
        try:
            _wait_listening(port, 60.0, viewer)
            assert _listening_on(port) == listening
            assert _reachable(other, port) is reached, (bind, other)
            assert viewer_url(bind, port) == f"rerun+http://127.0.0.1:{port}/proxy"
        finally:
            stop([viewer])  # its process group: the Python wrapper and the binary
            run.VIEWERS.remove(viewer)
        assert not group_alive(viewer.pid)
    assert viewer_url("192.0.2.7", 9876) == "rerun+http://192.0.2.7:9876/proxy"
    assert viewer_url("fd00::2", 9876) == "rerun+http://[fd00::2]:9876/proxy"
    with pytest.raises(ConfigError, match="--viewer-bind"):
        viewer_url("localhost:9876", 9876)


def test_killing_a_robot_process_mid_run_still_finishes(tmp_path):
    sc = scen.with_overrides(_scenario(robots=4, duration_s=80.0), faults=["kill:3@20"])
    s = run_mission(sc, tmp_path, run_id="kill1")
    assert [f["robot"] for f in s["faults"]["process_faults"]] == [3] and s["world_exit_code"] == 0
    assert s["failed"] is None  # the loss is the fault's
    assert s["steps_evaluated"] == 80
    assert s["robot_exit_codes"][3] != 0 and all(c == 0 for c in s["robot_exit_codes"][:3])
    assert "robot 3 died" in (tmp_path / "world.log").read_text()
    assert s["neighbour_violations"] == 0
    # The default sampled audit checked the traffic of its first window (steps 0-9) only.
    audit = s["neighbour_audit"]
    assert audit["mode"] == "sampled" and "messages_seen_per_robot" not in audit
    assert 5 <= audit["steps_checked"] <= 11  # steps 0-9, and 10 for the checkpoints sent in step 9
    assert 0 < audit["messages_checked"] < sum(s["messages_per_robot"].values())


def test_a_robot_lost_without_an_injected_fault_fails_the_run_and_one_lost_to_its_fault_does_not(
        tmp_path, monkeypatch, capsys):
    """Robot 1's process is SIGKILLed by hand in step 8 (no fault of the plan): the team goes on, and
    `scout run` names the loss and exits 1. The same loss through ``--fault kill:1@8`` is a success."""
    from deploy import cli
    from deploy import run as runmod

    on_step = runmod.FaultInjector.on_step
    killed = []

    def kill_robot_1_in_step_8(self, step, loop, t0):
        on_step(self, step, loop, t0)
        if step == 8 and not killed:
            killed.append(step)
            self.robots[1].send_signal(signal.SIGKILL)

    args = ["run", "--map", "procedural:3", "--robots", "3", "--targets", "4", "--duration", "30", "--seed", "1",
            "--agents-per-process", "1"]
    monkeypatch.setattr(runmod.FaultInjector, "on_step", kill_robot_1_in_step_8)
    assert cli.main([*args, "--out", str(tmp_path / "by-hand")]) == 1
    s = json.loads((tmp_path / "by-hand" / "summary.json").read_text())
    assert killed and s["steps_evaluated"] == 30 and s["stalled"] is None and s["world_exit_code"] == 0
    [(robot, step)] = [(d["robot"], d["step"]) for d in s["faults"]["robots_lost"]]
    assert robot == 1 and step >= 8 and s["faults"]["process_faults"] == []
    assert s["failed"] == {"robot 1": f"lost at step {step} without an injected fault"}
    assert f"scout run: FAILED: robot 1 lost at step {step} without an injected fault" in capsys.readouterr().err

    monkeypatch.undo()
    assert cli.main([*args, "--fault", "kill:1@8", "--out", str(tmp_path / "fault")]) == 0
    s = json.loads((tmp_path / "fault" / "summary.json").read_text())
    assert [d["robot"] for d in s["faults"]["robots_lost"]] == [1] and s["failed"] is None
    assert "FAILED" not in capsys.readouterr().err


def test_a_loss_is_explained_only_by_a_fault_that_acted_on_its_process_by_its_step():
    from deploy.run import explained_losses, unexplained_losses

    holders = [[0, 1], [2, 3], [4]]  # two robots per process
    done = [dict(kind="kill", robot=1, step=6, planned_step=5, process=0),  # takes robot 0 with it
            dict(kind="kill", robot=0, step=9, planned_step=9, process=0, result="already exited"),
            dict(kind="freeze", robot=4, step=12, planned_step=12, process=2, seconds=5.0)]
    explained = explained_losses(done, holders)
    assert explained == {0: 5, 1: 5, 4: 12}
    assert unexplained_losses([(0, 5), (1, 6), (4, 13)], explained) == {}
    assert unexplained_losses([(1, 4), (2, 15)], explained) == {  # before its fault's step; no fault at all
        "robot 1": "lost at step 4 without an injected fault", "robot 2": "lost at step 15 without an injected fault"}
    # A process killed by a signal after the last step the world showed: its robots are lost too.
    assert unexplained_losses([], explained, {1: (-9, 29), 2: (0, 29)}, holders) == {
        "robot 2": "its process was killed by signal 9 after step 29 without an injected fault",
        "robot 3": "its process was killed by signal 9 after step 29 without an injected fault"}
    assert unexplained_losses([], explained, {0: (-9, 7)}, holders) == {}
    # Without processes (the in-memory engine) a kill explains its own robot only.
    assert explained_losses([dict(kind="kill", robot=3, step=2, planned_step=2, delivery=4),
                             dict(kind="kill", robot=3, step=8, result="already dead")]) == {3: 2}


def test_an_output_folder_is_this_run_s_alone_unless_the_earlier_run_is_replaced(tmp_path):
    from deploy.run import claim_output_folder

    claim_output_folder(tmp_path / "new")  # missing: fine (the run makes it)
    assert not (tmp_path / "new").exists()
    (tmp_path / "empty").mkdir()
    claim_output_folder(tmp_path / "empty")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("not a run's")
    claim_output_folder(mine)
    for marker in ("summary.json", "scenario.toml", "metrics.csv", "parts", "world.log", "robot-3.log"):
        earlier = tmp_path / f"earlier-{marker}"
        earlier.mkdir()
        (earlier / marker).mkdir() if marker == "parts" else (earlier / marker).write_text("earlier")
        with pytest.raises(ConfigError, match=re.escape(f"--out: {earlier} holds an earlier run ({marker}")):
            claim_output_folder(earlier)
        assert [p.name for p in earlier.iterdir()] == [marker]
    (mine / "summary.json").write_text("{}")
    (mine / "parts").mkdir()
    (mine / "parts" / "robot-9.json").write_text("{}")
    claim_output_folder(mine, force=True)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    (tmp_path / "a-file").write_text("")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        claim_output_folder(tmp_path / "a-file", force=True)


def _earlier_run(out: Path) -> dict:
    """An earlier run's folder: its summary, scenario, metrics, a robot's stats and a recording part (with
    an entity and recording id of its own), and a file of the user's. Returns what every file holds."""
    import rerun as rr

    from protocol.io import recording

    (out / "parts").mkdir(parents=True)
    (out / "summary.json").write_text('{"run_id": "stale"}')
    (out / "scenario.toml").write_text("# stale\n")
    (out / "metrics.csv").write_text("stale\n")
    (out / "parts" / "robot-9.json").write_text(json.dumps({"robot": 9, "steps": 99, "sent_by_kind":
                                                            {"robot_state": [5, 500]}}))
    rec = recording.open_recording("stale", str(out / "parts" / "stale.rrd"))
    rec.log("stale/points", rr.Points2D([[0.0, 0.0]]))
    recording.close_recording(rec)
    (out / "run.log").write_text("the user's\n")
    return _files(out)


def _files(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def test_an_earlier_run_s_folder_is_refused_and_with_force_replaced_leaving_no_stale_part(tmp_path, rerun_env):
    from deploy.inmemory import run_inmemory

    out = tmp_path / "out"
    before = _earlier_run(out)
    sc = _scenario(robots=2, duration_s=12.0, log_every_steps=5)
    for engine in (run_mission, run_inmemory):
        with pytest.raises(ConfigError, match="holds an earlier run"):
            engine(sc, out)
        assert _files(out) == before  # nothing of the earlier run touched
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--map", "procedural:3", "--robots", "2",
                          "--duration", "12", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        f"scout run: error: --out: {out} holds an earlier run (metrics.csv, parts/, scenario.toml, summary.json): "
        "choose another folder, or add --force to replace that run"], res.stderr
    assert _files(out) == before

    s = run_mission(sc, out, run_id="fresh1", force=True)
    assert s["steps_evaluated"] == 12 and s["failed"] is None
    assert sorted(s["robot_stats"]) == ["0", "1"]  # the stale robot-9.json was not counted
    assert set(s["traffic_by_kind"]) == set(s["robot_stats"]["0"]["sent_by_kind"]) | set(
        s["robot_stats"]["1"]["sent_by_kind"])
    entities, ids = _read_rrd(out / "recording.rrd")  # the stale part was not merged
    assert ids == ["fresh1"] and not any(e.startswith("/stale") for e in entities)
    _assert_every_process(entities, 2)
    assert json.loads((out / "summary.json").read_text())["run_id"] == "fresh1"
    assert (out / "run.log").read_text() == "the user's\n"  # not a run's file: kept
    assert not list((out / "parts").glob("*.rrd"))


def test_the_in_memory_engine_claims_its_folder_and_fails_no_run_for_its_faults_losses(tmp_path):
    from deploy.inmemory import run_inmemory

    sc = scen.with_overrides(_scenario(robots=4, duration_s=20.0), faults=["kill-random:0.5"])
    out = tmp_path / "mem"
    s = run_inmemory(sc, out)
    lost = {d["robot"] for d in s["faults"]["robots_lost"]}
    assert lost and lost <= {f["robot"] for f in s["faults"]["process_faults"]} and s["failed"] is None
    first = _files(out)
    with pytest.raises(ConfigError, match="holds an earlier run"):
        run_inmemory(sc, out)
    assert _files(out) == first
    again = run_inmemory(sc, out, force=True)
    assert again["failed"] is None
    for name in ("metrics.csv", "targets.csv", "scenario.toml"):
        assert (out / name).read_bytes() == first[name]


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


def test_a_router_open_on_tcp_needs_credentials_and_a_run_on_it_needs_the_runs(tmp_path):
    """An open TCP port with no credentials would let anyone in: `scout router` refuses it in one line, and a
    run on an external router without the run's credentials is refused before anything starts (the
    multi-host set-up itself: tests/test_hosts.py)."""
    done = subprocess.run(scout_command("router", "--listen", "tcp/127.0.0.1:1"), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "needs credentials" in done.stderr and len(done.stderr.splitlines()) == 1
    with pytest.raises(ConfigError, match="credentials"):
        run_mission(_scenario(robots=3, duration_s=30.0), tmp_path / "out", router_endpoint="tcp/127.0.0.1:1")
    assert not (tmp_path / "out" / "summary.json").exists()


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


@pytest.mark.parametrize("which", ["tracking", "estimators", "phd-floor", "shadow"])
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


def test_ctrl_c_while_the_processes_start_writes_an_interrupted_summary(tmp_path):
    """SIGINT as soon as `scout run` has started (its processes still importing, before the supervision's own
    handlers): the summary says the run was interrupted."""
    out = tmp_path / "run"
    proc = subprocess.Popen(scout_command("run", "--map", "procedural:3", "--robots", "3", "--targets", "3",
                                          "--duration", "60", "--out", str(out)),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout.readline().startswith("scout run:")
        deadline = time.monotonic() + 60
        while not (out / "world.log").exists() and time.monotonic() < deadline:  # the world is being forked
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary.get("steps_evaluated", 0) < 60


def test_the_phd_floor_bench_scores_the_tomb_filter_on_the_same_scans():
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "phd-floor", "--steps", "12", "--skip", "4",
                          "--seed", "3"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-800:]
    lines = [ln for ln in res.stdout.splitlines() if ln.strip().startswith("TOMB/P,")]
    assert len(lines) == 4  # with the robots' clutter and without, each with 3 rounds and with 1
    for ln in lines:
        total, loc, card = (float(v) for v in re.findall(r"OSPA ([\d.]+) m = localisation ([\d.]+) \+ cardinality ([\d.]+)", ln)[0])
        assert 0.0 <= total <= 10.0 and total == pytest.approx(loc + card, abs=2e-3)


def test_the_shadow_bench_scores_the_team_and_two_central_filters_on_the_same_scans():
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "shadow", "--steps", "6", "--skip", "3",
                          "--seed", "1"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-800:]
    names = [ln.split("OSPA")[0].strip() for ln in res.stdout.splitlines() if " OSPA " in ln]
    assert names == ["team (its PHD)", "central PHD", "central TOMB/P"]
