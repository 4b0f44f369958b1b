"""The ``scout`` command line.

Subcommands:

- ``scout world``: the world process (ground truth, sensor readings, clock).
- ``scout fake-robot``: one scripted robot process (for testing the world).
- ``scout fleet``: spawn N scripted robot processes and wait for them.
- ``scout run``: the mission: world and robot processes over Zenoh, with a
  progress bar, results and a Rerun recording in an output folder.
- ``scout robot``: one process of robot tasks (started by ``scout run``, or by
  hand on another host).
- ``scout demo``: the world with a scripted fleet of fake robots.
- ``scout router``: a Zenoh router with a run's credentials and access rules,
  peered with others by ``--connect`` (for multi-host set-ups).
- ``scout credentials``: a run's credentials and access rules, for a run across hosts.
- ``scout experiment STUDY --out DIR``: a study of many runs and its figures.
- ``scout bench visibility|world|robot|phd-gap|tracking|estimators|phd-floor|shadow``: benchmarks that print figures.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from dataclasses import replace

from protocol.errors import ScoutError
from protocol.io.transport import ZenohSettings, add_zenoh_args, settings_from_args

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _world_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default="run0", help="run id (keys are scout/<run>/...)")
    p.add_argument("--scenario", default=None, help="scenario TOML (its values win over the options below)")
    p.add_argument("--map", default="paper", help="paper | procedural:SEED | FILE.yaml (ROS map)")
    p.add_argument("--resolution", type=float, default=None, help="mission cell size [m] (default: 1 for built-in maps; for a ROS map, the coarsest multiple of its resolution that keeps its building connected)")
    p.add_argument("--robots", type=int, default=20, help="robots in the fleet")
    p.add_argument("--targets", type=int, default=20, help="targets at the start")
    p.add_argument("--steps", type=int, default=200, help="steps to run")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (one generator per run)")
    p.add_argument("--clutter-rate", type=float, default=None, help="expected false alarms per scan")


def build_world(args):
    """The pure World a ``scout world`` invocation simulates (also used by tests)."""

    from deploy.maps import fleet_starts, load_map
    from world.sim import World, WorldConfig
    from world.targets import TargetModel

    if args.scenario:
        from deploy import scenario as scen

        sc = scen.load(args.scenario)
        m = sc.mission
        grid = load_map(m.map, m.resolution_m, m.start_m)
        return World(grid, fleet_starts(grid, m.robots, m.deployment), sc.world_config(), seed=m.seed)
    grid = load_map(args.map, args.resolution)
    cfg = WorldConfig(targets=TargetModel(count=args.targets))
    if args.clutter_rate is not None:
        cfg = replace(cfg, sensor=replace(cfg.sensor, clutter_rate=args.clutter_rate))
    return World(grid, fleet_starts(grid, args.robots), cfg, seed=args.seed)


def world_zenoh_settings(args) -> ZenohSettings:
    """The world's Zenoh settings: a router on ``DEFAULT_ENDPOINT`` (loopback) unless told where to listen or connect."""
    settings = settings_from_args(args)
    if settings.mode == "router" and not settings.listen and not settings.connect:
        settings = replace(settings, listen=(DEFAULT_ENDPOINT,))
    return settings


def cmd_world(args) -> int:
    from world.io.process import WorldRunSettings, run_world

    world = build_world(args)
    steps, robots = args.steps, args.robots
    fault_steps: frozenset[int] = frozenset()
    if args.scenario:
        from deploy import scenario as scen

        sc = scen.load(args.scenario)
        steps, robots = sc.steps, sc.mission.robots
        if args.await_supervisor is not None:  # the supervisor carries out these (deploy.run.FaultInjector)
            fault_steps = frozenset(at for _kind, _robot, at, _s in sc.faults.process_faults(robots, steps,
                                                                                          sc.faults_seed))
    run = WorldRunSettings(run_id=args.run, steps=steps, expected_robots=robots,
                           supervisor_pid=args.await_supervisor, fault_steps=fault_steps)
    stats = asyncio.run(run_world(world, run, world_zenoh_settings(args), args.rrd, args.connect_url))
    rate = stats.steps_done / stats.wall_s if stats.wall_s > 0 else float("nan")
    print(f"world: {stats.steps_done} steps in {stats.wall_s:.2f} s ({rate:.1f} steps/s), "
          f"explored {world.explored_fraction():.3f}, bad messages {stats.bad_messages}, "
          f"robots retired {len(stats.retired)}, steps tried again {stats.redone_steps}", flush=True)
    return 0


