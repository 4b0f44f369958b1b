"""The world process and the scripted fleet as real, separate processes over Zenoh."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy.cli import DEFAULT_ENDPOINT, build_world, make_parser, world_zenoh_settings
from helpers import messages_equal
from protocol import codec, keys
from protocol.access import run_identities
from protocol.errors import ConfigError
from protocol.io.credentials import write_credentials
from protocol.messages import ClockTick, ErrorReply, GroundTruth, MotionCommand, SensorQuery, WaitReport
from protocol.io.transport import Bus, open_session
from world.io.scripted_fleet import read_record

pytestmark = pytest.mark.process

RUN = "t1"


def world_args(robots: int, steps: int, seed: int = 5, game_map: str = "procedural:1") -> list[str]:
    return ["world", "--run", RUN, "--map", game_map, "--robots", str(robots), "--steps", str(steps),
            "--seed", str(seed), "--targets", "8", "--clutter-rate", "0.5"]


def test_world_and_fleet_readings_match_the_pure_world(procs):
    n, steps = 3, 25
    wargs = world_args(n, steps)
    world = procs.start("world", *wargs, *procs.router.as_args())
    procs.wait_for_endpoint(world)
    robots = [procs.start(f"robot-{i}", "fake-robot", "--run", RUN, "--id", str(i), "--record",
                          str(procs.tmp / f"rec-{i}.bin"), *procs.client.as_args()) for i in range(n)]
    assert world.wait(90) == 0, procs.log("world")
    for r in robots:
        assert r.wait(30) == 0, procs.log("world")
    assert f"world: {steps} steps" in procs.log("world")

    # Replay the recorded commands into the pure world built from the same arguments.
    pure = build_world(make_parser().parse_args(wargs))
    records = {i: read_record(str(procs.tmp / f"rec-{i}.bin")) for i in range(n)}
    assert all(len(r) == steps for r in records.values())
    for k in range(steps):
        for i in range(n):
            reading, _cmd = records[i][k]
            assert reading.step == k
            assert messages_equal(reading, pure.reading(i)), f"robot {i} step {k}"
        pure.advance({i: records[i][k][1].waypoint_m for i in range(n)})
    assert len(records[0][3][0].seen_cells) > 0


def test_the_world_alone_is_a_loopback_router_that_needs_credentials_and_keeps_given_endpoints(tmp_path):
    with pytest.raises(ConfigError, match="needs credentials"):
        world_zenoh_settings(make_parser().parse_args(["world"]))
    creds = write_credentials(tmp_path / "creds", RUN, run_identities(2, 1))
    alone = world_zenoh_settings(make_parser().parse_args(["world", "--users", str(creds.users_file), "--access",
                                                           str(creds.access_file)]))
    assert (alone.mode, alone.listen, alone.connect, alone.multicast_scouting) == ("router", (DEFAULT_ENDPOINT,), (), False)
    assert DEFAULT_ENDPOINT.startswith("tcp/127.0.0.1:")
    given = world_zenoh_settings(make_parser().parse_args(["world", "--listen", "unixsock-stream//tmp/w.sock"]))
    assert given.listen == ("unixsock-stream//tmp/w.sock",)
    client = world_zenoh_settings(make_parser().parse_args(["world", "--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:1"]))
    assert (client.listen, client.connect) == ((), ("tcp/127.0.0.1:1",))


async def _follow_truth_and_poke(procs, until_step: int, kill=None, timeout_s=60.0):
    """Watch ground truth; send garbage to the world; optionally kill a process at a step."""
    with open_session(procs.client) as session:
        bus = Bus(session, asyncio.get_running_loop())
        truth = bus.subscribe(keys.truth_key(RUN))
        last, killed_at, poked = None, None, []
        deadline = time.monotonic() + timeout_s
        while last is None or last.step < until_step:
            _k, data = await asyncio.wait_for(truth.get(), max(0.1, deadline - time.monotonic()))
            last = codec.decode(data, GroundTruth)
            if not poked and last.step >= 2:
                # Malformed query, query for another robot's key, garbage command: all must be survived.
                poked.append(list(bus.replies(keys.sensor_key(RUN, 0), b"\x93garbage", 5.0)))
                poked.append(list(bus.replies(keys.sensor_key(RUN, 0), codec.encode(SensorQuery(robot=1, step=last.step)), 5.0)))
                bus.put(keys.cmd_key(RUN, 0), b"\xc1\xff not a command")
            if kill is not None and killed_at is None and last.step >= kill[1]:
                kill[0].send_signal(signal.SIGKILL)
                killed_at = last.step
        return last, killed_at, poked


def test_world_survives_bad_messages_and_a_killed_robot(procs):
    n, steps = 3, 40
    world = procs.start("world", *world_args(n, steps), *procs.router.as_args())
    procs.wait_for_endpoint(world)
    robots = [procs.start(f"robot-{i}", "fake-robot", "--run", RUN, "--id", str(i), *procs.client.as_args())
              for i in range(n)]
    last, killed_at, poked = asyncio.run(_follow_truth_and_poke(procs, steps, kill=(robots[2], 8)))
    assert world.wait(60) == 0, procs.log("world")
    assert killed_at is not None
    for replies in poked:
        assert len(replies) == 1 and replies[0][0] is False
        err = codec.decode(replies[0][1], ErrorReply)
        assert err.reason
    assert last.step == steps
    log = procs.log("world")
    robot_logs = "\n".join(procs.log(f"robot-{i}") for i in range(n))
    assert list(last.robot_ids) == [0, 1], log + robot_logs  # the killed robot left the ground truth
    assert "robot 2 died" in log and f"world: {steps} steps" in log and "robots retired 1," in log
    assert "bad sensor query" in log and "dropped bad command" in log
    for r in robots[:2]:
        assert r.wait(30) == 0


async def _hold_robot_token_past_the_final_tick(procs, world) -> bool:
    """Join as robot 0, wait for the final tick, stay 2 s; True if the world was still there then."""
    with open_session(procs.client) as session:  # one session: the subscription is declared before the token
        clock = Bus(session, asyncio.get_running_loop()).subscribe(keys.clock_key(RUN))
        token = session.liveliness().declare_token(keys.alive_key(RUN, "robot", 0))
        tick = codec.decode((await asyncio.wait_for(clock.get(), 60.0))[1], ClockTick)
        assert tick.final and tick.step == 0
        await asyncio.sleep(2.0)
        still_there = world.poll() is None
        token.undeclare()  # robot 0 leaves
        return still_there


def test_the_world_goes_only_after_every_live_robot_has_left(procs):
    # Zenoh does not order the world's token vanishing after its final tick: a world that went at once
    # could be seen dead by a robot whose final tick was still on its way.
    world = procs.start("world", *world_args(1, 0), *procs.router.as_args())
    procs.wait_for_endpoint(world)
    assert asyncio.run(_hold_robot_token_past_the_final_tick(procs, world)), "the world went before robot 0 left"
    assert world.wait(30) == 0, procs.log("world")


async def _supervisor_joins_late(procs, world, robot, steps: int) -> dict:
    """Watch as the supervisor would, declaring its token only once the world says it waits for it."""
    with open_session(procs.client) as session:
        bus = Bus(session, asyncio.get_running_loop())
        truth, waits = bus.subscribe(keys.truth_key(RUN)), bus.subscribe(keys.wait_key(RUN, "world", 0))

        async def wait_report(words: str) -> WaitReport:
            async with asyncio.timeout(60.0):
                while True:
                    w = codec.decode((await waits.get())[1], WaitReport)
                    if words in w.waiting_for:
                        return w

        seen: dict = {"before": (await wait_report("the supervisor to come alive")).step}
        seen["truths_before"] = truth.qsize()
        token = session.liveliness().declare_token(keys.alive_key(RUN, "supervisor", 0))
        got = []
        while not got or got[-1] < steps:
            got.append(codec.decode((await asyncio.wait_for(truth.get(), 60.0))[1], GroundTruth).step)
        seen["truth_steps"] = got
        seen["robot_exit"] = await asyncio.to_thread(robot.wait, 60)
        seen["waits_to_leave"] = (await wait_report("the supervisor to leave")).step
        seen["world_there"] = world.poll() is None
        token.undeclare()
        return seen


def test_the_world_starts_after_the_supervisor_and_goes_after_it(procs):
    # The supervisor declares its token after its subscriptions: a world that waits for it loses no step's
    # truth to a late supervisor, and the robots' last estimates still pass its router when it stays.
    steps = 3
    world = procs.start("world", *world_args(1, steps), "--await-supervisor", str(os.getpid()), *procs.router.as_args())
    procs.wait_for_endpoint(world)
    robot = procs.start("robot-0", "fake-robot", "--run", RUN, "--id", "0", *procs.client.as_args())
    seen = asyncio.run(_supervisor_joins_late(procs, world, robot, steps))
    assert seen["before"] == 0 and seen["truths_before"] == 0, seen
    assert seen["truth_steps"] == list(range(steps + 1)), seen  # every step, from step 0
    assert seen["robot_exit"] == 0, procs.log("robot-0")
    assert seen["waits_to_leave"] == steps and seen["world_there"], seen
    assert world.wait(30) == 0, procs.log("world")


def test_a_world_whose_supervisor_dies_before_it_came_alive_gives_up(procs):
    # The supervisor is the world's parent: killed before it declared its token (e.g. SIGKILL while the
    # robots start), the world must not wait for it forever.
    log_path = procs.tmp / "world.log"
    launcher = (
        "import os; from deploy.launch import scout_command, spawn; "
        f"w = spawn(scout_command(*{world_args(1, 3)!r}, '--await-supervisor', str(os.getpid()), "
        f"*{procs.router.as_args()!r}), {str(log_path)!r}); print(w.pid, flush=True)")
    out = subprocess.run([sys.executable, "-c", launcher], capture_output=True, text=True, timeout=60, check=True)
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.2)
    gone = not _alive(pid)
    if not gone:
        os.kill(pid, signal.SIGKILL)
    assert gone, log_path.read_text()
    assert "the supervisor that started this world exited before it came alive" in log_path.read_text()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # an orphan reaped by init is gone; a zombie of ours would still answer signal 0
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _server(robots: int = 2):
    from world.io.process import WorldRunSettings, WorldServer

    world = build_world(make_parser().parse_args(world_args(robots, 5)))
    return WorldServer(world, WorldRunSettings(run_id=RUN, steps=5, expected_robots=robots), bus=None)


def test_the_world_ignores_the_token_command_and_query_of_a_robot_nobody_runs(caplog):
    # An authenticated outsider may speak as robot 2 in a run of robots 0 and 1: the world neither waits
    # for it nor dies of it, and a query for it gets an error.
    server = _server(2)
    gate = server.gate
    for key, kind in ((keys.alive_key(RUN, "robot", 2), "put"), (keys.alive_key(RUN, "robot", 0), "put"),
                      (keys.alive_key(RUN, "robot", 2), "delete"), (keys.alive_key(RUN, "exited", 2), "put"),
                      (keys.alive_key(RUN, "robot", keys.MAX_ID), "put")):
        server.on_liveliness(key, kind)
    assert gate.state == "starting" and gate.waiting_for() == [1] and not gate.retired
    server.on_liveliness(keys.alive_key(RUN, "robot", 1), "put")
    assert gate.state == "running" and gate.live == {0, 1}
    server._prepare_replies()
    ok, data = server.answer_sensor_query(keys.sensor_key(RUN, 2), codec.encode(SensorQuery(robot=2, step=0)))
    assert not ok and "robot 2 is not a robot of this run" in codec.decode(data, ErrorReply).reason
    ok, _ = server.answer_sensor_query(keys.sensor_key(RUN, 0), codec.encode(SensorQuery(robot=0, step=0)))
    assert ok
    for _ in range(50):  # a flood: one log line
        server.on_command(keys.cmd_key(RUN, 2), codec.encode(MotionCommand(step=0, robot=2, waypoint_m=np.zeros(2))))
    assert 2 not in server.commands and not gate.commanded and gate.attempt == 0
    assert server.world.robots == [0, 1] and server.stats.retired == []
    assert server.stats.strangers == 55 and server.stats.bad_messages == 51
    assert caplog.text.count("dropped bad command") == 1 and "(and 49 more" not in caplog.text
    assert caplog.text.count("is not a robot of this run") == 3  # a token, the query, the first command
