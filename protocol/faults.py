"""Fault injection: what may go wrong in a run, parsed from ``--fault`` options and the ``[faults]`` table.

Pure: specifications and seeded decisions, no I/O. The supervisor carries
out the process faults (``kill``, ``kill-random``, ``freeze``); each robot
process applies the message faults to the neighbour messages it sends
(:class:`MessageFaults`), and the recovery in the robot shell (``Resend``,
checksums) must make them change only the wall time, never the results.

Specifications (repeatable)::

    kill:ROBOT@STEP            SIGKILL the process of ROBOT at a random moment inside STEP
    kill-random:FRACTION       kill that share of the robots, each at a random step and moment
    freeze:ROBOT@STEP:SECONDS  SIGSTOP the process of ROBOT inside STEP, SIGCONT after SECONDS
    drop:P                     drop each neighbour message with probability P
    delay:MAX_MS               delay each neighbour message by a uniform 0..MAX_MS milliseconds
    duplicate:P                send each neighbour message twice with probability P
    corrupt:P                  flip one byte of each neighbour message with probability P
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from protocol.errors import ConfigError

_KILL = re.compile(r"kill:(\d+)@(\d+)")
_FREEZE = re.compile(r"freeze:(\d+)@(\d+):(\d+(?:\.\d*)?)")
_RATE = re.compile(r"(kill-random|drop|duplicate|corrupt|delay):(\d+(?:\.\d*)?(?:[eE]-?\d+)?)")


@dataclass(frozen=True)
class FaultPlan:
    """Every fault of a run. ``specs`` are the texts it was parsed from (echoed in the results)."""

    specs: tuple[str, ...] = ()
    kills: tuple[tuple[int, int], ...] = ()  # (robot, step)
    kill_random: float = 0.0  # share of the robots
    freezes: tuple[tuple[int, int, float], ...] = ()  # (robot, step, seconds)
    drop: float = 0.0
    delay_ms: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0

    @property
    def messages(self) -> "MessageFaults":
        return MessageFaults(self.drop, self.delay_ms, self.duplicate, self.corrupt)

    def process_faults(self, robots: int, steps: int, seed: int) -> list[tuple[str, int, int, float]]:
        """``(kind, robot, step, seconds)`` for every kill and freeze, ``kill-random`` drawn with ``seed``.

        Kills of robots that do not exist are refused (:class:`ConfigError`).
        """
        out = [("kill", r, s, 0.0) for r, s in self.kills] + [("freeze", r, s, d) for r, s, d in self.freezes]
        for kind, r, s, _ in out:
            if r >= robots:
                raise ConfigError(f"{kind} of robot {r}, but the run has robots 0..{robots - 1}", "faults")
            if s >= steps:
                raise ConfigError(f"{kind} at step {s}, but the run has steps 0..{steps - 1}", "faults")
        if self.kill_random > 0:
            rng = np.random.default_rng([seed, 0x6B1])
            n = int(round(self.kill_random * robots))
            victims = sorted(rng.choice(robots, size=n, replace=False).tolist())
            at = rng.integers(1, max(2, steps), size=n).tolist()
            out += [("kill", r, min(s, steps - 1), 0.0) for r, s in zip(victims, at)]
        return sorted(out, key=lambda f: (f[2], f[1], f[0]))


def parse(specs: list[str] | tuple[str, ...]) -> FaultPlan:
    """A :class:`FaultPlan` from specification strings; one :class:`ConfigError` naming a bad one."""
    kills, freezes, rates = [], [], {}
    for spec in specs:
        if not isinstance(spec, str):
            raise ConfigError(f"a fault is a string such as 'kill:3@100', got {spec!r}", "faults")
        text = spec.strip()
        if m := _KILL.fullmatch(text):
            kills.append((int(m[1]), int(m[2])))
        elif m := _FREEZE.fullmatch(text):
            freezes.append((int(m[1]), int(m[2]), float(m[3])))
        elif m := _RATE.fullmatch(text):
            kind, v = m[1], float(m[2])
            if kind != "delay" and not 0.0 <= v <= 1.0:
                raise ConfigError(f"{text!r}: the value must be in [0, 1]", "faults")
            if kind in rates:
                raise ConfigError(f"{text!r}: {kind} is given twice", "faults")
            rates[kind] = v
        else:
            raise ConfigError(f"unknown fault {text!r} (kill:ROBOT@STEP, kill-random:FRACTION, "
                              "freeze:ROBOT@STEP:SECONDS, drop:P, delay:MAX_MS, duplicate:P, corrupt:P)", "faults")
    return FaultPlan(specs=tuple(s.strip() for s in specs), kills=tuple(kills), freezes=tuple(freezes),
                     kill_random=rates.get("kill-random", 0.0), drop=rates.get("drop", 0.0),
                     delay_ms=rates.get("delay", 0.0), duplicate=rates.get("duplicate", 0.0),
                     corrupt=rates.get("corrupt", 0.0))


@dataclass
class MessageFaults:
    """Seeded decisions about one robot's outgoing neighbour messages, with counts of what was done."""

    drop: float = 0.0
    delay_ms: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(("dropped", "delayed", "duplicated",
                                                                          "corrupted"), 0))

    @property
    def active(self) -> bool:
        return bool(self.drop or self.delay_ms or self.duplicate or self.corrupt)

    def seeded(self, seed: int, robot: int) -> "MessageFaults":
        """A fresh copy (zero counts) drawing from robot ``robot``'s own generator."""
        copy = MessageFaults(self.drop, self.delay_ms, self.duplicate, self.corrupt)
        copy._rng = np.random.default_rng([seed, robot, 0xFA17])
        return copy

    def apply(self, data: bytes) -> list[tuple[float, bytes]]:
        """What to send instead of ``data``: ``(delay [s], bytes)`` copies (none when dropped)."""
        rng = self._rng
        if self.drop and rng.random() < self.drop:
            self.counts["dropped"] += 1
            return []
        copies = 2 if self.duplicate and rng.random() < self.duplicate else 1
        if copies == 2:
            self.counts["duplicated"] += 1
        out = []
        for _ in range(copies):
            payload = data
            if self.corrupt and rng.random() < self.corrupt and data:
                b = bytearray(data)
                b[int(rng.integers(len(b)))] ^= 1 + int(rng.integers(255))
                payload = bytes(b)
                self.counts["corrupted"] += 1
            delay_s = float(rng.uniform(0.0, self.delay_ms)) / 1000.0 if self.delay_ms else 0.0
            if delay_s:
                self.counts["delayed"] += 1
            out.append((delay_s, payload))
        return out
