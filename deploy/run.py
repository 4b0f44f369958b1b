"""``scout run``: the supervisor of a mission.

It validates the scenario (nothing starts if a value is bad), writes it to
the output folder, starts the world process (the Zenoh router, on a private
unix socket) and the robot processes (spawned, never forked), and then
supervises the run:

- it feeds what the world and the robots publish to the
  :class:`~deploy.monitor.Monitor`, which evaluates every step and audits
  the neighbour traffic; its sinks write ``metrics.csv`` and ``targets.csv``
  and log to the recording, and the progress line goes to the terminal.
  The full audit (``neighbour_audit = "full"``, what the tests use)
  subscribes to every message; the default sampled audit subscribes to the
  neighbour traffic in 10 steps of every 100 only, since every message the
  supervisor receives is one more the router forwards;
- it carries out the scenario's process faults (:class:`FaultInjector`);
- it watches the processes: a robot process that dies, at any moment
  (before the first step too), does not stop the mission: it is never
  restarted, and the world retires its robots (the supervisor declares an
  ``exited`` token for each, so a process killed before it could declare
  its robots' own tokens is retired too). One that exits
  with an error is reported, and the run has failed; so has a run that lost
  a robot the scenario's faults do not explain. A world that dies
  ends the run as failed; the watchdog ends a run in which no step
  completes for ``mission.stall_timeout_s`` as stalled.

The world waits for the supervisor (its liveliness token) before step 0
and after the final tick. When every step is evaluated (or on Ctrl-C, a
stall, a failure, or when the world dies) the supervisor leaves, stops
every process, killing those that hang, merges the processes' Rerun files
into ``recording.rrd`` and writes ``summary.json``: what was recorded so far
is never lost.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from deploy import scenario as scen
from deploy.launch import spawn, stop, wait_for_endpoint
from deploy.monitor import CsvSink, Monitor, StepRecord, audit_window, progress_line
from deploy.zygote import Forked, Zygote
from protocol import codec, keys
from protocol.access import Identity, robot_groups, run_identities
from protocol.errors import ConfigError
from protocol.io.credentials import CredentialSet, write_credentials
from protocol.messages import FaultsDone
from protocol.io import recording
from protocol.io.transport import Bus, ZenohSettings, open_session, pump

log = logging.getLogger("scout.run")


#: What the watchdog allows on top of ``mission.stall_timeout_s`` before the first step completes [s].
STARTUP_ALLOWANCE_S = 60.0


@dataclass
class Outcome:
    """How the supervision of a run ended, besides its evaluation."""

    stalled: str | None = None  # what the watchdog found when the run stopped making progress
    failed: dict = field(default_factory=dict)  # process -> why the run cannot go on without it
    errors: dict = field(default_factory=dict)  # robot process -> its error (the team went on without it)
    exited: dict = field(default_factory=dict)  # robot process -> (exit code, last step evaluated) seen in the run
    interrupted: bool = False  # Ctrl-C or SIGTERM


class RerunSink:
    """Logs each evaluated step's OSPA, explored fraction, counts and strategies to the recording."""

    def __init__(self, rec) -> None:
        self.rec = rec

    def write(self, r: StepRecord, t, got) -> None:
        recording.log_metrics(self.rec, r.step, r.time_s, r.ospa_m, r.explored, r.strategies, r.true_count,
                              r.est_count)


@dataclass
class FaultInjector:
    """Carries out the process faults of a run (kill, freeze) at a random moment inside their step.

    The moment is drawn, from the faults' own seeded generator, uniformly
    inside the wall time the previous step took; a robot's faults act on the
    process that holds it. What was done is listed in ``done``. Once every
    fault of a step is carried out, ``on_step_done(step)`` is called (the
    supervisor then tells the world, which ends such a step only after that:
    however late the supervisor sees a step begin, its faults act inside it).
    """

    faults: list  # (kind, robot, step, seconds), by step
    robots: list  # robot processes
    per_process: int
    seed: int
    done: list = field(default_factory=list)
    on_step_done: object = None  # callable(step), or None

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._step_started: dict[int, float] = {}
        self._frozen: set = set()
        self._left: dict[int, int] = {}  # step -> its faults not yet carried out
        for _kind, _robot, at, _seconds in self.faults:
            self._left[at] = self._left.get(at, 0) + 1

    def _carried_out(self, step: int) -> None:
        self._left[step] -= 1
        if self._left[step] == 0 and self.on_step_done is not None:
            self.on_step_done(step)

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
            self._carried_out(step)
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
        self._carried_out(step)

    def _resume(self, proc) -> None:
        self._frozen.discard(proc)
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)

    def resume_all(self) -> None:
        """Wake every process still frozen (the run is over before its freeze is)."""
        for proc in list(self._frozen):
            self._resume(proc)


@dataclass
class Fleet:
    """The processes of one run: the world (the Zenoh router unless one is given) and the robot processes."""

    world: Forked
    world_log: Path
    robots: list[Forked] = field(default_factory=list)
    robot_logs: list[Path] = field(default_factory=list)
    robot_ids: list[list[int]] = field(default_factory=list)  # the robots each robot process holds

    @property
    def processes(self) -> list[Forked]:
        return [self.world, *self.robots]


