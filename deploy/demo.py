"""``scout demo``: the world and a scripted fleet as separate processes, watched live.

It exercises the world process alone, without the robots' filter: it starts the
world process (a Zenoh router on a private unix socket) and one process
per scripted robot, follows the ground truth the world publishes, prints a
progress line, and stops every process it started, whatever happens.
"""

from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import time

from deploy.launch import scout_command, spawn, stop, wait_for_endpoint
from protocol import codec, keys
from protocol.errors import ProtocolError
from protocol.messages import GroundTruth
from protocol.io.transport import Bus, ZenohSettings, open_session, unix_endpoint


def _world_args(args) -> list[str]:
    out = ["--run", args.run, "--map", args.map, "--resolution", str(args.resolution), "--robots", str(args.robots),
           "--targets", str(args.targets), "--steps", str(args.steps), "--seed", str(args.seed)]
    if args.clutter_rate is not None:
        out += ["--clutter-rate", str(args.clutter_rate)]
    return out


async def _follow(run_id: str, settings: ZenohSettings, steps: int, world_proc) -> GroundTruth | None:
    last = None
    tty = sys.stdout.isatty()
    with open_session(settings) as session:
        bus = Bus(session, asyncio.get_running_loop())
        truth = bus.subscribe(keys.truth_key(run_id))
        t0 = time.monotonic()
        while world_proc.poll() is None:
            try:
                _k, data = await asyncio.wait_for(truth.get(), 0.5)
            except TimeoutError:
                continue
            try:
                last = codec.decode(data, GroundTruth)
            except ProtocolError as e:
                print(f"\nbad ground truth message: {e}", file=sys.stderr)
                continue
            rate = last.step / max(time.monotonic() - t0, 1e-9)
            line = (f"step {last.step:5d}/{steps}  sim {last.time_s:7.1f} s  {rate:6.1f} steps/s  "
                    f"robots {len(last.robot_ids):3d}  targets {len(last.target_ids):3d}  "
                    f"explored {last.explored_fraction:6.1%}")
            if tty:
                print("\r" + line, end="", flush=True)
            elif last.step % max(1, steps // 10) == 0:
                print(line, flush=True)
    if tty:
        print()
    return last


def run_demo(args) -> int:
    out = args.out or tempfile.mkdtemp(prefix="scout-demo-")
    os.makedirs(out, exist_ok=True)
    endpoint = unix_endpoint("world", out)
    world_z = ZenohSettings(mode="router", listen=(endpoint,)).as_args()
    client_z = ZenohSettings(mode="client", connect=(endpoint,))
    print(f"scout demo: world + {args.robots} scripted robots as separate processes, "
          f"map {args.map}, {args.steps} steps, seed {args.seed}; logs in {out}", flush=True)
    world = spawn(scout_command("world", *_world_args(args), *world_z), os.path.join(out, "world.log"))
    procs = [world]
    try:
        try:
            wait_for_endpoint(world, endpoint)
        except RuntimeError as e:
            print(f"the world process failed ({e}), see {out}/world.log", file=sys.stderr)
            return 1
        for i in range(args.robots):
            procs.append(spawn(scout_command("fake-robot", "--run", args.run, "--id", str(i), *client_z.as_args()),
                               os.path.join(out, f"robot-{i}.log")))
        t0 = time.monotonic()
        last = asyncio.run(_follow(args.run, client_z, args.steps, world))
        wall = time.monotonic() - t0
        code = world.wait()
    except KeyboardInterrupt:
        print("\ninterrupted: stopping every process", file=sys.stderr)
        return 130
    finally:
        stop(procs)
    with open(os.path.join(out, "world.log"), encoding="utf-8", errors="replace") as f:
        summary = [line.strip() for line in f if line.startswith("world:")]
    print(summary[-1] if summary else f"world exited with code {code}")
    if last is not None:
        print(f"done: {last.step} steps in {wall:.1f} s wall, explored {last.explored_fraction:.1%} "
              f"of the reachable free space; logs in {out}")
    return 0 if code == 0 else 1
