"""``scout run``: the supervisor of a mission.

It validates the scenario (nothing starts if a value is bad), writes it to
the output folder, starts the world process (the Zenoh router, on a private
unix socket) and the robot processes (spawned, never forked), waits for
their liveliness tokens, and then watches the run as a monitor:

- it evaluates every step (OSPA of the union of the robots' estimates
  against the ground truth, explored fraction, robots per strategy) and
  writes ``metrics.csv`` and ``targets.csv`` as it goes;
- it audits the neighbour traffic: a neighbour message it sees must be
  addressed to one of its sender's links of that step (from the robots'
  status messages). The full audit (``neighbour_audit = "full"``, what the
  tests use) subscribes to every message and also counts them per robot;
  the default sampled audit subscribes to the neighbour traffic in 10
  steps of every 100 only, since every message the supervisor receives is
  one more the router forwards (the full audit made a 300-step run 12%
  slower);
- it reports the messages and bytes each robot says it sent (RobotStatus
  counters; with the full audit the counts it saw are reported too).

When the world finishes (or on Ctrl-C, or when the world dies) it stops
every process, killing those that hang, merges the processes' Rerun files
into ``recording.rrd`` and writes ``summary.json``: what was recorded so far
is never lost. A robot process that dies does not stop the mission; it is
reported, and never restarted.
"""

from __future__ import annotations

import asyncio
import csv
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from deploy import scenario as scen
from deploy.launch import scout_command, spawn, stop, wait_for_endpoint
from protocol import codec, keys
from protocol.io import recording
from protocol.errors import ProtocolError
from protocol.messages import Checkpoint, GroundTruth, RobotStatus, TargetEstimates, Unlink, WaitReport
from protocol.io.transport import Bus, ZenohSettings, open_session, pump
from world.metrics import ospa

log = logging.getLogger("scout.run")


@dataclass
class StepRecord:
    step: int
    time_s: float
    ospa_m: float
    explored: float
    true_count: int
    est_count: int
    strategies: dict[int, int]


