"""The ``scout`` command line.

Subcommands:

- ``scout world``: the world process (ground truth, sensor readings, clock).
- ``scout fake-robot``: one scripted robot process (for testing the world).
- ``scout fleet``: spawn N scripted robot processes and wait for them.
- ``scout demo``: the main job until the robots exist: world + scripted fleet
  as separate processes over Zenoh on this machine, with a progress line.
- ``scout router``: a plain Zenoh router (for multi-host set-ups).
- ``scout bench visibility|world``: benchmarks that print figures.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from protocol.errors import ScoutError
from protocol.transport import ZenohSettings, add_zenoh_args, settings_from_args

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _world_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default="run0", help="run id (keys are scout/<run>/...)")
    p.add_argument("--map", default="paper", help="paper | procedural:SEED | FILE.yaml (ROS map)")
    p.add_argument("--resolution", type=float, default=1.0, help="cell size of built-in maps [m]")
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--targets", type=int, default=20)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clutter-rate", type=float, default=None, help="expected false alarms per scan")
    p.add_argument("--start-timeout", type=float, default=60.0, help="wait this long for robots [s]")
    p.add_argument("--step-timeout", type=float, default=10.0, help="wait this long for a silent robot [s]")


def build_world(args):
    """The pure World a ``scout world`` invocation simulates (also used by tests)."""
    from dataclasses import replace

    from deploy.maps import fleet_starts, load_map
    from world.sim import World, WorldConfig
    from world.targets import TargetModel

    grid = load_map(args.map, args.resolution)
    cfg = WorldConfig(targets=TargetModel(count=args.targets))
    if args.clutter_rate is not None:
        cfg = replace(cfg, sensor=replace(cfg.sensor, clutter_rate=args.clutter_rate))
    return World(grid, fleet_starts(grid, args.robots), cfg, seed=args.seed)


def cmd_world(args) -> int:
    from world.process import WorldRunSettings, run_world

    world = build_world(args)
    run = WorldRunSettings(run_id=args.run, steps=args.steps, expected_robots=args.robots,
                           start_timeout_s=args.start_timeout, step_timeout_s=args.step_timeout)
    stats = asyncio.run(run_world(world, run, settings_from_args(args)))
    rate = stats.steps_done / stats.wall_s if stats.wall_s > 0 else float("nan")
    print(f"world: {stats.steps_done} steps in {stats.wall_s:.2f} s ({rate:.1f} steps/s), "
          f"explored {world.explored_fraction():.3f}, bad messages {stats.bad_messages}", flush=True)
    return 0


def cmd_fake_robot(args) -> int:
    from world.scripted_fleet import run_fake_robot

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

    from protocol.transport import open_session

    settings = ZenohSettings(mode="router", listen=tuple(args.listen or [DEFAULT_ENDPOINT]), connect=tuple(args.connect))
    stop_event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop_event.set())
    with open_session(settings):
        print(f"router listening on {', '.join(settings.listen)}", flush=True)
        try:
            stop_event.wait()
        except KeyboardInterrupt:
            pass
    return 0


def cmd_demo(args) -> int:
    from deploy.demo import run_demo

    return run_demo(args)


def cmd_bench(args) -> int:
    from deploy import bench

    return bench.main(args)


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scout", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("world", help="run the world process")
    _world_parser(p)
    add_zenoh_args(p, default_mode="router")
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("fake-robot", help="run one scripted robot")
    p.add_argument("--run", default="run0")
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--record", default=None, help="write readings and commands to this file")
    add_zenoh_args(p)
    p.set_defaults(func=cmd_fake_robot)

    p = sub.add_parser("fleet", help="spawn N scripted robot processes")
    p.add_argument("--run", default="run0")
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--timeout", type=float, default=3600.0)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_fleet)

    p = sub.add_parser("demo", help="world + scripted fleet as separate processes (main job for now)")
    _world_parser(p)
    p.add_argument("--out", default=None, help="folder for process logs (default: a temp folder)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("router", help="a plain Zenoh router")
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    p.add_argument("which", choices=["visibility", "world", "robot"])
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=200)
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=f"%(asctime)s {args.command} %(name)s %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        return args.func(args)
    except ScoutError as e:
        print(f"scout {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