async def _supervise(run_id: str, settings: ZenohSettings, mon: Monitor, fleet: Fleet, sc: scen.Scenario,
                     stop_event: asyncio.Event, injector: FaultInjector, outcome: Outcome) -> None:
    """Feed the monitor, carry out the faults, watch the processes and the progress, until every step is
    evaluated (or a stall, a failure, Ctrl-C, or the world's death)."""
    with open_session(settings) as session:
        loop = asyncio.get_running_loop()
        bus = Bus(session, loop)
        t0 = time.monotonic()
        full = sc.mission.neighbour_audit == "full"
        inbox = _subscribe(bus, run_id, full)

        # The world ends a step with process faults only once told they are carried out.
        injector.on_step_done = lambda step: bus.put(keys.faults_key(run_id), codec.encode(FaultsDone(step=step)))

        def dispatch(key: str, data: bytes) -> None:
            if key.endswith("/world/truth"):
                step = codec.peek_step(data)
                if step is not None:
                    injector.on_step(step, loop, t0)
            mon.dispatch(key, data)

        audit = None if full else _SampledAudit(bus, keys.nbr_all(run_id), inbox)
        if audit is not None:  # if step 0 is in a window: subscribed before the world can tick it
            audit.follow(0)
        pumps = [asyncio.ensure_future(pump(inbox, dispatch))]
        # After the subscriptions, on the same session: the router knows them before it forwards the
        # token, so the world (which ticks step 0 only once it sees the token) loses none to a late start.
        bus.declare_token(keys.alive_key(run_id, "supervisor", 0))
        tty = sys.stdout.isatty()
        try:
            # The world waits for this supervisor's token before step 0 and for its leaving after the
            # final tick: the supervisor stays until every step is evaluated (or the watchdog reports a
            # stall), so no estimate still on its way through the world's router is lost.
            await _watch(run_id, bus, mon, fleet, sc, stop_event, outcome, audit, t0, tty)
            _report_world_end(fleet, mon, stop_event, outcome)
        finally:
            if tty:
                print()
            for p in pumps:
                p.cancel()


def _subscribe(bus: Bus, run_id: str, full: bool):
    """The supervisor's inbox: every message of the run under the full audit; else the statuses, estimates,
    ground truth and waits (the sampled audit adds the neighbour traffic in its windows: every message the
    supervisor receives is also one more the router forwards). One queue for everything: a sender's
    messages then reach the monitor in the order it sent them."""
    if full:
        return bus.subscribe(keys.run_all(run_id))
    inbox = bus.subscribe(keys.status_all(run_id))
    bus.subscribe(keys.est_all(run_id), into=inbox)
    bus.subscribe(keys.truth_key(run_id), into=inbox)
    bus.subscribe(keys.wait_all(run_id), into=inbox)
    return inbox


class _SampledAudit:
    """The supervisor's subscription to the neighbour traffic under the sampled audit: on in the steps of
    the audit's windows (:func:`~deploy.monitor.audit_window`) only."""

    def __init__(self, bus: Bus, key: str, inbox) -> None:
        self.bus, self.key, self.inbox = bus, key, inbox
        self.on = False

    def follow(self, step: int) -> None:
        """Subscribed while ``step`` (the next to be evaluated) is in a window, unsubscribed otherwise."""
        want = audit_window(step)
        if want and not self.on:
            self.bus.subscribe(self.key, into=self.inbox)
        elif self.on and not want:
            self.bus.unsubscribe(self.key)
        self.on = want


async def _watch(run_id: str, bus: Bus, mon: Monitor, fleet: Fleet, sc: scen.Scenario, stop_event: asyncio.Event,
                 outcome: Outcome, audit: _SampledAudit | None, t0: float, tty: bool) -> None:
    """Until every step is evaluated, the world is gone or the run is stopped, every 0.2 s: follow the
    sampled audit's windows, check the robot processes (a failure ends the watch), the watchdog (a stall
    ends it) and print the progress line."""
    last_print = 0.0
    dead_reported: set[int] = set()
    progress_step, progress_t = mon.done_step, time.monotonic()
    while not mon.complete and fleet.world.poll() is None and not stop_event.is_set():
        await asyncio.sleep(0.2)
        if audit is not None:
            audit.follow(mon.done_step + 1)
        _check_robot_processes(fleet, bus, run_id, outcome, dead_reported, mon.done_step)
        if outcome.failed:
            print(f"\nscout run: failed: {outcome.failed}", file=sys.stderr, flush=True)
            break
        now = time.monotonic()
        if mon.done_step != progress_step:
            progress_step, progress_t = mon.done_step, now
        idle_s = now - progress_t
        # Before the first step, the processes are still starting (imports take tens of seconds
        # on a busy machine): the watchdog allows that on top of the stall timeout.
        limit_s = sc.mission.stall_timeout_s + (STARTUP_ALLOWANCE_S if mon.done_step < 0 else 0.0)
        if idle_s > limit_s:
            outcome.stalled = (f"no step completed for {idle_s:.0f} s after step {mon.done_step}; "
                               f"waiting: {mon.describe_waits()}")
            log.error("watchdog: %s", outcome.stalled)
            print(f"\nscout run: stalled: {outcome.stalled}", file=sys.stderr, flush=True)
            break
        if mon.records and (now - last_print > (0.5 if tty else 10.0)):
            last_print = now
            line = progress_line(mon.records[-1], sc.steps, sc.world.dt_s, now - t0, idle_s)
            print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)


