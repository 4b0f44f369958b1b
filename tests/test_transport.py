"""The asyncio bridge of protocol.io.transport, without a Zenoh network."""

from __future__ import annotations

import asyncio
import sys
import threading

from protocol.io.transport import _Inbox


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