@dataclass
class Monitor:
    """Evaluates the run from what the world and the robots publish (no robot talks to it)."""

    sc: scen.Scenario
    out: Path
    rec: object | None = None
    truths: dict[int, GroundTruth] = field(default_factory=dict)
    estimates: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    statuses: dict[int, dict[int, RobotStatus]] = field(default_factory=dict)
    pending_nbr: dict[tuple[int, int], list[tuple[int, str]]] = field(default_factory=dict)  # (sender, step) -> [(to, kind)]
    links_at: dict[tuple[int, int], set[int]] = field(default_factory=dict)  # (sender, step) -> its links then
    checkpoint_links: dict[tuple[int, int], set[int]] = field(default_factory=dict)  # (sender, step) -> next links
    pending_checkpoints: dict[tuple[int, int], list[tuple[int, str]]] = field(default_factory=dict)
    records: list[StepRecord] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    messages: dict[int, int] = field(default_factory=dict)
    nbytes: dict[int, int] = field(default_factory=dict)
    reported: dict[int, tuple[int, int]] = field(default_factory=dict)  # robot -> its (messages, bytes) sent
    audited_messages: int = 0  # neighbour messages checked against their sender's links
    audited_steps: set[int] = field(default_factory=set)
    bad: int = 0
    done_step: int = -1
    stalled: str | None = None  # what the watchdog found when the run stopped making progress
    failed: dict = field(default_factory=dict)  # process -> why the run cannot go on without it
    errors: dict = field(default_factory=dict)  # robot process -> its error (the team went on without it)
    waits: dict = field(default_factory=dict)  # (role, id) -> its latest WaitReport
    robots_lost: list = field(default_factory=list)  # (robot, step, PHD mass it last reported held)
    last_mass: dict = field(default_factory=dict)  # robot -> the PHD mass of its latest status
    recovered: dict = field(default_factory=dict)  # robot -> (mass adopted, taken back) over the run, latest
    _alive_before: set | None = None

    def __post_init__(self) -> None:
        self._metrics_f = open(self.out / "metrics.csv", "w", newline="")
        self._targets_f = open(self.out / "targets.csv", "w", newline="")
        self.metrics_csv = csv.writer(self._metrics_f)
        self.targets_csv = csv.writer(self._targets_f)
        self.metrics_csv.writerow(["time_s", "step", "ospa_m", "explored_fraction", "true_targets",
                                   "estimated_targets", "robots_explore", "robots_cover", "robots_track",
                                   "phd_mass"])
        self.targets_csv.writerow(["time_s", "kind", "id", "x_m", "y_m"])

    def close(self) -> None:
        self._metrics_f.close()
        self._targets_f.close()

    # --- inputs --------------------------------------------------------------
    def dispatch(self, key: str, data: bytes) -> None:
        family = key.split("/", 3)[2] if key.count("/") >= 2 else ""
        if family == "nbr":
            self.on_nbr(key, data)
        elif family == "status":
            self.on_status(key, data)
        elif family == "est":
            self.on_estimates(key, data)
        elif key.endswith("/world/truth"):
            self.on_truth(key, data)
        elif family == "wait":
            self.on_wait(key, data)

    def on_wait(self, key: str, data: bytes) -> None:
        try:
            w = codec.decode(data, WaitReport)
        except ProtocolError as e:
            self._bad(key, e)
            return
        self.waits[(w.role, w.id)] = w

    def describe_waits(self) -> str:
        """The latest wait reports of the step after the last completed one, world first."""
        now = [w for w in self.waits.values() if w.step > self.done_step]
        if not now:
            return "no process reported what it waits for"
        now.sort(key=lambda w: (w.role != "world", w.id))
        return "; ".join(f"{w.role} {w.id} at step {w.step} waits for {w.waiting_for}" for w in now)

    def on_truth(self, key: str, data: bytes) -> None:
        try:
            t = codec.decode(data, GroundTruth)
        except ProtocolError as e:
            self._bad(key, e)
            return
        self.truths[t.step] = t
        self._try_finalise()

    def on_estimates(self, key: str, data: bytes) -> None:
        try:
            e = codec.decode(data, TargetEstimates)
        except ProtocolError as err:
            self._bad(key, err)
            return
        self.estimates.setdefault(e.step, {})[e.sender] = np.asarray(e.positions_m).reshape(-1, 2)
        self._try_finalise()

    def on_status(self, key: str, data: bytes) -> None:
        try:
            s = codec.decode(data, RobotStatus)
        except ProtocolError as e:
            self._bad(key, e)
            return
        self.statuses.setdefault(s.step, {})[s.sender] = s
        self.reported[s.sender] = (s.messages_sent, s.bytes_sent)
        if s.step >= self.last_mass.get(s.sender, (-1, 0.0))[0]:
            self.last_mass[s.sender] = (s.step, s.phd_mass)
            self.recovered[s.sender] = (s.phd_mass_adopted, s.phd_mass_taken_back)
        links = self.links_at[(s.sender, s.step)] = set(s.links.tolist())
        self._audit(s.sender, s.step, links, self.pending_nbr.pop((s.sender, s.step), []))
        # Its checkpoint for the next step went to its next links (after the last step, no status says so).
        self.checkpoint_links[(s.sender, s.step + 1)] = nxt = set(s.next_links.tolist())
        self._audit(s.sender, s.step + 1, nxt, self.pending_checkpoints.pop((s.sender, s.step + 1), []))
        self._try_finalise()

    def on_nbr(self, key: str, data: bytes) -> None:
        """A neighbour message: checked against its sender's links of the step it carries.

        The step comes from the payload, not from the order of arrival, so a
        status that overtakes its sender's last messages (separate
        subscriptions arrive on separate threads) cannot misattribute them.
        """
        try:
            k = keys.parse_key(key)
        except ProtocolError as e:
            self._bad(key, e)
            return
        self.messages[k.frm] = self.messages.get(k.frm, 0) + 1
        self.nbytes[k.frm] = self.nbytes.get(k.frm, 0) + len(data)
        try:
            step = codec.peek_step(codec.unseal(data))
        except ProtocolError as e:
            self._bad(key, e)
            return
        if step is None or step > self.done_step + 1000:  # far ahead: would never be cleaned up
            self._bad(key, ProtocolError(f"no plausible step in the message ({step})"))
            return
        if k.kind == Checkpoint.KIND:
            links, pending = self.checkpoint_links.get((k.frm, step)), self.pending_checkpoints
        else:
            links, pending = self.links_at.get((k.frm, step)), self.pending_nbr
        if links is None:
            pending.setdefault((k.frm, step), []).append((k.to, k.kind))
        else:
            self._audit(k.frm, step, links, [(k.to, k.kind)])

    def _audit(self, sender: int, step: int, links: set[int], sent: list[tuple[int, str]]) -> None:
        if not sent:
            return
        self.audited_messages += len(sent)
        self.audited_steps.add(step)
        for to, kind in sent:
            if to not in links and kind != Unlink.KIND:  # an Unlink answers a robot that is not a link
                self.violations.append(f"step {step}: robot {sender} sent {kind} to {to}, "
                                       f"not one of its links {sorted(links)}")

    def _bad(self, key: str, e: Exception) -> None:
        self.bad += 1
        log.warning("monitor: bad message on %s: %s", key, e)

    # --- evaluation ------------------------------------------------------------
    def _try_finalise(self) -> None:
        while True:
            k = self.done_step + 1
            t = self.truths.get(k)
            if t is None:
                return
            got = self.estimates.get(k, {})
            # Each robot publishes its estimates, then its status: wait for both (strategy counts) from
            # every robot alive in step k, however late they come (estimates, statuses and truths arrive
            # on separate zenoh threads, so a later truth can overtake them). Only a robot missing from
            # the next step's truth (it died during step k) is not waited for.
            nxt = self.truths.get(k + 1)
            awaited = set(t.robot_ids.tolist())
            if nxt is not None:
                awaited &= set(nxt.robot_ids.tolist())
            if not (awaited <= set(got) and awaited <= set(self.statuses.get(k, {}))):
                return
            self._finalise(k, t, {i: got[i] for i in sorted(awaited)}, awaited)

    def _finalise(self, k: int, t: GroundTruth, got: dict[int, np.ndarray], awaited: set[int]) -> None:
        """Evaluate step ``k`` from the reports of the robots ``awaited`` (alive through the step), so that
        a robot dying in the step counts the same however fast its last reports travelled."""
        m = self.sc.mission
        est = np.concatenate([got[i] for i in sorted(got)]) if got else np.zeros((0, 2))
        d = ospa(t.target_positions_m, est, m.ospa_c_m, m.ospa_p)
        strategies: dict[int, int] = {}
        step_statuses = {i: s for i, s in self.statuses.get(k, {}).items() if i in awaited}
        for i in sorted(step_statuses):
            strategies[step_statuses[i].strategy] = strategies.get(step_statuses[i].strategy, 0) + 1
        r = StepRecord(k, t.time_s, d, t.explored_fraction, len(t.target_ids), len(est), strategies)
        self.records.append(r)
        mass = sum(step_statuses[i].phd_mass for i in sorted(step_statuses))
        alive = set(t.robot_ids.tolist())
        if self._alive_before is not None:
            self.robots_lost += [(i, k, self.last_mass.get(i, (-1, 0.0))[1]) for i in sorted(self._alive_before - alive)]
        self._alive_before = alive
        self.metrics_csv.writerow([f"{t.time_s:.3f}", k, f"{d:.6f}", f"{t.explored_fraction:.6f}", len(t.target_ids),
                                   len(est), strategies.get(1, 0), strategies.get(2, 0), strategies.get(3, 0),
                                   f"{mass:.9f}"])
        for tid, p in zip(t.target_ids.tolist(), t.target_positions_m):
            self.targets_csv.writerow([f"{t.time_s:.3f}", "truth", tid, f"{p[0]:.4f}", f"{p[1]:.4f}"])
        n = 0
        for i in sorted(got):
            for p in got[i]:
                self.targets_csv.writerow([f"{t.time_s:.3f}", "estimate", f"{i}.{n}", f"{p[0]:.4f}", f"{p[1]:.4f}"])
                n += 1
        if self.rec is not None:
            recording.log_metrics(self.rec, k, t.time_s, d, t.explored_fraction, strategies, len(t.target_ids), len(est))
        self.done_step = k
        for store in (self.truths, self.estimates, self.statuses):
            for old in [s for s in store if s < k - 2]:
                del store[old]
        # Messages of a step whose status never came (a robot that died) stay unchecked.
        for store in (self.links_at, self.pending_nbr, self.checkpoint_links, self.pending_checkpoints):
            for old in [sk for sk in store if sk[1] < k - 5]:
                del store[old]

    def summary(self) -> dict:
        m = self.sc.mission
        recs = self.records
        out: dict = {}
        if recs:
            times = np.array([r.time_s for r in recs])
            o = np.array([r.ospa_m for r in recs])
            ex = np.array([r.explored for r in recs])
            last = times >= times[-1] - 1000.0 + 1e-9
            reach = np.flatnonzero(ex >= 0.99)
            out = {
                "final_ospa_m": float(o[-1]),
                "mean_ospa_last_1000s_m": float(o[last].mean()),
                "final_explored_fraction": float(ex[-1]),
                "time_to_99pct_explored_s": float(times[reach[0]]) if reach.size else None,
                "explored_fraction_at_s": {str(s): float(ex[np.searchsorted(times, s, side="right") - 1])
                                           for s in (500, 1000, 2000, 4000)
                                           if times[-1] + self.sc.world.dt_s >= s},
                "steps_evaluated": len(recs),
            }
        out["ospa"] = {"c_m": m.ospa_c_m, "p": m.ospa_p}
        robots = sorted(set(self.reported) | set(range(m.robots)))
        # The robots' own counters (every neighbour message they sent), from their last status.
        out["messages_per_robot"] = {str(i): self.reported.get(i, (0, 0))[0] for i in robots}
        out["bytes_per_robot"] = {str(i): self.reported.get(i, (0, 0))[1] for i in robots}
        audit = {"mode": m.neighbour_audit, "messages_checked": self.audited_messages,
                 "steps_checked": len(self.audited_steps)}
        if m.neighbour_audit == "full":  # every message was seen: the robots' counters must agree
            audit["messages_seen_per_robot"] = {str(i): self.messages.get(i, 0) for i in robots}
            audit["bytes_seen_per_robot"] = {str(i): self.nbytes.get(i, 0) for i in robots}
        out["neighbour_audit"] = audit
        out["neighbour_violations"] = len(self.violations)
        out["neighbour_violation_examples"] = self.violations[:10]
        out["bad_messages_seen"] = self.bad
        return out