def _report_world_end(fleet: Fleet, mon: Monitor, stop_event: asyncio.Event, outcome: Outcome) -> None:
    """A world that died fails the run; one that ended before every step was evaluated is logged."""
    world = fleet.world
    if world.poll() is not None and world.returncode != 0 and not stop_event.is_set():
        outcome.failed["world"] = f"exited with code {world.returncode}: {_last_line(fleet.world_log)}"
        print(f"\nscout run: the world process died: {outcome.failed['world']}", file=sys.stderr, flush=True)
    elif not mon.complete and outcome.stalled is None and not stop_event.is_set() and not outcome.failed:
        # The world goes only after this supervisor has left: it went early (it lost the token), and the
        # steps after the last complete one have no result: the run has failed.
        outcome.failed["world"] = (f"ended early: steps after {mon.done_step} were never complete (estimates or "
                                   f"statuses missing)")
        print(f"\nscout run: the world {outcome.failed['world']}", file=sys.stderr, flush=True)


def _check_robot_processes(fleet: Fleet, bus: Bus, run_id: str, outcome: Outcome, reported: set[int],
                           step: int) -> None:
    """A robot process that exited: an ``exited`` token for each of its robots says so to the world, which
    retires them (a process killed before it could declare its robots' tokens too: the world would wait
    for them forever); an exit with an error is reported once, and the run has failed. Each exit is noted
    in ``outcome.exited`` with ``step``, the last step evaluated then (a death no fault explains fails
    the run: :func:`unexplained_losses`)."""
    for i, p in enumerate(fleet.robots):
        if p.poll() is None or i in reported:
            continue
        reported.add(i)
        outcome.exited[i] = (p.returncode, step)
        for r in fleet.robot_ids[i]:
            bus.declare_token(keys.alive_key(run_id, "exited", r))
        if p.returncode == 0:
            continue
        log.warning("robot process %d exited (code %s): the mission goes on without it", i, p.returncode)
        why = f"exited with code {p.returncode}: {_last_line(fleet.robot_logs[i])}"
        if p.returncode > 0:  # an error, not a kill: the team goes on, the run has failed
            outcome.errors[f"robot process {i}"] = why
            print(f"\nscout run: robot process {i} died: {why}", file=sys.stderr, flush=True)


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


def _merge_recordings(parts: list[Path], target: Path) -> str | None:
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        return "no recording parts were written"
    exe = Path(sys.executable).with_name("rerun")
    # `optimize` merges and compacts: the parts hold one tiny chunk per logged row (each process logs a
    # few rows per step); compacted, the full mission's recording went from 717 MB to 21 MB, same rows.
    cmd = [str(exe) if exe.exists() else "rerun", "rrd", "optimize", *map(str, parts), "-o", str(target)]
    env = dict(os.environ)
    cfg = tempfile.mkdtemp(prefix=f"scout-rerun-{_safe_name(target.parent.name)}-")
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


#: What a run writes into its output folder (``parts`` is a folder): one of them there is an earlier run.
RUN_OUTPUTS = ("summary.json", "scenario.toml", "metrics.csv", "targets.csv", "recording.rrd", "parts",
               "world.log", "zygote.log", "viewer.log", "robot-*.log", "robots-*.log")


def claim_output_folder(out: Path, force: bool = False) -> None:
    """Make ``out`` the folder of this run alone: an earlier run's outputs there are refused
    (:class:`ConfigError`), or removed first with ``force``.

    A run mixed into an earlier one's folder would merge the stale
    ``parts/*.rrd`` into its recording and count the stale
    ``parts/robot-*.json`` in its summary. Only what a run writes
    (:data:`RUN_OUTPUTS`) is looked for and removed: other files (a study's
    ``run.log``) stay. An empty or missing folder is this run's at once.
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} is a file, not a folder", "--out")
    found = sorted({p for pattern in RUN_OUTPUTS for p in out.glob(pattern)}) if out.is_dir() else []
    if not found:
        return
    if not force:
        names = [p.name + ("/" if p.is_dir() else "") for p in found]
        listed = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
        raise ConfigError(f"{out} holds an earlier run ({listed}): choose another folder, or add --force to "
                          "replace that run", "--out")
    for p in found:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


VIEWER_BIND = "127.0.0.1"
"""The address the live viewer listens on unless told otherwise: loopback, so that only this machine reaches
the run's live data."""


def viewer_url(bind: str, port: int) -> str:
    """The URL a run streams to when its viewer listens on ``bind`` (an IP address; on a wildcard address,
    the viewer is reached through loopback)."""
    try:
        address = ipaddress.ip_address(bind)
    except ValueError:
        raise ConfigError(f"the viewer binds to an IP address (127.0.0.1, 0.0.0.0, ::), got {bind!r}",
                          "--viewer-bind") from None
    if address.is_unspecified:
        return f"rerun+http://127.0.0.1:{port}/proxy"
    host = f"[{address}]" if address.version == 6 else str(address)
    return f"rerun+http://{host}:{port}/proxy"


