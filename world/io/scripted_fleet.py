"""A scripted fleet: fake robots on fixed paths, to exercise the world without the real robot.

Each fake robot is its own process (``scout fake-robot``): it declares its
liveliness token, waits for each clock tick, queries its sensor reading,
and commands the next waypoint of a fixed back-and-forth path (from its
start, ``leg_m`` metres along a heading set by its id, and back). It can
record every reading and command to a file, so tests can replay the
commands into the pure world and compare readings.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass

import msgpack
import numpy as np

from protocol import codec, keys
from protocol.io import lockstep
from protocol.messages import MotionCommand, SensorReading
from protocol.io.transport import Bus, ZenohSettings, open_session

log = logging.getLogger("scout.fleet")


@dataclass(frozen=True)
class FixedPath:
    """Back and forth between the start and a point ``leg_m`` away on heading ``heading_rad``."""

    leg_m: float = 20.0
    heading_rad: float = math.pi / 2

    @classmethod
    def for_robot(cls, robot: int, leg_m: float = 20.0) -> "FixedPath":
        # Fan the fleet out over headings in (0, pi): "up" from the bottom of the map.
        return cls(leg_m=leg_m, heading_rad=math.pi * (0.5 + 0.45 * math.sin(1.7 * robot + 0.3)))

    def waypoint(self, start_m: np.ndarray, step: int, period_steps: int = 40) -> np.ndarray:
        outward = (step // period_steps) % 2 == 0
        far = start_m + self.leg_m * np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])
        return far if outward else start_m.copy()


async def run_fake_robot(run_id: str, robot: int, zenoh_settings: ZenohSettings,
                         record_path: str | None = None) -> int:
    """Run one fake robot until the world's final tick or the world's death; returns steps done."""
    path = FixedPath.for_robot(robot)
    record = open(record_path, "wb") if record_path else None
    steps = 0
    try:
        with open_session(zenoh_settings) as session:
            bus = Bus(session, asyncio.get_running_loop())
            clock = lockstep.Clock(bus, run_id, f"robot {robot}")  # before the token: no tick is missed
            bus.declare_token(keys.alive_key(run_id, "robot", robot))
            start: np.ndarray | None = None
            async for tick in clock:
                reading, reading_bytes, refused = await lockstep.query_reading(bus, run_id, robot, tick.step, clock)
                if reading is None:
                    log.warning("robot %d: no reading for step %d (%s): stopping", robot, tick.step, refused)
                    break
                if start is None:
                    start = np.array(reading.pose_m)
                cmd = MotionCommand(step=tick.step, robot=robot, waypoint_m=path.waypoint(start, tick.step),
                                    attempt=reading.attempt)
                cmd_bytes = codec.encode(cmd)
                bus.put(keys.cmd_key(run_id, robot), cmd_bytes)
                clock.finish(tick.step, reading.attempt)
                steps += 1
                if record:
                    record.write(msgpack.packb([reading_bytes, cmd_bytes]))
    finally:
        if record:
            record.close()
    return steps


def read_record(path: str) -> list[tuple[SensorReading, MotionCommand]]:
    """The (reading, command) pairs a fake robot recorded, in step order."""
    out = []
    with open(path, "rb") as f:
        for reading_b, cmd_b in msgpack.Unpacker(f, raw=False):
            out.append((codec.decode(reading_b, SensorReading), codec.decode(cmd_b, MotionCommand)))
    return out