def _recording_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rrd", default=None, help="save this process's part of the Rerun recording here")
    p.add_argument("--connect-url", default=None, help="stream the recording to a viewer (rerun+http://...)")


def cmd_robot(args) -> int:
    from agents.io.process import run_robots
    from deploy import scenario as scen
    from deploy.maps import load_map

    sc = scen.load(args.scenario)
    try:
        ids = sorted({int(x) for x in args.ids.split(",") if x.strip()})
    except ValueError:
        raise ScoutError(f"--ids must be comma-separated integers, got {args.ids!r}") from None
    # The robots know the extent of the grid they map into, never its contents.
    geometry = load_map(sc.mission.map, sc.mission.resolution_m, sc.mission.start_m).geometry
    steps = asyncio.run(run_robots(args.run, ids, geometry, sc.robot_config(), settings_from_args(args),
                                   args.rrd, args.connect_url, args.run, sc.mission.log_every_steps,
                                   args.stats_dir, sc.faults.messages, sc.faults_seed, team_size=sc.mission.robots))
    logging.getLogger("scout.robot").info("robots %s done: %s steps", ids, steps)
    return 0


def cmd_fake_robot(args) -> int:
    from world.io.scripted_fleet import run_fake_robot

    steps = asyncio.run(run_fake_robot(args.run, args.id, settings_from_args(args), args.record))
    logging.getLogger("scout.fleet").info("robot %d done after %d steps", args.id, steps)
    return 0


def cmd_fleet(args) -> int:
    from deploy.launch import scout_command, spawn, stop, wait_all

    zargs = settings_from_args(args).as_args()
    procs = [spawn(scout_command("fake-robot", "--run", args.run, "--id", str(i), *zargs)) for i in range(args.robots)]
    try:
        codes = wait_all(procs, args.timeout)
    finally:
        stop(procs)
    return 0 if all(c == 0 for c in codes) else 1


def cmd_router(args) -> int:
    import signal
    import threading

    from protocol.io.transport import open_session

    settings = ZenohSettings(mode="router", listen=tuple(args.listen or [DEFAULT_ENDPOINT]), connect=tuple(args.connect),
                             config_file=args.zenoh_config, credentials_file=args.credentials, users_file=args.users,
                             access_file=args.access)
    stop_event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop_event.set())
    with open_session(settings):
        print(f"router listening on {', '.join(settings.listen)}", flush=True)
        try:
            stop_event.wait()
        except KeyboardInterrupt:
            pass
    return 0


def cmd_credentials(args) -> int:
    from pathlib import Path

    from protocol.access import run_identities
    from protocol.io.credentials import write_credentials

    creds = write_credentials(Path(args.out), args.run, run_identities(args.robots, args.agents_per_process,
                                                                        routers=args.routers))
    print(f"credentials of run {creds.run} in {creds.folder}: {', '.join(creds.users)}\n"
          f"routers: --users {creds.users_file} --access {creds.access_file} --credentials "
          f"{creds.folder}/router-N.json; each process: --credentials {creds.folder}/USER.json (copy only "
          "the files a host needs)")
    return 0