VIEWERS: list[subprocess.Popen] = []
"""Viewers started by ``run_mission(viewer=True)`` in this process: left running for the user after the run
(held here so they are reaped, not reported as leaked; a test stops them with ``launch.stop(VIEWERS)``)."""


def _check_network(sc: scen.Scenario, run_id: str | None, router_endpoint: str | None, access_rules: bool,
                   credentials: CredentialSet | None, zenoh_config: str | None,
                   remote_robots: frozenset[int]) -> str | None:
    """Refuse a run whose network cannot work, before anything starts; the run id (the credentials' if given)."""
    groups = robot_groups(sc.mission.robots, sc.mission.agents_per_process)
    if not remote_robots <= set(range(sc.mission.robots)):
        raise ConfigError(f"no such robots in the run: {sorted(remote_robots - set(range(sc.mission.robots)))}",
                          "remote_robots")
    if any(remote_robots & set(g) and not set(g) <= remote_robots for g in groups):
        raise ConfigError(f"remote robots must be whole processes of {sc.mission.agents_per_process}: "
                          f"{[list(g) for g in groups if remote_robots & set(g)]}", "remote_robots")
    if remote_robots and sc.faults.process_faults(sc.mission.robots, sc.steps, sc.faults_seed):
        raise ConfigError("process faults act on the processes this supervisor started: none with remote robots",
                          "faults")
    if credentials is not None:
        if run_id is not None and run_id != credentials.run:
            raise ConfigError(f"the credentials are for run {credentials.run!r}, not {run_id!r}", "run_id")
        run_id = credentials.run
        missing = sorted({"world", "supervisor", *(Identity("robots", g).user for g in groups)} - set(credentials.users))
        if missing:
            raise ConfigError(f"no credentials for {', '.join(missing)} (made for another number of robots or "
                              "robots per process?)", "credentials")
    elif access_rules and router_endpoint:
        raise ConfigError("a run on a router of its own needs the run's credentials (scout credentials), "
                          "or the access rules switched off", "credentials")
    if credentials is not None and not access_rules:
        raise ConfigError("credentials given with the access rules switched off: choose one", "credentials")
    if remote_robots and not router_endpoint:
        raise ConfigError("remote robots reach the run only through a router of its own (--router): the local "
                          "run's socket is private", "remote_robots")
    if zenoh_config is not None:  # read now: a bad file fails before anything starts or is replaced
        ZenohSettings(mode="client", connect=("unixsock-stream/unused",), config_file=zenoh_config).to_config()
    return run_id


@dataclass(frozen=True)
class RunNetwork:
    """How the processes of a run join its Zenoh network: the router's settings, the supervisor's
    (``client``), and each robot process's, each with its own credentials file (when the rules are on)."""

    router: ZenohSettings  # the world's: the router itself, or a client of the external router
    client: ZenohSettings  # the supervisor's
    credentials: CredentialSet | None

    @classmethod
    def make(cls, run_id: str, sock_dir: str, m, router_endpoint: str | None, access_rules: bool,
             credentials: CredentialSet | None, zenoh_config: str | None) -> "RunNetwork":
        """A local run's router is the world, on a unix socket in ``sock_dir``, where a fresh
        :class:`CredentialSet` is written when the rules are on and none is given."""
        if access_rules and credentials is None:
            credentials = write_credentials(Path(sock_dir) / "credentials", run_id,
                                            run_identities(m.robots, m.agents_per_process))
        login = _login(credentials, zenoh_config)
        if router_endpoint:
            endpoint = router_endpoint
            router = ZenohSettings(mode="client", connect=(endpoint,), **login("world"))  # joins the external router
        else:
            endpoint = f"unixsock-stream/{os.path.join(sock_dir, 'router.sock')}"
            rules = {} if credentials is None else {"users_file": str(credentials.users_file),
                                                    "access_file": str(credentials.access_file)}
            router = ZenohSettings(mode="router", listen=(endpoint,), **rules, **login("world"))
        return cls(router, ZenohSettings(mode="client", connect=(endpoint,), **login("supervisor")), credentials)

    def robot_settings(self, group) -> ZenohSettings:
        """The settings of the robot process that holds the robots ``group``."""
        user = Identity("robots", tuple(group)).user
        return replace(self.client, credentials_file=None if self.credentials is None
                       else str(self.credentials.file_of(user)))


def _login(credentials: CredentialSet | None, zenoh_config: str | None):
    """A process's own credentials (by file) and the user's Zenoh base configuration, as settings."""
    def login(user: str) -> dict:
        if credentials is None:
            return {"config_file": zenoh_config}
        return {"config_file": zenoh_config, "credentials_file": str(credentials.file_of(user))}
    return login