#: The sampled neighbour audit watches AUDIT_WINDOW_STEPS steps in every AUDIT_PERIOD_STEPS, from step 0.
AUDIT_PERIOD_STEPS = 100
AUDIT_WINDOW_STEPS = 10


def audit_window(step: int) -> bool:
    """Is ``step`` in a window of the sampled audit?"""
    return step % AUDIT_PERIOD_STEPS < AUDIT_WINDOW_STEPS


@dataclass
class FaultInjector:
    """Carries out the process faults of a run (kill, freeze) at a random moment inside their step.

    The moment is drawn, from the faults' own seeded generator, uniformly
    inside the wall time the previous step took; a robot's faults act on the
    process that holds it. What was done is listed in ``done``.
    """

    faults: list  # (kind, robot, step, seconds), by step
    robots: list  # robot processes
    per_process: int
    seed: int
    done: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._step_started: dict[int, float] = {}
        self._frozen: set = set()

    def on_step(self, step: int, loop: asyncio.AbstractEventLoop, t0: float) -> None:
        """Step ``step`` has begun (its ground truth arrived): schedule its faults."""
        if step in self._step_started:
            return
        now = time.monotonic()
        self._step_started[step] = now
        last = self._step_started.get(step - 1)
        span_s = max(0.01, now - last) if last is not None else 0.05
        for kind, robot, at, seconds in self.faults:
            if at == step:
                delay = float(self._rng.uniform(0.0, span_s))
                loop.call_later(delay, self._act, kind, robot, step, seconds, loop, t0)

    def _act(self, kind: str, robot: int, step: int, seconds: float, loop, t0: float) -> None:
        index = robot // self.per_process
        proc = self.robots[index]
        if proc.poll() is not None:
            self.done.append(dict(kind=kind, robot=robot, step=step, process=index, result="already exited"))
            return
        wall = round(time.monotonic() - t0, 3)
        now_step = max(self._step_started)  # the step in progress (a short step may be over already)
        if kind == "kill":
            proc.send_signal(signal.SIGKILL)
        else:
            proc.send_signal(signal.SIGSTOP)
            self._frozen.add(proc)
            loop.call_later(seconds, self._resume, proc)
        log.warning("fault injection: %s of robot %d (process %d) in step %d", kind, robot, index, now_step)
        self.done.append(dict(kind=kind, robot=robot, step=now_step, planned_step=step, process=index, wall_s=wall,
                              **({"seconds": seconds} if kind == "freeze" else {})))

    def _resume(self, proc) -> None:
        self._frozen.discard(proc)
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)

    def resume_all(self) -> None:
        """Wake every process still frozen (the run is over before its freeze is)."""
        for proc in list(self._frozen):
            self._resume(proc)