def _robot_ids(text: str | None) -> frozenset[int]:
    """``2,3`` or ``10-19`` (or both, comma-separated) as a set of robot ids."""
    out: set[int] = set()
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        try:
            lo, _, hi = part.partition("-")
            out.update(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            raise ScoutError(f"robot ids are comma-separated integers or ranges (2,3 or 10-19), got {text!r}") from None
    return frozenset(out)


def cmd_run(args) -> int:
    import json
    import time
    from pathlib import Path

    from deploy import scenario as scen
    from deploy.run import run_mission

    sc = scen.load(args.scenario) if args.scenario else scen.Scenario()
    sc = scen.with_overrides(
        sc,
        mission=dict(map=args.map, resolution_m=args.resolution, start_m=args.start, robots=args.robots,
                     targets=args.targets,
                     duration_s=args.duration, seed=args.seed, agents_per_process=args.agents_per_process,
                     neighbour_audit=args.audit, stall_timeout_s=args.stall_timeout),
        robot=dict(partition=args.partition, d_f_m=args.d_f, strategy=args.strategy), faults=args.fault)
    sc, mission_map = scen.resolve_map(sc)  # a broken map or start fails now, before anything starts
    if mission_map.warning():
        print(f"scout run: warning: {mission_map.warning()}", file=sys.stderr, flush=True)
    out = Path(args.out) if args.out else Path("runs") / time.strftime(f"%Y%m%d-%H%M%S-seed{sc.mission.seed}")
    m = sc.mission
    print(f"scout run: {m.robots} robots, {m.targets} targets, map {m.map}, {m.duration_s:.0f} s, seed {m.seed}, "
          + (f"{m.agents_per_process} robot(s) per process" if args.engine == "processes" else "in memory")
          + f"; output in {out}", flush=True)
    if args.engine == "inmemory":
        from deploy.inmemory import run_inmemory

        summary = run_inmemory(sc, out, force=args.force)
    else:
        from protocol.io.credentials import load_credentials

        summary = run_mission(sc, out, viewer=args.viewer, connect_url=args.connect, router_endpoint=args.router,
                              access_rules=not args.no_access_control,
                              credentials=load_credentials(Path(args.credentials)) if args.credentials else None,
                              zenoh_config=args.zenoh_config, remote_robots=_robot_ids(args.remote_robots),
                              viewer_bind=args.viewer_bind, force=args.force)
    keys_shown = ("final_ospa_m", "mean_ospa_last_1000s_m", "final_explored_fraction", "time_to_99pct_explored_s",
                  "explored_fraction_at_s", "wall_time_s", "speed_vs_real_time", "neighbour_violations")
    if summary.get("failed"):
        for who, why in summary["failed"].items():
            print(f"scout run: FAILED: {who} {why}", file=sys.stderr)
        print(f"what was recorded so far: {out}/summary.json, metrics.csv, targets.csv", file=sys.stderr)
        return 1
    print(json.dumps({k: summary.get(k) for k in keys_shown}, indent=2))
    if summary.get("stalled"):
        print(f"scout run: STALLED: {summary['stalled']}\nwhat was recorded so far: {out}/summary.json, "
              "metrics.csv, targets.csv, recording.rrd", file=sys.stderr)
        return 3
    if args.engine == "inmemory":
        print(f"results: {out}/summary.json, metrics.csv, targets.csv, scenario.toml")
        return 0
    print(f"results: {out}/summary.json, metrics.csv, targets.csv, recording.rrd, scenario.toml")
    if summary.get("interrupted"):
        return 130
    return 0 if summary.get("world_exit_code") == 0 else 1


def cmd_demo(args) -> int:
    from deploy.demo import run_demo

    return run_demo(args)


def cmd_experiment(args) -> int:
    import os
    import tomllib
    from pathlib import Path

    from deploy.study import is_complete, list_studies, load_study, plan, study_path
    from deploy.study_report import summarise
    from deploy.study_runner import run_study

    if args.list:
        for name, text in list_studies().items():
            print(f"{name}: {text}")
        return 0
    if not args.study or not args.out:
        raise ScoutError("scout experiment STUDY --out DIR (or --list for the built-in studies)")
    study = load_study(study_path(args.study))
    base = None
    if args.scenario:
        try:
            base = tomllib.loads(Path(args.scenario).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ScoutError(f"--scenario {args.scenario}: {e}") from None
    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else None
    configs = [c.strip() for c in args.configs.split(",")] if args.configs else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = plan(study, out, seeds=seeds, configs=configs, base=base, engine=args.engine,
                 mission=dict(duration_s=args.duration, robots=args.robots, targets=args.targets))
    jobs = args.jobs or os.cpu_count() or 1
    where = f"the Dask cluster at {args.dask}" if args.dask else f"{jobs} local job(s)"
    print(f"scout experiment: study {study.name}, {len(specs)} runs ({len({s.config for s in specs})} "
          f"configurations x {len({s.seed for s in specs})} seeds), engine {args.engine}, on {where}; "
          f"output in {out}", flush=True)
    if args.summarise_only:
        results = []
        print(f"{sum(is_complete(s) for s in specs)} of {len(specs)} runs complete: summarising those, "
              "running nothing", flush=True)
    else:
        results = run_study(specs, jobs=jobs, dask_address=args.dask,
                            on_interrupt=lambda: summarise(study, specs, out),
                            report=lambda line: print(line, flush=True))
    failed = [r for r in results if not r["ok"]]
    summarise(study, specs, out)
    print(f"results: {out}/results.md, results.csv, {study.name}.png, explored.png")
    if failed:
        for r in failed:
            print(f"scout experiment: FAILED {r['config']}/seed{r['seed']}: {r['error']}", file=sys.stderr)
        return 1
    return 0


def cmd_bench(args) -> int:
    from deploy import bench

    return bench.main(args)


def version_text() -> str:
    """``scout VERSION (commit ...), Python X.Y.Z`` and the pinned packages' versions installed here."""
    from deploy.run import code_version, package_versions

    code = code_version()
    commit = (f"commit {code['commit'][:12]}{' with local changes' if code['modified'] else ''}"
              if code["commit"] else "not a git checkout")
    versions = package_versions()
    pkgs = ", ".join(f"{k} {v}" for k, v in versions["packages"].items())
    return f"scout {versions['scout']} ({commit}), Python {versions['python']}; {pkgs}"


class _HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, unless it says it already or has none worth saying."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or not action.option_strings or action.required
                or action.default in (None, False, [], argparse.SUPPRESS)):
            return text
        return f"{text} (default: %(default)s)"


class _Version(argparse.Action):
    """``--version``: worked out only when asked (it runs git), printed, then exit."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def make_parser() -> argparse.ArgumentParser:
    """The ``scout`` parser: one subcommand each, as the ``_add_*`` functions below make them."""
    parser = argparse.ArgumentParser(prog="scout", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at debug level")
    parser.add_argument("--version", action=_Version, nargs=0,
                        help="scout's version, commit, Python and pinned packages, then exit")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_world, _add_robot, _add_fake_robot, _add_fleet, _add_demo, _add_run, _add_experiment,
                _add_router, _add_credentials, _add_bench):
        add(sub)
    for p in sub.choices.values():
        p.formatter_class = _HelpFormatter
    return parser


def _add_world(sub) -> None:
    """``scout world``: the world process."""
    p = sub.add_parser("world", help="run the world process")
    _world_parser(p)
    p.add_argument("--await-supervisor", type=int, default=None, metavar="PID",
                   help="start step 0 only once the supervisor is live, and go only once it has left; PID is the "
                        "supervisor's (if that process goes before its token appears, so does the world)")
    _recording_args(p)
    add_zenoh_args(p, default_mode="router")
    p.set_defaults(func=cmd_world)


def _add_robot(sub) -> None:
    """``scout robot``: a process of robot tasks."""
    p = sub.add_parser("robot", help="run robot tasks (one or several) in this process")
    p.add_argument("--run", default="run0", help="run id (keys are scout/<run>/...)")
    p.add_argument("--ids", required=True, help="comma-separated robot ids, e.g. 0,1,2")
    p.add_argument("--scenario", required=True, help="scenario TOML (written by scout run)")
    p.add_argument("--stats-dir", default=None, help="write robot-<id>.json message counts here")
    _recording_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_robot)


def _add_fake_robot(sub) -> None:
    """``scout fake-robot``: one scripted robot."""
    p = sub.add_parser("fake-robot", help="run one scripted robot")
    p.add_argument("--run", default="run0", help="run id (keys are scout/<run>/...)")
    p.add_argument("--id", type=int, required=True, help="the robot id")
    p.add_argument("--record", default=None, help="write readings and commands to this file")
    add_zenoh_args(p)
    p.set_defaults(func=cmd_fake_robot)


def _add_fleet(sub) -> None:
    """``scout fleet``: N scripted robot processes."""
    p = sub.add_parser("fleet", help="spawn N scripted robot processes")
    p.add_argument("--run", default="run0", help="run id (keys are scout/<run>/...)")
    p.add_argument("--robots", type=int, default=20, help="scripted robot processes")
    p.add_argument("--timeout", type=float, default=3600.0, help="give up waiting for them after this long [s]")
    add_zenoh_args(p)
    p.set_defaults(func=cmd_fleet)


def _add_demo(sub) -> None:
    """``scout demo``: the world with a scripted fleet."""
    p = sub.add_parser("demo", help="the world with a scripted fleet on fixed paths, as separate processes "
                                    "(no PHD, no planner: a check of the world and the wire)")
    _world_parser(p)
    p.add_argument("--out", default=None, help="folder for process logs (default: a temp folder)")
    p.set_defaults(func=cmd_demo)


def _add_run(sub) -> None:
    """``scout run``: the mission's settings, its network and viewer, and its engine."""
    p = sub.add_parser("run", help="run the mission: world + one process per robot over Zenoh")
    _run_mission_args(p)
    _run_network_args(p)
    p.add_argument("--engine", choices=["processes", "inmemory"], default="processes",
                   help="processes (default): the world and each robot a process over Zenoh; inmemory: every "
                        "robot core in this process under the in-memory router, the same metrics.csv and "
                        "targets.csv, no recording, kills only (no freezes or message faults)")
    p.set_defaults(func=cmd_run)


def _run_mission_args(p: argparse.ArgumentParser) -> None:
    """``scout run``'s scenario, output folder, the paper's ablations, placement, audit, faults and watchdog."""
    from agents.config import RobotConfig
    from deploy import scenario as scen

    mission = scen.MissionSettings()
    p.add_argument("--scenario", default=None, help="scenario TOML file (options below override it)")
    p.add_argument("--map", default=None, help=f"paper | procedural:SEED | FILE.yaml (ROS map) (default {mission.map})")
    p.add_argument("--resolution", type=float, default=None, help="mission cell size [m] (default: 1 for built-in maps; for a ROS map, the coarsest multiple of its resolution that keeps its building connected)")
    p.add_argument("--start", default=None, metavar="X,Y",
                   help="where the team enters [m] (default: the map's start, or the most open free cell of "
                        "its largest free region)")
    p.add_argument("--robots", type=int, default=None, help=f"robots in the fleet (default {mission.robots})")
    p.add_argument("--targets", type=int, default=None, help=f"targets at the start (default {mission.targets})")
    p.add_argument("--duration", type=float, default=None,
                   help=f"simulated seconds (default {mission.duration_s:.0f})")
    p.add_argument("--seed", type=int, default=None,
                   help=f"the run's seed: the same seed gives the same results (default {mission.seed})")
    p.add_argument("--out", default=None, help="output folder (default runs/<date>-<time>-seed<K>); one that "
                                               "holds an earlier run is refused unless --force")
    p.add_argument("--force", action="store_true",
                   help="replace the earlier run in --out (its outputs are removed before this run starts)")
    p.add_argument("--partition", choices=["power", "voronoi"], default=None,
                   help="the cells' rule: power diagram weighted by NUSC (the paper's, default) or Voronoi")
    p.add_argument("--d-f", type=float, default=None,
                   help=f"frontier distance threshold d_f [m] (inf allowed; default {RobotConfig().d_f_m:g})")
    p.add_argument("--strategy", choices=["full", "coverage", "tracking"], default=None,
                   help="full: Algorithm 1 (default); coverage or tracking: that goal rule alone")
    p.add_argument("--agents-per-process", type=int, default=None,
                   help=f"robots per robot process (default {mission.agents_per_process})")
    p.add_argument("--audit", choices=["full", "sampled"], default=None,
                   help="neighbour-traffic audit: every message, or 10 steps in every 100 (default; "
                        "the full audit sends all traffic to the supervisor too)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable): kill:ROBOT@STEP, kill-random:FRACTION, "
                        "freeze:ROBOT@STEP:SECONDS, drop:P, delay:MAX_MS, duplicate:P, corrupt:P")
    p.add_argument("--stall-timeout", type=float, default=None,
                   help=f"end the run as stalled when no step completes for this long [s] (default "
                        f"{mission.stall_timeout_s:g})")


def _run_network_args(p: argparse.ArgumentParser) -> None:
    """``scout run``'s viewer, Zenoh router, credentials and access rules, and robots started elsewhere."""
    p.add_argument("--viewer", action="store_true", help="start a live Rerun viewer (needs a display)")
    p.add_argument("--viewer-bind", default="127.0.0.1", metavar="ADDRESS",
                   help="the IP address the --viewer listens on (default: loopback, this machine only; "
                        "0.0.0.0 or :: open it to the network)")
    p.add_argument("--connect", default=None, metavar="URL", help="stream to a running viewer (rerun+http://...)")
    p.add_argument("--router", default=None, metavar="ENDPOINT",
                   help="join this Zenoh router (scout router) instead of making the world the router")
    p.add_argument("--credentials", default=None, metavar="DIR",
                   help="the run's credentials (scout credentials), which the --router was started with; the run "
                        "takes its run id")
    p.add_argument("--remote-robots", default=None, metavar="IDS",
                   help="robots started by hand elsewhere (scout robot on another host), e.g. 10-19: not spawned "
                        "here, waited for like the others")
    p.add_argument("--no-access-control", action="store_true",
                   help="for debugging only: no credentials and no access rules (any process that reaches the "
                        "router may speak for any robot or for the world)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="your own Zenoh configuration (JSON5), the base of every process's; scout's settings go "
                        "on top")


def _add_experiment(sub) -> None:
    """``scout experiment``: a study of many runs."""
    p = sub.add_parser("experiment", help="a study: many seeded runs from a TOML study file, resumable, "
                                          "with its figures (built-in: fig4, the paper's Fig. 4)")
    p.add_argument("study", nargs="?", help="a built-in study (see --list) or a study TOML file")
    p.add_argument("--list", action="store_true", help="list the built-in studies")
    p.add_argument("--out", default=None, help="output folder: DIR/<config>/seed<K>/ per run, results at the top")
    p.add_argument("--jobs", type=int, default=None, help="runs at once (default: the number of cores)")
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default: the study's)")
    p.add_argument("--configs", default=None, help="comma-separated configurations (default: all)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds of every run")
    p.add_argument("--robots", type=int, default=None, help="robots of every run (default: the study's)")
    p.add_argument("--targets", type=int, default=None, help="targets of every run (default: the study's)")
    p.add_argument("--scenario", default=None, help="scenario TOML of the base settings (replaces the study's [base])")
    p.add_argument("--engine", choices=["processes", "inmemory"], default="processes",
                   help="each run's engine (see scout run --engine)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="send the runs to this Dask scheduler (dask.distributed) instead of local processes")
    p.add_argument("--summarise-only", action="store_true",
                   help="run nothing: write the results and figures of the runs already complete")
    p.set_defaults(func=cmd_experiment)


def _add_router(sub) -> None:
    """``scout router``: a Zenoh router for runs across hosts."""
    p = sub.add_parser("router", help="a Zenoh router, for runs across hosts (peer it with others by --connect)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"where to listen (default {DEFAULT_ENDPOINT}; anything but a unix socket needs --users)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="another router to peer with")
    p.add_argument("--users", default=None, metavar="FILE", help="the run's users.txt (scout credentials)")
    p.add_argument("--access", default=None, metavar="FILE", help="the run's access.json (scout credentials)")
    p.add_argument("--credentials", default=None, metavar="FILE",
                   help="this router's own login to the routers it connects to (router-N.json)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="your own Zenoh configuration (JSON5)")
    p.set_defaults(func=cmd_router)


def _add_credentials(sub) -> None:
    """``scout credentials``: a run's credentials and access rules."""
    p = sub.add_parser("credentials", help="make a run's credentials and access rules, for a run across hosts")
    p.add_argument("--run", required=True, help="the run id (keys scout/<run>/...)")
    p.add_argument("--robots", type=int, required=True, help="robots of the run")
    p.add_argument("--agents-per-process", type=int, default=1, help="robots per robot process (as scout run)")
    p.add_argument("--routers", type=int, default=2, help="peered routers that need a login (router-0, router-1...)")
    p.add_argument("--out", required=True, help="a new folder (made with mode 0700)")
    p.set_defaults(func=cmd_credentials)


def _add_bench(sub) -> None:
    """``scout bench``: the benchmarks."""
    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("which", choices=["visibility", "world", "robot", "phd-gap", "tracking", "estimators", "phd-floor",
                                     "shadow", "scale"], help="which benchmark (see the README's list)")
    p.add_argument("--robots", type=int, default=20, help="world, robot: robots of the mission")
    p.add_argument("--steps", type=int, default=100, help="steps measured")
    p.add_argument("--repeats", type=int, default=200, help="visibility: repeats of each field of view")
    p.add_argument("--warmup", type=int, default=20, help="robot: mission steps before measuring")
    p.add_argument("--plot", help="phd-gap: write the gap against the step to this PNG")
    p.add_argument("--seed", type=int, default=0, help="tracking, estimators, phd-floor, shadow: the mission's seed")
    p.add_argument("--skip", type=int, default=0, help="tracking, estimators, phd-floor, shadow: steps run before the figures are taken")
    p.add_argument("--sizes", default="10,20,50,100,200", help="scale: fleet sizes (comma-separated)")
    p.add_argument("--engines", default="inmemory,processes", help="scale: inmemory, processes or both")
    p.add_argument("--explored", type=float, default=0.99,
                   help="scale: the window starts at the first step with this explored fraction (or on a plateau): "
                        "the end of the exploration phase")
    p.add_argument("--window", type=int, default=30, help="scale: steps measured after exploration")
    p.add_argument("--max-steps", type=int, default=1000, help="scale: give up on a size after this many steps")
    p.add_argument("--agents-per-process", type=int, default=10, help="scale: robots per process (processes)")
    p.add_argument("--processes", type=int, default=None,
                   help="scale: this many robot processes at every size (robots per process: the size over it, "
                        "rounded up), instead of --agents-per-process")
    p.add_argument("--out", default="runs/scale", help="scale: folder for scale.csv, scale.png and the runs")
    p.add_argument("--map", default=None, help="scale: run every size on this map instead of a grown building")
    p.add_argument("--fleet", choices=["spread", "entrance"], default="spread",
                   help="scale: spread (robots over the whole building, links by radio, cells within --horizon) "
                        "or entrance (the paper mission's clump at the start, whole-map cells)")
    p.add_argument("--horizon", type=float, default=48.0, help="scale, spread fleet: the cell horizon [m]")
    p.set_defaults(func=cmd_bench)


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=f"%(asctime)s {args.command} %(name)s %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        profile_dir = os.environ.get("SCOUT_PROFILE_DIR")
        if profile_dir:  # opt-in: a cProfile dump per process, for finding where a run's time goes
            import cProfile

            prof = cProfile.Profile()
            try:
                return prof.runcall(args.func, args)
            finally:
                name = f"{args.command}-{os.getpid()}.prof"
                prof.dump_stats(os.path.join(profile_dir, name))
        return args.func(args)
    except ScoutError as e:
        print(f"scout {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