def run_mission(sc: scen.Scenario, out: Path, viewer: bool = False, connect_url: str | None = None,
                run_id: str | None = None, router_endpoint: str | None = None, viewer_command: list[str] | None = None,
                viewer_port: int = 9876, access_rules: bool = True, credentials: CredentialSet | None = None,
                zenoh_config: str | None = None, remote_robots: frozenset[int] = frozenset(),
                viewer_bind: str = VIEWER_BIND, force: bool = False) -> dict:
    """Run the whole mission as separate processes; returns the summary (also written to summary.json).

    Every process saves its part of the recording (merged into
    ``recording.rrd`` at the end); with ``connect_url`` (or ``viewer``) it also
    streams it live to the Rerun viewer there. ``viewer`` starts
    ``viewer_command`` (default: the venv's ``rerun``) with ``--bind
    viewer_bind --port viewer_port`` and streams to it; the viewer listens
    on loopback unless ``viewer_bind`` asks for another address, and is left
    running for the user. Tests pass a headless collector (``rerun
    --serve-grpc --save FILE``) as ``viewer_command``.

    ``out`` holds this run alone: a folder with an earlier run's outputs is
    refused unless ``force`` replaces that run (:func:`claim_output_folder`).
    A robot lost without an injected fault fails the run: it is named in the
    summary's ``"failed"`` (:func:`unexplained_losses`).

    The scenario's process faults (``[faults]``: kill, kill-random, freeze)
    are carried out by a :class:`FaultInjector`; the watchdog ends a run in
    which no step completes for ``mission.stall_timeout_s``, with
    ``"stalled"`` in the summary naming who waits for what.
    ``router_endpoint``: join a Zenoh router that already runs (``scout router``,
    possibly on another host) instead of making the world process the router;
    the world, the robots and the supervisor then all connect to it as clients.

    ``access_rules`` (the default): every process logs in with a user and
    password of its own, and the router (the world, or the external one)
    lets each do only what :mod:`protocol.access` grants it. A local run
    makes a fresh :class:`CredentialSet` in its private folder; a run on an
    external router needs the set that router was started with
    (``credentials``, from ``scout credentials``), whose run id it takes.
    ``zenoh_config``: a user's Zenoh configuration file, the base of every
    process's settings. ``remote_robots``: robots whose processes are
    started elsewhere (``scout robot`` on another host, through a router
    peered with this run's); the world waits for them as for the others.
    They must be whole robot processes (``agents_per_process`` robots each).
    """
    remote_robots = frozenset(remote_robots)
    run_id = _check_network(sc, run_id, router_endpoint, access_rules, credentials, zenoh_config, remote_robots)
    sc, mission_map = scen.resolve_map(sc)  # the map's resolution and start, explicit for every process
    if viewer and not connect_url:
        viewer_url(viewer_bind, viewer_port)  # an address that is no IP fails now, before anything starts
    claim_output_folder(out, force)
    out.mkdir(parents=True, exist_ok=True)
    (out / "parts").mkdir(exist_ok=True)
    (out / "scenario.toml").write_text(sc.to_toml())
    code = code_version()  # before anything starts: a checkout changed during the run does not count
    run_id = run_id or f"run{sc.mission.seed}x{int(time.time()) % 100000}"
    sock_dir = tempfile.mkdtemp(prefix=f"scout-{_safe_name(run_id)}-")  # named by the run: who left it
    old_handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    asked: list[bool] = []  # Ctrl-C or SIGTERM while the world starts: noted, and acted on once the mission exists
    _on_interrupt(lambda: asked.append(True))
    try:  # the run's credentials never outlive it, whatever fails before the run starts
        net = RunNetwork.make(run_id, sock_dir, sc.mission, router_endpoint, access_rules, credentials, zenoh_config)
        viewer_proc = None
        if viewer and not connect_url:
            viewer_proc = _start_viewer(out, viewer_command, viewer_port, viewer_bind)
            connect_url = viewer_url(viewer_bind, viewer_port)
        mission = _start_world(sc, out, run_id, net, connect_url)
    except BaseException:
        signal.signal(signal.SIGINT, old_handlers[0])
        signal.signal(signal.SIGTERM, old_handlers[1])
        shutil.rmtree(sock_dir, ignore_errors=True)
        raise

    def interrupt():  # until the supervision has its own handlers: stop what was started, keep what was recorded
        mission.outcome.interrupted = True  # (first: the flag holds even if the exception is lost, see _run_fleet)
        raise KeyboardInterrupt

    _on_interrupt(interrupt)
    try:
        if asked:
            interrupt()
        _run_fleet(mission, router_endpoint, remote_robots)
    except KeyboardInterrupt:  # Ctrl-C before the supervision has its own handlers (the processes still starting)
        mission.outcome.interrupted = True
        raise
    finally:
        signal.signal(signal.SIGINT, old_handlers[0])
        signal.signal(signal.SIGTERM, old_handlers[1])
        summary = _wind_up(mission, sock_dir, code, mission_map, viewer_proc)
    return summary


def _on_interrupt(act) -> None:
    """Ctrl-C (SIGINT) and SIGTERM call ``act()`` from now on."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: act())


@dataclass
class _Mission:
    """A mission that has started: its settings, network and folder, the supervisor's recording and monitor,
    the run's zygote and processes, and how the supervision went."""

    sc: scen.Scenario
    out: Path
    run_id: str
    net: RunNetwork
    connect_url: str | None  # where every process streams its part of the recording live, if anywhere
    sup_rec: object  # the supervisor's recording
    csv_sink: CsvSink
    mon: Monitor
    t_start: float  # [s], time.monotonic()
    zygote: Zygote
    fleet: Fleet
    outcome: Outcome = field(default_factory=Outcome)
    injector: FaultInjector | None = None  # once the robot processes are started

    @property
    def parts(self) -> Path:
        return self.out / "parts"

    @property
    def scenario_path(self) -> Path:
        return self.out / "scenario.toml"