async def _monitor(run_id: str, settings: ZenohSettings, mon: Monitor, world: subprocess.Popen,
                   robots: list[subprocess.Popen], steps: int, dt_s: float, stop_event: asyncio.Event,
                   injector: FaultInjector, robot_logs: list[Path], world_log: Path) -> None:
    with open_session(settings) as session:
        loop = asyncio.get_running_loop()
        bus = Bus(session, loop)
        t0 = time.monotonic()
        # One queue for everything: a sender's messages then reach the monitor in the order it sent them.
        # The sampled audit subscribes to neighbour traffic only in its windows (every message the
        # supervisor receives is also one more the router forwards: the full audit costs ~12% of a run).
        full = mon.sc.mission.neighbour_audit == "full"
        if full:
            inbox = bus.subscribe(keys.run_all(run_id))
        else:
            inbox = bus.subscribe(keys.status_all(run_id))
            bus.subscribe(keys.est_all(run_id), into=inbox)
            bus.subscribe(keys.truth_key(run_id), into=inbox)
            bus.subscribe(keys.wait_all(run_id), into=inbox)

        def dispatch(key: str, data: bytes) -> None:
            if key.endswith("/world/truth"):
                step = codec.peek_step(data)
                if step is not None:
                    injector.on_step(step, loop, t0)
            mon.dispatch(key, data)

        auditing = full
        pumps = [asyncio.ensure_future(pump(inbox, dispatch))]
        bus.declare_token(keys.alive_key(run_id, "supervisor", 0))
        tty = sys.stdout.isatty()
        last_print = 0.0
        dead_reported: set[int] = set()
        stall_s = mon.sc.mission.stall_timeout_s
        progress_step, progress_t = mon.done_step, time.monotonic()
        try:
            while world.poll() is None and not stop_event.is_set():
                await asyncio.sleep(0.2)
                if not full:
                    want = audit_window(mon.done_step + 1)
                    if want and not auditing:
                        bus.subscribe(keys.nbr_all(run_id), into=inbox)
                    elif auditing and not want:
                        bus.unsubscribe(keys.nbr_all(run_id))
                    auditing = want
                for i, p in enumerate(robots):
                    if p.poll() is not None and p.returncode != 0 and i not in dead_reported:
                        dead_reported.add(i)
                        log.warning("robot process %d exited (code %s): the mission goes on without it", i, p.returncode)
                        killed = any(f["process"] == i for f in injector.done)
                        why = f"exited with code {p.returncode}: {_last_line(robot_logs[i])}"
                        if mon.done_step < 0 and not killed:  # the world would wait for it forever
                            mon.failed[f"robot process {i}"] = f"{why} (before the first step)"
                        elif p.returncode > 0:  # an error, not a kill: the team goes on, the run has failed
                            mon.errors[f"robot process {i}"] = why
                            print(f"\nscout run: robot process {i} died: {why}", file=sys.stderr, flush=True)
                if mon.failed:
                    print(f"\nscout run: failed: {mon.failed}", file=sys.stderr, flush=True)
                    break
                now = time.monotonic()
                if mon.done_step != progress_step:
                    progress_step, progress_t = mon.done_step, now
                idle_s = now - progress_t
                if idle_s > stall_s:
                    mon.stalled = (f"no step completed for {idle_s:.0f} s after step {mon.done_step}; "
                                   f"waiting: {mon.describe_waits()}")
                    log.error("watchdog: %s", mon.stalled)
                    print(f"\nscout run: stalled: {mon.stalled}", file=sys.stderr, flush=True)
                    break
                if mon.records and (now - last_print > (0.5 if tty else 10.0)):
                    last_print = now
                    r = mon.records[-1]
                    wall = now - t0
                    line = (f"[{_bar(r.step / max(steps, 1))}] t={r.time_s:6.0f}/{steps * dt_s:.0f} s  "
                            f"x{r.time_s / max(wall, 1e-9):5.1f} real time  explored {r.explored:6.1%}  "
                            f"OSPA {r.ospa_m:5.2f} m  S1/S2/S3 {r.strategies.get(1, 0)}/{r.strategies.get(2, 0)}/"
                            f"{r.strategies.get(3, 0)}")
                    if idle_s > 10.0:
                        line += f"  (no step for {idle_s:.0f} s)"
                    print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            # Let the last estimates arrive: as long as steps keep being completed (a loaded machine
            # delivers them late), until none has been for 10 s.
            last_done, idle_since = mon.done_step, time.monotonic()
            while (mon.done_step < steps - 1 and time.monotonic() - idle_since < 10.0 and not stop_event.is_set()
                   and mon.stalled is None):
                await asyncio.sleep(0.05)
                if mon.done_step != last_done:
                    last_done, idle_since = mon.done_step, time.monotonic()
            if world.poll() is not None and world.returncode != 0 and not stop_event.is_set():
                mon.failed["world"] = f"exited with code {world.returncode}: {_last_line(world_log)}"
                print(f"\nscout run: the world process died: {mon.failed['world']}", file=sys.stderr, flush=True)
            elif mon.done_step < steps - 1 and mon.stalled is None and not stop_event.is_set():
                log.warning("monitor: the world finished, but steps after %d were never complete "
                            "(estimates or statuses missing)", mon.done_step)
        finally:
            if tty:
                print()
            for p in pumps:
                p.cancel()


