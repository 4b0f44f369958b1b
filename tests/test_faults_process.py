"""Fault injection on real processes: kills and freezes at random moments, message faults, load, stalls.

The bar: the fleet carries on without the dead, a frozen robot is retired
and leaves, message faults and machine load change only the wall time, and a
run that stops making progress is reported as stalled, never waited out.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from deploy import scenario as scen
from deploy.run import run_mission
from helpers import assert_nothing_left, pids_of_role, run_processes, stop_all, wait_for_steps

pytestmark = pytest.mark.process


def _scenario(faults=(), **mission):
    base = dict(map="procedural:3", robots=4, targets=6, duration_s=60.0, seed=2, log_every_steps=20)
    base.update(mission)
    return scen.from_dict({"mission": base, "faults": {"inject": list(faults)}})


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


def _robot_steps(out: Path) -> dict[int, int]:
    return {int(p.stem.split("-")[1]): json.loads(p.read_text())["steps"] for p in (out / "parts").glob("robot-*.json")}


def test_robots_killed_at_random_moments_inside_steps_do_not_stop_the_fleet(tmp_path):
    s = run_mission(_scenario(["kill:3@12", "kill:1@25"], robots=5, duration_s=50.0), tmp_path, run_id="kills")
    assert s["stalled"] is None and s["world_exit_code"] == 0 and s["failed"] is None  # the faults' losses
    assert s["steps_evaluated"] == 50
    done = {(f["robot"], f["planned_step"]) for f in s["faults"]["process_faults"]}
    assert done == {(3, 12), (1, 25)}
    for f in s["faults"]["process_faults"]:
        assert f["step"] >= f["planned_step"]
    lost = {d["robot"]: d["step"] for d in s["faults"]["robots_lost"]}
    assert set(lost) == {1, 3} and lost[3] >= 12 and lost[1] >= 25
    assert [c for i, c in enumerate(s["robot_exit_codes"]) if i not in (1, 3)] == [0, 0, 0]
    # Every survivor did every step: the world never went on without a live robot's command.
    steps = _robot_steps(tmp_path)
    assert {i: steps[i] for i in (0, 2, 4)} == {0: 50, 2: 50, 4: 50}
    assert "no command" not in (tmp_path / "world.log").read_text()
    rows = _rows(tmp_path / "metrics.csv")
    assert len(rows) == 51 and all(float(r[-1]) > 0 for r in rows[1:])  # the PHD mass column is there
    # Their PHD mass was taken over by a live link (what each held at its last status, about).
    held = sum(d["phd_mass_held"] for d in s["faults"]["robots_lost"])
    assert s["faults"]["recovery"]["phd_mass_adopted"] == pytest.approx(held, rel=0.5)


def test_a_death_mid_step_gives_the_same_run_whatever_its_moment_and_engine(tmp_path):
    """Robot 2 is killed in step 8 at three moments of each engine; every run equals the in-memory run in
    which robot 2 dies before its command in the first step it is missing from.

    The in-memory kills (fault seeds 1-3) act at deliveries 5, 15 and 21 of step 8, before robot 2
    finished: step 8 is tried again without it, and the three runs are byte-identical. The process kills
    act at a wall time (11, 32 and 46 % of the previous step's wall time), always inside step 8 (the world
    ends it only once the supervisor has carried out its faults): usually before robot 2's command (step 8
    tried again), but on a busy moment after it (step 8 stands, robot 2 is missing from step 9). Whichever
    it was, the outcome depends only on that first step without robot 2."""
    from deploy.inmemory import run_inmemory

    def scenario(step, seed):
        return scen.from_dict({"mission": dict(map="procedural:3", robots=4, targets=6, duration_s=16.0, seed=2,
                                                log_every_steps=20),
                               "faults": {"inject": [f"kill:2@{step}"], "seed": seed}})

    def outputs(out):
        return [(out / name).read_bytes() for name in ("metrics.csv", "targets.csv")]

    references = {}
    for seed in (1, 2, 3):
        out = tmp_path / f"inmemory{seed}"
        s = run_inmemory(scenario(8, seed), out)
        assert [f["delivery"] for f in s["faults"]["process_faults"]] == [{1: 5, 2: 15, 3: 21}[seed]]
        assert s["stalled"] is None and s["steps_evaluated"] == 16
        assert [(d["robot"], d["step"]) for d in s["faults"]["robots_lost"]] == [(2, 8)]
        assert s["faults"]["steps_tried_again"] == {"8": 1} and s["faults"]["redone_steps"] == 1
        references.setdefault(8, outputs(out))
        assert outputs(out) == references[8]

    for seed in (1, 2, 3):
        out = tmp_path / f"processes{seed}"
        s = run_mission(scenario(8, seed), out, run_id=f"moment{seed}")
        assert s["stalled"] is None and s["steps_evaluated"] == 16
        [(robot, missing_from)] = [(d["robot"], d["step"]) for d in s["faults"]["robots_lost"]]
        assert robot == 2 and missing_from in (8, 9), s["faults"]
        tried_again = s["faults"]["steps_tried_again"]
        # Killed before its command in the step it is missing from, or after its command in the step before.
        assert tried_again in ({str(missing_from): 1}, {}) and (tried_again or missing_from == 9), s["faults"]
        if missing_from not in references:
            ref = run_inmemory(scenario(missing_from, 1), tmp_path / f"inmemory-at{missing_from}")
            assert [(d["robot"], d["step"]) for d in ref["faults"]["robots_lost"]] == [(2, missing_from)]
            references[missing_from] = outputs(tmp_path / f"inmemory-at{missing_from}")
        assert outputs(out) == references[missing_from], (seed, s["faults"])


def test_a_fault_acts_inside_its_step_however_late_the_supervisor_sees_the_step_begin(tmp_path, monkeypatch):
    """The supervisor learns that a step has begun 1 s late (as on a starved machine), while a step takes
    a few milliseconds: the world waits for the supervisor's word that step 10's kill is carried out, so the
    kill still acts in step 10, and the run equals the in-memory run with robot 1 dying in the first step
    it is missing from."""
    from deploy import run as runmod
    from deploy.inmemory import run_inmemory

    on_step = runmod.FaultInjector.on_step

    def late(self, step, loop, t0):
        loop.call_later(1.0, on_step, self, step, loop, t0)

    monkeypatch.setattr(runmod.FaultInjector, "on_step", late)
    s = run_mission(_scenario(["kill:1@10"], robots=3, duration_s=20.0), tmp_path / "late", run_id="late")
    assert s["stalled"] is None and s["steps_evaluated"] == 20
    [fault] = s["faults"]["process_faults"]
    assert fault["step"] == fault["planned_step"] == 10 and "result" not in fault, fault
    [(robot, missing_from)] = [(d["robot"], d["step"]) for d in s["faults"]["robots_lost"]]
    assert robot == 1 and missing_from in (10, 11), s["faults"]
    ref = run_inmemory(_scenario([f"kill:1@{missing_from}"], robots=3, duration_s=20.0), tmp_path / "inmemory")
    assert [(d["robot"], d["step"]) for d in ref["faults"]["robots_lost"]] == [(1, missing_from)]
    for name in ("metrics.csv", "targets.csv"):
        assert (tmp_path / "late" / name).read_bytes() == (tmp_path / "inmemory" / name).read_bytes(), name


def test_a_robot_killed_after_its_command_leaves_the_run_it_would_leave_dying_in_the_next_step(tmp_path, monkeypatch):
    """The first robot whose command of step 8 the supervisor sees (the full audit subscribes to every key
    of the run) is killed at once, and the others are frozen for 0.5 s (below the 3 s lease). Its command
    is on its way to the world before its death, so its death usually reaches the world while step 8 still
    waits for the others: its command stands, and it is retired at the end of step 8 (when the others had
    commanded too, it dies in step 9 before its command). Either way the run equals the in-memory run in
    which it dies before its command in the first step it is missing from: its move of step 8 and its
    sensing at step 9's start are the same in both (``World.retire``). (Its estimates and status go before
    its command, so a kill at their sight could come before the command.)"""
    from deploy import run as runmod
    from deploy.inmemory import run_inmemory
    from deploy.monitor import Monitor
    from protocol import codec

    fleet = {}
    on_step = runmod.FaultInjector.on_step

    def capture(self, step, loop, t0):
        fleet.update(injector=self, loop=loop)
        on_step(self, step, loop, t0)

    dispatch = Monitor.dispatch

    def kill_at_first_command_of_step_8(self, key, data):
        dispatch(self, key, data)
        if "/world/cmd/" in key and codec.peek_step(data) == 8 and "killed" not in fleet:
            fleet["killed"] = robot = int(key.rsplit("/", 1)[1])
            procs = fleet["injector"].robots
            others = [p for i, p in enumerate(procs) if i != robot]
            for p in others:
                p.send_signal(signal.SIGSTOP)
            procs[robot].send_signal(signal.SIGKILL)
            fleet["loop"].call_later(0.5, lambda: [p.send_signal(signal.SIGCONT) for p in others])

    monkeypatch.setattr(runmod.FaultInjector, "on_step", capture)
    monkeypatch.setattr(Monitor, "dispatch", kill_at_first_command_of_step_8)
    mission = dict(map="procedural:3", robots=4, targets=6, duration_s=16.0, seed=2, log_every_steps=20,
                   neighbour_audit="full")
    s = run_mission(scen.from_dict({"mission": mission}), tmp_path / "processes", run_id="after")
    robot = fleet["killed"]
    assert s["stalled"] is None and s["steps_evaluated"] == 16
    [(lost, missing_from)] = [(d["robot"], d["step"]) for d in s["faults"]["robots_lost"]]
    assert lost == robot and missing_from in (9, 10), s["faults"]
    # Killed by hand, not by a fault of the plan: the run names the loss as its failure.
    assert s["failed"] == {f"robot {robot}": f"lost at step {missing_from} without an injected fault"}
    after_command = s["faults"]["steps_tried_again"] == {}
    assert s["faults"]["steps_tried_again"] in ({}, {str(missing_from): 1}), s["faults"]
    if after_command:
        assert f"robot {robot} died at step {missing_from - 1}" in (tmp_path / "processes" / "world.log").read_text()

    ref = run_inmemory(scen.from_dict({"mission": mission,
                                       "faults": {"inject": [f"kill:{robot}@{missing_from}"], "seed": 1}}),
                       tmp_path / "inmemory")
    assert [(d["robot"], d["step"]) for d in ref["faults"]["robots_lost"]] == [(robot, missing_from)]
    assert ref["faults"]["steps_tried_again"] == {str(missing_from): 1}
    for name in ("metrics.csv", "targets.csv"):
        assert (tmp_path / "processes" / name).read_bytes() == (tmp_path / "inmemory" / name).read_bytes(), \
            (name, after_command)


def test_message_faults_change_only_the_wall_time(tmp_path):
    from deploy.inmemory import run_inmemory

    sc = dict(robots=3, duration_s=10.0)
    clean = run_inmemory(_scenario(**sc), tmp_path / "clean")  # (the engines agree byte for byte: test_experiment.py)
    faulty = run_mission(_scenario(["drop:0.1", "delay:100", "duplicate:0.05", "corrupt:0.05"], **sc),
                         tmp_path / "faulty", run_id="faulty")
    for s in (clean, faulty):
        assert s["stalled"] is None and s["steps_evaluated"] == 10
    m = faulty["faults"]["messages"]
    assert m["dropped"] > 10 and m["delayed"] > 100 and m["duplicated"] > 5 and m["corrupted"] > 5
    rec = faulty["faults"]["recovery"]
    assert rec["resend_requests"] > 0 and rec["resent"] > 0 and rec["bad_messages"] >= m["corrupted"] // 2
    for name in ("metrics.csv", "targets.csv"):
        assert (tmp_path / "clean" / name).read_bytes() == (tmp_path / "faulty" / name).read_bytes(), name


def test_a_robot_frozen_past_the_lease_is_retired_and_exits_cleanly_when_it_wakes(tmp_path):
    # The lease is 3 s: frozen for 5 s, robot 2 is declared dead, then resumed while the run goes on.
    s = run_mission(_scenario(["freeze:2@10:5"], robots=4, duration_s=500.0), tmp_path, run_id="freeze")
    assert s["stalled"] is None and s["steps_evaluated"] == 500
    assert s["wall_time_s"] > 8.0, "the run ended before the robot woke: the test proves nothing"
    assert [f["kind"] for f in s["faults"]["process_faults"]] == ["freeze"]
    assert [d["robot"] for d in s["faults"]["robots_lost"]] == [2] and s["failed"] is None  # the freeze's loss
    assert s["robot_exit_codes"] == [0, 0, 0, 0]  # the frozen one too: it found out and left
    said = s["faults"]["retired_robots_said"]
    assert list(said) == ["2"]
    assert "retired" in said["2"] or "refused" in said["2"] or "cut off" in said["2"]
    log = (tmp_path / "world.log").read_text()
    assert "robot 2 died" in log
    steps = _robot_steps(tmp_path)
    assert steps[0] == steps[1] == steps[3] == 500 and steps[2] < 20


def test_a_run_that_stops_making_progress_is_reported_as_stalled(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    from helpers import start_cli_run

    proc = start_cli_run(out, "--stall-timeout", "6")
    try:
        wait_for_steps(out, proc, 8)
        world = pids_of_role(out, "world")
        os.kill(world[0], signal.SIGSTOP)  # the world (and router) hangs: nothing can move
        assert proc.wait(90) == 3
        assert_nothing_left(out)
        summary = json.loads((out / "summary.json").read_text())
        assert "no step completed" in summary["stalled"]
        assert summary["steps_evaluated"] >= 8
        rows = _rows(out / "metrics.csv")
        assert len(rows) - 1 == summary["steps_evaluated"]  # what was recorded is kept
        assert summary["recording_error"] is None
        assert "STALLED" in (tmp_path / "supervisor.log").read_text()
    finally:
        stop_all(proc, out)


def _load(out: Path, hogs: list, started: dict) -> None:
    """Once the run in ``out`` has done a few steps, renice every process of it to 19 (and its session's
    autogroup to 10, or the kernel's autogroups would ignore it) and start four CPU-bound processes beside
    it; ``started["step"]`` is the step the run was at then."""
    metrics, until = out / "metrics.csv", time.monotonic() + 120.0
    while time.monotonic() < until:
        rows = metrics.read_text().splitlines() if metrics.exists() else []
        if len(rows) > 3:
            break
        time.sleep(0.05)
    started["step"] = len(rows) - 1
    for pid in run_processes(str(out)):
        try:
            os.setpriority(os.PRIO_PROCESS, pid, 19)
            Path(f"/proc/{pid}/autogroup").write_text("10")
        except OSError:
            pass
    for _ in range(4):
        hogs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True))


def test_a_loaded_machine_changes_only_the_wall_time(tmp_path):
    """The run's processes reniced to 19 beside four busy loops from its third step on: the same results
    as a quiet run."""
    from deploy.inmemory import run_inmemory

    sc = dict(robots=5, targets=6, duration_s=20.0, seed=1)
    quiet = run_inmemory(_scenario(**sc), tmp_path / "quiet")  # (the engines agree byte for byte: test_experiment.py)
    hogs: list = []
    started: dict = {}
    loader = threading.Thread(target=_load, args=(tmp_path / "loaded", hogs, started))
    loader.start()
    try:
        loaded = run_mission(_scenario(**sc), tmp_path / "loaded", run_id="loaded")
    finally:
        loader.join()
        for h in hogs:
            h.kill()
            h.wait()
    assert hogs and started["step"] < 10, started  # the load came early in the run
    for s in (quiet, loaded):
        assert s["stalled"] is None and s["steps_evaluated"] == 20
    for name in ("metrics.csv", "targets.csv"):
        assert (tmp_path / "quiet" / name).read_bytes() == (tmp_path / "loaded" / name).read_bytes(), name
    print(f"wall time: quiet {quiet['wall_time_s']:.1f} s, loaded {loaded['wall_time_s']:.1f} s")


def test_runs_leave_no_shared_memory_or_temporary_folders(tmp_path):
    import tempfile

    # The run's temporary folders are named by its run id and output folder, so runs of other tests
    # (pytest-xdist runs them at once) do not count; shared memory is off for every run.
    def ours() -> set[str]:
        return {p.name for p in Path(tempfile.gettempdir()).glob("scout-*")
                if p.name.startswith(("scout-clean-", f"scout-rerun-{tmp_path.name[:24]}-"))}

    before_shm = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    before_tmp = ours()
    s = run_mission(_scenario(["kill:1@5"], robots=3, duration_s=15.0), tmp_path, run_id="clean")
    assert s["steps_evaluated"] == 15
    after_shm = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    assert {n for n in after_shm - before_shm if "zenoh" in n.lower() or "scout" in n.lower()} == set()
    assert ours() - before_tmp == set()


def test_a_robot_process_killed_during_start_up_is_retired_and_the_fleet_starts_without_it(tmp_path):
    """Robot 1's process is SIGKILLed as soon as it exists, long before it can declare its liveliness
    token: the supervisor's spawned token for it vanishes, the world retires it before step 0, and the run
    is byte for byte the run in which robot 1 is killed inside step 0, by either engine. Killed by hand,
    not by a fault of the plan, the loss is the run's failure (exit code 1); the fault's is not."""
    from deploy.launch import process_name
    from helpers import run_processes, start_cli_run

    out = tmp_path / "startup"
    out.mkdir()
    proc = start_cli_run(out, "--duration", "12", "--agents-per-process", "1")
    try:
        deadline = time.monotonic() + 60
        victim = None
        while victim is None and time.monotonic() < deadline:
            victim = next((pid for pid in run_processes(str(out)) if process_name(pid) == "scout-robot-1"), None)
            time.sleep(0.01)
        assert victim is not None, "robot 1's process never appeared"
        os.kill(victim, signal.SIGKILL)
        assert proc.wait(180) == 1, (tmp_path / "supervisor.log").read_text()[-2000:]
        assert_nothing_left(out)
    finally:
        stop_all(proc, out)
    s = json.loads((out / "summary.json").read_text())
    assert s["stalled"] is None and s["steps_evaluated"] == 12
    assert s["failed"] == {"robot 1": "lost at step 0 without an injected fault"}
    assert "FAILED: robot 1 lost at step 0 without an injected fault" in (tmp_path / "supervisor.log").read_text()
    assert [(d["robot"], d["step"]) for d in s["faults"]["robots_lost"]] == [(1, 0)]
    assert s["robot_exit_codes"][1] == -signal.SIGKILL and s["robot_exit_codes"][0] == 0
    world_log = (out / "world.log").read_text()
    assert "robot 1 died at step 0" in world_log and "tried again" not in world_log.split("robot 1 died")[1][:80]

    ref = tmp_path / "at0"
    ref.mkdir()
    proc = start_cli_run(ref, "--duration", "12", "--agents-per-process", "1", "--fault", "kill:1@0")
    try:
        assert proc.wait(180) == 0
    finally:
        stop_all(proc, ref)
    r = json.loads((ref / "summary.json").read_text())
    assert [(d["robot"], d["step"]) for d in r["faults"]["robots_lost"]] == [(1, 0)] and r["failed"] is None
    mem = tmp_path / "inmemory"
    res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--map", "procedural:3", "--robots", "3",
                          "--targets", "4", "--duration", "12", "--seed", "1", "--engine", "inmemory",
                          "--fault", "kill:1@0", "--out", str(mem)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    for name in ("metrics.csv", "targets.csv"):
        assert (mem / name).read_bytes() == (ref / name).read_bytes(), name
    for name in ("metrics.csv", "targets.csv"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name


def test_a_run_whose_robots_all_die_before_the_first_step_fails(tmp_path):
    from helpers import start_cli_run

    out = tmp_path / "run"
    out.mkdir()
    proc = start_cli_run(out, "--agents-per-process", "3")  # one process holds all three robots
    try:
        deadline = time.monotonic() + 60
        while not pids_of_role(out, "robot") and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(pids_of_role(out, "robot")[0], signal.SIGKILL)
        assert proc.wait(120) == 1
        assert_nothing_left(out)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["stalled"] is None
        assert "every robot (3) died before the first step" in summary["failed"]["world"]
        assert "FAILED" in (tmp_path / "supervisor.log").read_text()
    finally:
        stop_all(proc, out)


def test_a_run_whose_robots_all_die_mid_mission_fails_in_both_engines(tmp_path):
    # With no robot left, nobody senses, moves or estimates: the world stops and the run fails (exit 1),
    # instead of ticking the remaining steps for nobody and ending "early" in the supervisor's eyes.
    for engine in ("processes", "inmemory"):
        out = tmp_path / engine
        res = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--map", "procedural:3", "--robots", "2",
                              "--targets", "2", "--duration", "20", "--seed", "1", "--engine", engine,
                              "--fault", "kill:0@4", "--fault", "kill:1@4", "--out", str(out)],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 1, (engine, res.stderr[-2000:])
        summary = json.loads((out / "summary.json").read_text())
        assert "every robot (2) died by step" in summary["failed"]["world"], (engine, summary["failed"])
        assert "FAILED" in res.stderr or "FAILED" in res.stdout
