"""The asyncio bridge of protocol.io.transport (without a Zenoh network), and its queries over one."""

from __future__ import annotations

import asyncio
import sys
import threading
import time

import pytest

from protocol import codec
from protocol.messages import ErrorReply
from protocol.io.transport import Bus, ZenohSettings, _Inbox, open_session, unix_endpoint


def test_inbox_delivers_every_sample_pushed_from_several_threads_at_once_in_order():
    """Zenoh runs one subscriber's callbacks on several threads: no sample may be stranded or reordered.

    Rounds of simultaneous pushes into an idle inbox (no drain pending) are
    where two pushes could each see the other's sample and both leave the
    drain to the other: a stranded sample makes the wait time out.
    """
    threads, rounds = 4, 3000

    async def main() -> list:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue()
        inbox = _Inbox(loop, queue.put_nowait)
        go = threading.Barrier(threads)
        consumed = [threading.Event() for _ in range(rounds)]

        def producer(t: int) -> None:
            for r in range(rounds):
                go.wait()
                inbox.push((t, r))
                if not consumed[r].wait(10.0):
                    return

        workers = [threading.Thread(target=producer, args=(t,), daemon=True) for t in range(threads)]
        for w in workers:
            w.start()
        got = []
        try:
            for r in range(rounds):
                for _ in range(threads):
                    got.append(await asyncio.wait_for(queue.get(), 2.0))
                consumed[r].set()
        finally:
            for e in consumed:
                e.set()
        return got

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: races show up
    try:
        got = asyncio.run(main())
    finally:
        sys.setswitchinterval(old)
    assert sorted(got) == sorted((t, r) for t in range(threads) for r in range(rounds))
    for t in range(threads):
        assert [r for tt, r in got if tt == t] == list(range(rounds))  # each thread's order is kept


def test_a_handler_that_raises_is_logged_and_the_next_samples_still_arrive(caplog):
    from protocol.io.transport import _guarded

    seen = []

    def handler(key: str, data: bytes) -> None:
        if data == b"bad":
            raise ValueError("boom")
        seen.append((key, data))

    async def main() -> None:
        inbox = _Inbox(asyncio.get_running_loop(), _guarded(handler))
        for item in [("k/1", b"a"), ("k/2", b"bad"), ("k/3", b"c")]:
            inbox.push(item)
        await asyncio.sleep(0.05)

    asyncio.run(main())
    assert seen == [("k/1", b"a"), ("k/3", b"c")]
    assert "k/2" in caplog.text and "boom" in caplog.text


@pytest.mark.process
def test_a_query_that_times_out_returns_no_reply_and_a_rejection_returns_the_error(tmp_path):
    """Zenoh answers a timed-out query with its own error reply ``Timeout``: that is not a malformed reply.

    Under load the world answers a sensor query after the robot's query slice
    ran out; the robot must see "no answer yet" and ask again, not log a bad
    reply (``b"Timeout"`` is not msgpack).
    """
    endpoint = unix_endpoint("router", str(tmp_path))
    rejection = codec.encode(ErrorReply(reason="no such robot"))

    def answer(key: str, _payload: bytes) -> tuple[bool, bytes]:
        if key.endswith("slow"):
            time.sleep(0.6)  # past the query's timeout: the late reply goes nowhere
            return True, b"late"
        return False, rejection

    async def main() -> tuple[list, list]:
        with open_session(ZenohSettings(mode="router", listen=(endpoint,))) as server, \
                open_session(ZenohSettings(mode="client", connect=(endpoint,))) as client:
            Bus(server, asyncio.get_running_loop()).serve("t/*", answer)
            bus = Bus(client, asyncio.get_running_loop())
            deadline = time.monotonic() + 10.0
            rejected = list(bus.replies("t/reject", b"", 5.0))
            while not rejected and time.monotonic() < deadline:  # until the queryable is known here
                rejected = list(bus.replies("t/reject", b"", 5.0))
            return list(bus.replies("t/slow", b"", 0.2)), rejected

    slow, rejected = asyncio.run(main())
    assert slow == []
    assert rejected == [(False, rejection)]
    assert codec.decode(rejected[0][1], ErrorReply).reason == "no such robot"