def _last_line(path: Path) -> str:
    """The last error line of a process's log (a traceback's last line, or an ERROR line), else its last line."""
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no log)"
    for ln in reversed(lines):
        head = ln.split(":", 1)[0]
        if (head.endswith(("Error", "Exception", "Interrupt")) and " " not in head) or " ERROR " in f" {ln} ":
            return ln[-500:]
    return lines[-1][-500:] if lines else "(empty log)"


def _bar(frac: float, width: int = 24) -> str:
    n = int(round(max(0.0, min(1.0, frac)) * width))
    return "#" * n + "." * (width - n)


def _merge_recordings(parts: list[Path], target: Path) -> str | None:
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        return "no recording parts were written"
    exe = Path(sys.executable).with_name("rerun")
    # `optimize` merges and compacts: the parts hold one tiny chunk per logged row (each process logs a
    # few rows per step); compacted, the full mission's recording went from 717 MB to 21 MB, same rows.
    cmd = [str(exe) if exe.exists() else "rerun", "rrd", "optimize", *map(str, parts), "-o", str(target)]
    env = dict(os.environ)
    cfg = tempfile.mkdtemp(prefix="scout-rerun-")
    env.setdefault("XDG_CONFIG_HOME", cfg)
    env.setdefault("XDG_DATA_HOME", cfg)
    try:
        subprocess.run([cmd[0], "analytics", "disable"], env=env, capture_output=True, timeout=60)
        res = subprocess.run(cmd, env=env, capture_output=True, timeout=600, start_new_session=True)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"merge failed: {e}"
    finally:
        shutil.rmtree(cfg, ignore_errors=True)
    if res.returncode != 0:
        return f"merge failed: {res.stderr.decode(errors='replace')[-500:]}"
    return None