def _rec_args(parts: Path, name: str, connect_url: str | None) -> list[str]:
    """A process's recording options: every part is saved; live runs also stream it."""
    return ["--rrd", str(parts / f"{name}.rrd"), *(["--connect-url", connect_url] if connect_url else [])]


def _spawn_limit_s(sc: scen.Scenario) -> float:
    """How long a process may take to start [s]: what the watchdog allows before the first step."""
    return sc.mission.stall_timeout_s + STARTUP_ALLOWANCE_S


def _start_world(sc: scen.Scenario, out: Path, run_id: str, net: RunNetwork, connect_url: str | None) -> _Mission:
    """Open the supervisor's recording and its monitor, then start the run's zygote and the world through it."""
    parts = out / "parts"
    sup_rec = recording.open_recording(run_id, str(parts / "supervisor.rrd"), connect_url)
    recording.send_blueprint(sup_rec)
    csv_sink = CsvSink(out)
    mon = Monitor(sc, sinks=[csv_sink, RerunSink(sup_rec)])
    t_start = time.monotonic()
    world_args = ["world", "--run", run_id, "--scenario", str(out / "scenario.toml"),
                  "--await-supervisor", str(os.getpid()), *_rec_args(parts, "world", connect_url),
                  *net.router.as_args()]
    # The world and the robots are forked by the run's zygote, which imports their packages once.
    zygote = Zygote(str(out), str(out / "zygote.log"))
    try:
        fleet = Fleet(zygote.spawn(world_args, out / "world.log", "scout-world", _spawn_limit_s(sc)), out / "world.log")
    except RuntimeError as e:
        zygote.close()
        raise RuntimeError(f"{e}: {_last_line(out / 'zygote.log')}") from None
    return _Mission(sc, out, run_id, net, connect_url, sup_rec, csv_sink, mon, t_start, zygote, fleet)


def _run_fleet(mission: _Mission, router_endpoint: str | None, remote_robots: frozenset[int]) -> None:
    """Once the world listens: start the robot processes and supervise the run, then let every process exit
    (when the run ended as it should)."""
    sc, fleet, outcome = mission.sc, mission.fleet, mission.outcome
    m = sc.mission
    if router_endpoint is None:
        _wait_for_world(mission)
    world_up = not (outcome.stalled or outcome.failed)
    ids = list(range(m.robots)) if world_up else []
    for g in [ids[k:k + m.agents_per_process] for k in range(0, len(ids), m.agents_per_process)]:
        if not set(g) <= remote_robots and not outcome.interrupted:  # else started elsewhere (another host's
            _spawn_robots(mission, g)                                 # router), or the run was interrupted
    mission.injector = FaultInjector(sc.faults.process_faults(m.robots, sc.steps, sc.faults_seed), fleet.robots,
                                     m.agents_per_process, sc.faults_seed)
    # An interrupt is a flag before it is an exception: one raised where Python drops exceptions (a finaliser)
    # still stops the run here.
    if world_up and not outcome.interrupted:
        _run_supervision(mission.run_id, mission.net.client, mission.mon, fleet, sc, mission.injector, outcome)
    if not outcome.interrupted and outcome.stalled is None and not outcome.failed:
        for p in fleet.processes:
            try:
                p.wait(15.0)
            except subprocess.TimeoutExpired:
                log.warning("process %s did not exit: stopping it", p.args[3] if len(p.args) > 3 else p.args)


def _wait_for_world(mission: _Mission) -> None:
    """Wait until the world (the run's router) listens; one that does not, or dies first, ends the run as
    stalled or failed."""
    fleet, outcome = mission.fleet, mission.outcome
    # A busy machine can take minutes to import the world's packages: it is allowed what the
    # watchdog allows before the first step, reported meanwhile.
    limit_s = _spawn_limit_s(mission.sc)
    try:
        wait_for_endpoint(fleet.world, mission.net.client.connect[0], limit_s, report=lambda s: print(
            f"scout run: the world process is starting ({s:.0f} s)", file=sys.stderr, flush=True))
    except RuntimeError:
        if fleet.world.poll() is None:
            outcome.stalled = f"the world process was not listening after {limit_s:.0f} s"
        else:
            outcome.failed["world"] = (f"exited with code {fleet.world.returncode} before listening: "
                                       f"{_last_line(fleet.world_log)}")
        print(f"\nscout run: {outcome.stalled or outcome.failed['world']}", file=sys.stderr, flush=True)


def _spawn_robots(mission: _Mission, group: list[int]) -> None:
    """Start the robot process that holds the robots ``group``, through the run's zygote."""
    out, fleet = mission.out, mission.fleet
    name = f"robots-{group[0]}" if len(group) > 1 else f"robot-{group[0]}"
    robot_z = mission.net.robot_settings(group)
    fleet.robots.append(mission.zygote.spawn(
        ["robot", "--run", mission.run_id, "--ids", ",".join(map(str, group)), "--scenario",
         str(mission.scenario_path), "--stats-dir", str(mission.parts),
         *_rec_args(mission.parts, name, mission.connect_url), *robot_z.as_args()], out / f"{name}.log",
        f"scout-{name}", _spawn_limit_s(mission.sc)))
    fleet.robot_logs.append(out / f"{name}.log")
    fleet.robot_ids.append(group)


