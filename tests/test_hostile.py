"""A hostile process on a live 20-robot run's router, three ways: it changes nothing.

1. Without credentials it cannot connect.
2. With robot 3's credentials (the process of robots 0-3) it tries to speak
   as robot 7, as the world's clock, as robot 7's commands, to snoop on
   robot 7's inbox and sensor, to answer robot 7's sensor queries, and to
   declare robot 7's token and its ``exited`` token: the router
   refuses each, and nothing reaches robot 7 (a read-only identity that
   reads every key of the run sees none of it).
3. With the valid credentials of an identity that is no robot of the run
   (robot 20 of a 20-robot run, so the rules let it speak only as robot 20)
   it sends up to 10^4 random and mutated payloads (at least 10^3: it stops
   at step 9 of 14, so that the run goes on after them), well-formed messages claiming
   other senders among them, to every key it may use and to its sensor
   queryable: every process keeps running, and ``metrics.csv`` and
   ``targets.csv`` are byte-identical to the same run without it.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from deploy import scenario as scen
from deploy.run import run_mission
from protocol import codec, keys
from protocol.access import run_identities
from protocol.errors import ConfigError, ProtocolError
from protocol.io.credentials import write_credentials
from protocol.io.transport import ZenohSettings, open_session
from protocol.messages import MESSAGE_TYPES, ClockTick, MotionCommand

pytestmark = pytest.mark.process

RUN = "hostile"
ROBOTS, PER_PROCESS = 20, 4
PAYLOADS = 10_000
QUERIES = 50  # sensor queries of the identity of no robot
FLOOD_UNTIL_STEP = 9  # of the run's 14: the payloads stop by then, so the run is seen going on after them


def _scenario():
    return scen.from_dict({"mission": dict(map="paper", robots=ROBOTS, targets=10, duration_s=14.0, seed=4,
                                           agents_per_process=PER_PROCESS, neighbour_audit="full",
                                           log_every_steps=50)})


def _digest(out: Path) -> tuple[str, ...]:
    return tuple(hashlib.sha256((out / f).read_bytes()).hexdigest() for f in ("metrics.csv", "targets.csv"))


class Hostile(threading.Thread):
    """The hostile process's three tries, on the router of the run in progress."""

    def __init__(self, creds) -> None:
        super().__init__(daemon=True)
        self.creds, self.report, self.error = creds, {}, None
        self.rng = np.random.default_rng(28)

    def run(self) -> None:
        try:
            self._run()
        except BaseException as e:  # reported by the test
            self.error = e

    def _endpoint(self) -> str:
        """The run's router socket (in its private folder, named by the run): the one made after this began."""
        since, deadline = time.time() - 1.0, time.monotonic() + 300
        while time.monotonic() < deadline:
            socks = [p for p in glob.glob(os.path.join(tempfile.gettempdir(), f"scout-{RUN}-*", "router.sock"))
                     if os.path.getmtime(p) >= since]
            if socks:
                return f"unixsock-stream/{socks[0]}"
            time.sleep(0.05)
        raise AssertionError("the run's router never listened")

    def _client(self, endpoint: str, user: str | None, timeout_s: float = 15.0):
        login = {} if user is None else {"credentials_file": str(self.creds.file_of(user))}
        return open_session(ZenohSettings(mode="client", connect=(endpoint,), **login), timeout_s)

    def _run(self) -> None:
        endpoint = self._endpoint()
        try:
            with self._client(endpoint, None, timeout_s=1.0):
                self.report["no credentials"] = "connected"
        except ConfigError:
            self.report["no credentials"] = "refused"
        ticks: list[int] = []
        frames: list[tuple[str, bytes]] = []
        with self._client(endpoint, "robots-0") as as3, self._client(endpoint, "robots-20") as guest, \
                self._client(endpoint, "monitor") as observer:
            # What the router forwards on the keys forged below, as a read-only identity sees it (robot 7
            # subscribes at the same router). Only those keys: a reader too slow for the whole run's traffic
            # holds the router up (every robot publishes with congestion control BLOCK).
            seen: set[tuple[str, bytes]] = set()
            p = keys.run_prefix(RUN)
            for expr in (keys.clock_key(RUN), keys.cmd_key(RUN, 7), f"{p}/nbr/7/5/*", f"{p}/nbr/8/7/*"):
                observer.declare_subscriber(expr, lambda s: seen.add((str(s.key_expr), s.payload.to_bytes())))
            tokens_of_7: list[str] = []
            observer.liveliness().declare_subscriber(keys.alive_key(RUN, "robot", 7),
                                                     lambda s: tokens_of_7.append(str(s.kind)), history=True)
            exits: list[str] = []  # an exited token of a live robot would make the world retire it
            observer.liveliness().declare_subscriber(keys.alive_all(RUN, "exited"),
                                                     lambda s: exits.append(str(s.key_expr)), history=True)
            as3.declare_subscriber(keys.clock_key(RUN), lambda s: ticks.append(codec.peek_step(s.payload.to_bytes())))
            # Real frames to robot 0 (its own inbox: robot 3's process may read it), to mutate and replay.
            as3.declare_subscriber(keys.nbr_inbox(RUN, 0),
                                   lambda s: frames.append((str(s.key_expr), s.payload.to_bytes())))
            snooped: list[tuple[str, bytes]] = []
            as3.declare_subscriber(keys.nbr_inbox(RUN, 7), lambda s: snooped.append((str(s.key_expr),
                                                                                     s.payload.to_bytes())))
            self._wait(lambda: ticks and max(t for t in ticks if t is not None) >= 2 and len(frames) >= 10)
            ticks[:] = [t for t in ticks if t is not None]
            # 2. Robot 3's credentials, speaking for others.
            tick = ClockTick(step=max(ticks) + 1, time_s=float(max(ticks) + 1), final=True)
            command = MotionCommand(robot=7, step=max(ticks), waypoint_m=np.zeros(2))
            forged = [(keys.clock_key(RUN), codec.encode(tick)), (keys.cmd_key(RUN, 7), codec.encode(command))]
            for key, data in frames[:10]:
                kind = keys.parse_key(key).kind
                forged += [(keys.nbr_key(RUN, 7, 5, kind), data + b"5"),  # as robot 5 (marked: unique bytes)
                           (keys.nbr_key(RUN, 8, 7, kind), data + b"7")]  # as robot 7
            for key, data in forged:
                as3.put(key, data)
            token = as3.liveliness().declare_token(keys.alive_key(RUN, "robot", 7))
            exited = as3.liveliness().declare_token(keys.alive_key(RUN, "exited", 7))
            self.report["sensor of robot 7"] = len(list(as3.get(keys.sensor_key(RUN, 7), timeout=1.0)))
            # Then a queryable on robot 7's sensor key (after its own query, which it would answer itself):
            # the queries robot 7 makes in the steps that follow are routed to it only if the router lets it in.
            asked: list[str] = []
            as3.declare_queryable(keys.sensor_key(RUN, 7), lambda q: asked.append(str(q.key_expr)))
            self.report["snooped"] = [k for k, d in snooped if (k, d) not in forged]  # (its own puts come back)
            time.sleep(0.5)  # anything forwarded has reached the observer by now (its own puts went on)
            self.report["forged and forwarded"] = [k for k, d in forged if (k, d) in seen]
            self.report["forwarded at all"] = len(seen)
            self.report["tokens of robot 7"] = list(tokens_of_7)
            self.report["exited tokens"] = list(exits)
            # 3. An identity of no robot of the run: 10^4 random and mutated payloads where it may speak.
            guest_token = guest.liveliness().declare_token(keys.alive_key(RUN, "robot", 20))
            own = [keys.cmd_key(RUN, 20), keys.status_key(RUN, 20), keys.est_key(RUN, 20),
                   keys.wait_key(RUN, "robot", 20)]
            nbr = [keys.nbr_key(RUN, to, 20, kind) for to in range(ROBOTS) for kind in sorted(MESSAGE_TYPES)]
            # (No sensor answers robot 20: each query waits out its timeout, so the 50 run side by side.)
            pending = [guest.get(keys.sensor_key(RUN, 20), payload=self._payload(frames), timeout=0.5)
                       for _ in range(QUERIES)]
            queried = len(pending)
            sent = 0
            # Up to 10^4 payloads, in batches, until the run reaches step FLOOD_UNTIL_STEP: a busy machine
            # sends fewer, but every one goes to a live run, which must go on after them.
            while sent < PAYLOADS and max(t for t in ticks if t is not None) < FLOOD_UNTIL_STEP:
                for _ in range(100):
                    key = own[sent % len(own)] if sent % 5 == 0 else nbr[int(self.rng.integers(len(nbr)))]
                    guest.put(key, self._payload(frames))
                    sent += 1
                time.sleep(0.005)
            for replies in pending:
                list(replies)
            self.report["sent"], self.report["queried"] = sent, queried
            self.report["ticks after the payloads"] = []
            n = len(ticks)
            self._wait(lambda: len(ticks) > n)  # the run goes on after them (every payload went to a live run)
            self.report["ticks after the payloads"] = ticks[n:]
            self.report["sensor queries routed to it"] = list(asked)
            del token, exited, guest_token

    def _wait(self, cond, timeout_s: float = 300.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, "the run never reached step 2"
            time.sleep(0.02)

    def _payload(self, frames: list[tuple[str, bytes]]) -> bytes:
        """Random bytes, a real frame with bytes flipped, or a real message re-sent as robot 20's or another's."""
        choice = int(self.rng.integers(4))
        if choice == 0:
            return self.rng.bytes(int(self.rng.integers(0, 300)))
        data = bytearray(frames[int(self.rng.integers(len(frames)))][1])
        if choice == 1 and data:
            for _ in range(int(self.rng.integers(1, 4))):
                data[int(self.rng.integers(len(data)))] ^= int(self.rng.integers(1, 256))
            return bytes(data)
        if choice == 2:
            return bytes(data)  # a real message of another sender, on a key of robot 20
        try:
            msg = codec.decode(codec.unseal(bytes(data)))
        except ProtocolError:
            return bytes(data)
        forged = dataclasses.replace(msg, sender=int(self.rng.choice([20, 3, 7])))
        return codec.seal(codec.encode(forged))


def test_a_hostile_process_three_ways_changes_nothing_in_a_live_20_robot_run(tmp_path):
    sc = _scenario()
    clean = run_mission(sc, tmp_path / "clean", run_id=RUN)
    assert clean["failed"] is None and clean["stalled"] is None
    creds = write_credentials(tmp_path / "creds", RUN, run_identities(ROBOTS, PER_PROCESS, extra_groups=((20,),)))
    hostile = Hostile(creds)
    hostile.start()
    attacked = run_mission(sc, tmp_path / "attacked", credentials=creds)
    hostile.join(60)
    assert hostile.error is None, repr(hostile.error)
    r = hostile.report
    assert r["no credentials"] == "refused"
    assert r["sensor of robot 7"] == 0 and r["snooped"] == []
    assert r["sent"] >= 1000 and r["queried"] == QUERIES, (r["sent"], r["queried"])
    assert attacked["failed"] is None and attacked["stalled"] is None
    assert attacked["world_exit_code"] == 0 and set(attacked["robot_exit_codes"]) == {0}
    assert attacked["steps_evaluated"] == clean["steps_evaluated"] == 14
    assert _digest(tmp_path / "attacked") == _digest(tmp_path / "clean")
    # Nothing robot 3's process forged went past the router (a read-only observer of every key of the run
    # saw the run's own traffic meanwhile), and robot 7's token is the real one alone.
    assert r["forged and forwarded"] == [] and r["forwarded at all"] > 0  # (the real clock's ticks)
    assert r["tokens of robot 7"] == ["SampleKind.PUT"]
    assert r["exited tokens"] == [] and r["sensor queries routed to it"] == []
    assert r["ticks after the payloads"] and min(r["ticks after the payloads"]) < 13
    bad = attacked["faults"]["recovery"]["bad_messages"]
    assert bad > r["sent"] / 10  # the payloads reached the robots, which dropped them
    # Each bad message is dropped with a rate-limited line, not one line each.
    logs = "".join(p.read_text() for p in (tmp_path / "attacked").glob("robots-*.log"))
    assert "dropped bad message" in logs and len(logs.splitlines()) < bad / 10