VIEWERS: list[subprocess.Popen] = []
"""Viewers started by ``run_mission(viewer=True)`` in this process: left running for the user after the run
(held here so they are reaped, not reported as leaked; a test stops them with ``launch.stop(VIEWERS)``)."""


def run_mission(sc: scen.Scenario, out: Path, viewer: bool = False, connect_url: str | None = None,
                run_id: str | None = None, router_endpoint: str | None = None, viewer_command: list[str] | None = None,
                viewer_port: int = 9876) -> dict:
    """Run the whole mission as separate processes; returns the summary (also written to summary.json).

    Every process saves its part of the recording (merged into
    ``recording.rrd`` at the end); with ``connect_url`` (or ``viewer``) it also
    streams it live to the Rerun viewer there. ``viewer`` starts
    ``viewer_command`` (default: the venv's ``rerun``) with ``--port
    viewer_port`` and streams to it; the viewer is left running for the user.
    Tests pass a headless collector (``rerun --serve-grpc --save FILE``) as
    ``viewer_command``.

    The scenario's process faults (``[faults]``: kill, kill-random, freeze)
    are carried out by a :class:`FaultInjector`; the watchdog ends a run in
    which no step completes for ``mission.stall_timeout_s``, with
    ``"stalled"`` in the summary naming who waits for what.
    ``router_endpoint``: join a Zenoh router that already runs (``scout router``,
    possibly on another host) instead of making the world process the router;
    the world, the robots and the supervisor then all connect to it as clients.
    """
    sc, mission_map = scen.resolve_map(sc)  # the map's resolution and start, explicit for every process
    out.mkdir(parents=True, exist_ok=True)
    parts = out / "parts"
    parts.mkdir(exist_ok=True)
    scenario_path = out / "scenario.toml"
    scenario_path.write_text(sc.to_toml())
    m = sc.mission
    run_id = run_id or f"run{m.seed}x{int(time.time()) % 100000}"
    sock_dir = tempfile.mkdtemp(prefix="scout-")
    if router_endpoint:
        endpoint = router_endpoint
        router = ZenohSettings(mode="client", connect=(endpoint,))  # the world joins the external router
    else:
        endpoint = f"unixsock-stream/{os.path.join(sock_dir, 'router.sock')}"
        router = ZenohSettings(mode="router", listen=(endpoint,))
    client = ZenohSettings(mode="client", connect=(endpoint,))
    viewer_proc = None
    if viewer and not connect_url:
        if viewer_command is None:
            exe = Path(sys.executable).with_name("rerun")
            viewer_command = [str(exe) if exe.exists() else "rerun"]
        viewer_proc = spawn([*viewer_command, "--port", str(viewer_port)], str(out / "viewer.log"))
        VIEWERS.append(viewer_proc)
        connect_url = f"rerun+http://127.0.0.1:{viewer_port}/proxy"

    def rec_args(name: str) -> list[str]:  # every part is saved; live runs also stream it
        return ["--rrd", str(parts / f"{name}.rrd"), *(["--connect-url", connect_url] if connect_url else [])]

    sup_rec = recording.open_recording(run_id, str(parts / "supervisor.rrd"), connect_url)
    recording.send_blueprint(sup_rec)
    mon = Monitor(sc, out, sup_rec)
    procs: list[subprocess.Popen] = []
    robots: list[subprocess.Popen] = []
    robot_logs: list[Path] = []
    interrupted = False
    t_start = time.monotonic()
    world = spawn(scout_command("world", "--run", run_id, "--scenario", str(scenario_path), *rec_args("world"),
                                *router.as_args()), str(out / "world.log"))
    procs.append(world)
    stop_event = asyncio.Event()
    injector = None
    old_int = signal.getsignal(signal.SIGINT)
    old_term = signal.getsignal(signal.SIGTERM)
    try:
        if router_endpoint is None:
            wait_for_endpoint(world, endpoint, 60.0)
        ids = list(range(m.robots))
        groups = [ids[k:k + m.agents_per_process] for k in range(0, len(ids), m.agents_per_process)]
        for g in groups:
            name = f"robots-{g[0]}" if len(g) > 1 else f"robot-{g[0]}"
            p = spawn(scout_command("robot", "--run", run_id, "--ids", ",".join(map(str, g)), "--scenario",
                                    str(scenario_path), "--stats-dir", str(parts), *rec_args(name),
                                    *client.as_args()), str(out / f"{name}.log"))
            procs.append(p)
            robots.append(p)
            robot_logs.append(out / f"{name}.log")
        loop = asyncio.new_event_loop()

        def on_signal(*_):
            nonlocal interrupted
            interrupted = True
            if not loop.is_closed():
                loop.call_soon_threadsafe(stop_event.set)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        try:
            injector = FaultInjector(sc.faults.process_faults(m.robots, sc.steps, sc.faults_seed), robots,
                                     m.agents_per_process, sc.faults_seed)
            loop.run_until_complete(_monitor(run_id, client, mon, world, robots, sc.steps, sc.world.dt_s, stop_event,
                                             injector, robot_logs, out / "world.log"))
        finally:
            loop.close()
            if injector is not None:
                injector.resume_all()
        if not interrupted and mon.stalled is None and not mon.failed:
            for p in procs:
                try:
                    p.wait(15.0)
                except subprocess.TimeoutExpired:
                    log.warning("process %s did not exit: stopping it", p.args[3] if len(p.args) > 3 else p.args)
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        stop(procs)
        wall = time.monotonic() - t_start
        mon.close()
        recording.close_recording(sup_rec)
        merge_error = _merge_recordings(sorted(parts.glob("*.rrd")), out / "recording.rrd")
        if merge_error is None:
            for part in parts.glob("*.rrd"):  # merged: the parts would double the disk use
                part.unlink()
        # viewer_proc, if any, stays open for the user (its own process group: stopping the run leaves it)
        summary = {
            "scenario": {"mission": asdict(m), "world": asdict(sc.world), "robot": asdict(sc.robot_config())},
            "seed": m.seed,
            "run_id": run_id,
            "interrupted": interrupted,
            "world_exit_code": world.returncode,
            "robot_exit_codes": [p.returncode for p in robots],
            "stalled": mon.stalled,
            "failed": {**mon.errors, **mon.failed} or None,
            "faults": _faults_summary(sc, injector, mon, parts),
            "map": mission_map.report(),
            **mon.summary(),
            "wall_time_s": wall,
            "sim_time_s": mon.records[-1].time_s if mon.records else 0.0,
            "speed_vs_real_time": (mon.records[-1].time_s / wall) if mon.records and wall > 0 else 0.0,
            "recording": None if merge_error else str(out / "recording.rrd"),
            "recording_error": merge_error,
            "recording_streamed_to": connect_url,
            "viewer_pid": viewer_proc.pid if viewer_proc is not None else None,
            "robot_stats": _robot_stats(parts),
        }
        summary = _finite(summary)
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default, allow_nan=False))
        shutil.rmtree(sock_dir, ignore_errors=True)
    return summary