def _wind_up(mission: _Mission, sock_dir: str, code: dict, mission_map,
             viewer_proc: subprocess.Popen | None) -> dict:
    """Stop every process, remove the run's socket and credentials, merge the recording, and write the
    summary (what was recorded so far, however the run ended); returns it."""
    sc, out, fleet, outcome, injector = mission.sc, mission.out, mission.fleet, mission.outcome, mission.injector
    parts, mon = mission.parts, mission.mon
    stop(fleet.processes)
    mission.zygote.close()
    shutil.rmtree(sock_dir, ignore_errors=True)  # the socket and the credentials: gone with the processes
    wall = time.monotonic() - mission.t_start
    mission.csv_sink.close()
    recording.close_recording(mission.sup_rec)
    merge_error = _merge_recordings(sorted(parts.glob("*.rrd")), out / "recording.rrd")
    if merge_error is None:
        for part in parts.glob("*.rrd"):  # merged: the parts would double the disk use
            part.unlink()
    # viewer_proc, if any, stays open for the user (its own process group: stopping the run leaves it)
    losses = unexplained_losses([(r, k) for r, k, _mass in mon.robots_lost],
                                explained_losses(injector.done if injector is not None else [], fleet.robot_ids),
                                outcome.exited, fleet.robot_ids)
    for who, why in losses.items():
        log.error("%s %s", who, why)
    summary = {
        **mission_summary(sc, code, mon, mission_map, wall, interrupted=outcome.interrupted,
                          stalled=outcome.stalled, failed={**outcome.errors, **outcome.failed, **losses},
                          faults=_faults_summary(sc, injector, mon, parts)),
        "engine": "processes",
        "run_id": mission.run_id,
        "world_exit_code": fleet.world.returncode,
        "robot_exit_codes": [p.returncode for p in fleet.robots],
        "recording": None if merge_error else str(out / "recording.rrd"),
        "recording_error": merge_error,
        "recording_streamed_to": mission.connect_url,
        "viewer_pid": viewer_proc.pid if viewer_proc is not None else None,
        "robot_stats": _robot_stats(parts),
    }
    stats = summary["robot_stats"]
    summary["traffic_by_kind"] = traffic_by_kind([d.get("sent_by_kind", {}) for d in stats.values()],
                                                 sum(d.get("steps", 0) for d in stats.values()))
    write_summary(out, summary)
    return summary


def mission_summary(sc: scen.Scenario, code: dict, mon: Monitor, mission_map, wall_s: float, *, interrupted: bool,
                    stalled: str | None, failed: dict, faults: dict) -> dict:
    """What ``summary.json`` says of a run in either engine: its settings, code and versions, how it ended, its
    faults and map, the monitor's evaluation, and its times; each engine adds its own keys."""
    sim_s = mon.records[-1].time_s if mon.records else 0.0
    return {
        "scenario": {"mission": asdict(sc.mission), "world": asdict(sc.world), "robot": asdict(sc.robot_config())},
        "code": code,
        "versions": package_versions(),
        "seed": sc.mission.seed,
        "interrupted": interrupted,
        "stalled": stalled,
        "failed": failed or None,
        "faults": faults,
        "map": mission_map.report(),
        **mon.summary(),
        "wall_time_s": wall_s,
        "sim_time_s": sim_s,
        "speed_vs_real_time": sim_s / wall_s if mon.records and wall_s > 0 else 0.0,
    }


def write_summary(out: Path, summary: dict) -> None:
    """``out/summary.json``: strict JSON (non-finite numbers as strings, numpy values as Python's)."""
    (out / "summary.json").write_text(json.dumps(_finite(summary), indent=2, default=_json_default, allow_nan=False))


def _start_viewer(out: Path, viewer_command: list[str] | None, port: int, bind: str = VIEWER_BIND) -> subprocess.Popen:
    """The viewer command (default: the venv's ``rerun``) listening on ``bind`` and ``port``, in a process
    group of its own. Rerun listens on every interface without ``--bind``: it is always given."""
    if viewer_command is None:
        exe = Path(sys.executable).with_name("rerun")
        viewer_command = [str(exe) if exe.exists() else "rerun"]
    proc = spawn([*viewer_command, "--bind", bind, "--port", str(port)], str(out / "viewer.log"))
    VIEWERS.append(proc)
    return proc


def _run_supervision(run_id: str, client: ZenohSettings, mon: Monitor, fleet: Fleet, sc: scen.Scenario,
                     injector: FaultInjector, outcome: Outcome) -> None:
    """Supervise on an event loop of its own; Ctrl-C and SIGTERM end the supervision, not the process."""
    loop = asyncio.new_event_loop()
    stop_event = asyncio.Event()

    def on_signal(*_):
        outcome.interrupted = True
        if not loop.is_closed():
            loop.call_soon_threadsafe(stop_event.set)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if outcome.interrupted:  # (an interrupt whose exception was lost on the way here)
        stop_event.set()
    try:
        loop.run_until_complete(_supervise(run_id, client, mon, fleet, sc, stop_event, injector, outcome))
    finally:
        loop.close()
        injector.resume_all()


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
    recovery["phd_mass_adopted"] = sum(mon.recovered.values())
    return {"specs": list(sc.faults.specs), "seed": sc.faults_seed,
            "process_faults": injector.done if injector is not None else [],
            "robots_lost": [{"robot": r, "step": k, "phd_mass_held": m} for r, k, m in mon.robots_lost],
            # Steps the world began again because a robot died before it commanded them: step -> last try.
            "steps_tried_again": {str(k): a for k, a in sorted(mon.tries.items())},
            "messages": counts, "recovery": recovery,
            "retired_robots_said": {str(d["robot"]): d["retired"] for d in stats.values()
                                    if d.get("retired")}}