def _faults_summary(sc: scen.Scenario, injector: "FaultInjector | None", mon: Monitor, parts: Path) -> dict:
    """Every fault injected and what it did: processes killed or frozen, robots lost, messages faulted."""
    counts: dict[str, int] = {}
    recovery = {"resend_requests": 0, "resent": 0, "bad_messages": 0}
    stats = _robot_stats(parts)
    for d in stats.values():
        for k, v in d.get("faults", {}).items():
            counts[k] = counts.get(k, 0) + v
        for k in recovery:
            recovery[k] += d.get(k, 0)
    # From the robots' statuses: a killed robot writes no stats, but may have adopted mass before it died.
    recovery["phd_mass_adopted"] = sum(a for a, _ in mon.recovered.values())
    recovery["phd_mass_taken_back"] = sum(b for _, b in mon.recovered.values())
    return {"specs": list(sc.faults.specs), "seed": sc.faults_seed,
            "process_faults": injector.done if injector is not None else [],
            "robots_lost": [{"robot": r, "step": k, "phd_mass_held": m} for r, k, m in mon.robots_lost],
            "messages": counts, "recovery": recovery,
            "retired_robots_said": {str(d["robot"]): d["retired"] for d in stats.values()
                                    if d.get("retired")}}


def _robot_stats(parts: Path) -> dict:
    stats = {}
    for f in sorted(parts.glob("robot-*.json")):
        try:
            d = json.loads(f.read_text())
            stats[str(d["robot"])] = d
        except (OSError, ValueError, KeyError):
            continue
    return stats


def _finite(o):
    """JSON has no infinity: write non-finite numbers as strings ("inf")."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    return o


def _json_default(o):
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