def explained_losses(done: list[dict], holders: list[list[int]] | None = None) -> dict[int, int]:
    """Robot -> the step from which an injected fault explains its loss.

    Each kill or freeze carried out (``done``, as :class:`FaultInjector` or
    :class:`~deploy.inmemory.InMemoryKills` lists them; one that found its
    process gone already did nothing) explains the loss of every robot of the
    process it acted on (``holders[process]``; without processes, of its own
    robot), from the step it was planned for on. ``kill-random`` picks its
    robots at random: ``done`` names the ones it picked.
    """
    explained: dict[int, int] = {}
    for d in done:
        if "result" in d:
            continue
        step = d.get("planned_step", d["step"])
        for r in (holders[d["process"]] if holders is not None and "process" in d else [d["robot"]]):
            explained[r] = min(explained.get(r, step), step)
    return explained


def unexplained_losses(lost: list[tuple[int, int]], explained: dict[int, int], exited: dict | None = None,
                       holders: list[list[int]] | None = None) -> dict[str, str]:
    """Every robot lost that no injected fault explains, by name: ``{"robot 7": "lost at step 15 without an
    injected fault"}``; empty when every loss is explained.

    ``lost``: (robot, the first step it is missing from), as the monitor saw
    the world retire it, whatever the reason (killed, frozen, exited, or made
    to retire itself). ``explained``: :func:`explained_losses`; a loss before
    the step of its fault is not explained by it. ``exited``: robot process
    -> (exit code, last step evaluated) of the processes that ended during
    the run, with their robots (``holders``): one killed by a signal loses
    its robots even when no later step showed the world retiring them.
    """
    out: dict[str, str] = {}
    for r, k in lost:
        if k < explained.get(r, k + 1):
            out[f"robot {r}"] = f"lost at step {k} without an injected fault"
    gone = {r for r, _k in lost}
    for i, (code, step) in sorted((exited or {}).items()):
        if code is None or code >= 0:
            continue
        for r in (holders[i] if holders is not None else []):
            if r not in gone and r not in explained:
                when = f"after step {step}" if step >= 0 else "before step 0"
                out[f"robot {r}"] = f"its process was killed by signal {-code} {when} without an injected fault"
    return out


def traffic_by_kind(counters: list[dict], robot_steps: int) -> dict:
    """Neighbour traffic per message kind, summed over robots: ``{kind: {messages, bytes,
    messages_per_robot_step, bytes_per_robot_step}}`` from each robot's ``{kind: [messages, bytes]}``."""
    total: dict[str, list[int]] = {}
    for c in counters:
        for kind, (m, b) in c.items():
            t = total.setdefault(kind, [0, 0])
            t[0] += int(m)
            t[1] += int(b)
    per = max(1, int(robot_steps))
    return {k: {"messages": m, "bytes": b, "messages_per_robot_step": m / per, "bytes_per_robot_step": b / per}
            for k, (m, b) in sorted(total.items())}


def _safe_name(text: str) -> str:
    """``text`` as a short file-name part (letters, digits, ``-`` and ``_``; at most 24 characters)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", text)[:24]


def _robot_stats(parts: Path) -> dict:
    stats = {}
    for f in sorted(parts.glob("robot-*.json")):
        try:
            d = json.loads(f.read_text())
            stats[str(d["robot"])] = d
        except (OSError, ValueError, KeyError):
            continue
    return stats


def code_version() -> dict:
    """The code this run ran: the git commit of scout's checkout, and whether its code had changes.

    ``{"commit": None, "modified": None}`` outside a git checkout (an
    installed package, a copied tree): the run then says it does not know.
    """
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--verify", "HEAD"], capture_output=True,
                              text=True, timeout=30)
        if head.returncode != 0 or not (root / ".git").exists():
            return {"commit": None, "modified": None}
        changes = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--",
                                  "agents", "world", "protocol", "deploy"], capture_output=True, text=True,
                                 timeout=30)
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}
    return {"commit": head.stdout.strip(), "modified": changes.returncode != 0 or bool(changes.stdout.strip())}


#: The distributions whose versions a summary names (scout's pinned dependencies).
PINNED = ("eclipse-zenoh", "numpy", "scipy", "msgpack", "rerun-sdk", "pyyaml", "pillow", "matplotlib")


def package_versions() -> dict:
    """The Python and package versions a run ran on: the same seed gives the same bytes only on the same ones."""
    import platform
    from importlib import metadata

    def version(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {"scout": version("scout"), "python": platform.python_version(),
            "packages": {name: version(name) for name in PINNED}}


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
