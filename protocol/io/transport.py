"""Zenoh sessions for scout processes: loopback-safe configuration and an asyncio bridge.

Zenoh 1.10's Python API has no asyncio interface: subscriber callbacks run
on zenoh's Python callback threads (one per subscriber; one per query too,
which is why :meth:`Bus.replies` reads its replies from a channel instead).
:class:`Bus` copies each payload to ``bytes`` in the callback and hands it
to the event loop with ``call_soon_threadsafe``, one loop wake-up per
burst of samples, never blocking a zenoh thread.

Callbacks stay on those threads (zenoh-python's default ``indirect=True``),
not on zenoh's receiving threads (``indirect=False``): a receiving thread
that waits for the GIL while the interpreter waits on zenoh can stop all
delivery (docs/benchmarks.md, "Transport choices").

Defaults stay on this machine: explicit endpoints only, multicast
scouting off. ``open_session`` must always be used as a context manager:
a process that exits without closing a session with callback subscribers
hangs at interpreter exit.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import zenoh

from protocol.errors import ConfigError
from protocol.io.credentials import read_login

log = logging.getLogger("scout.transport")

MODES = ("peer", "client", "router")
#: The encoding of every reply :meth:`Bus.serve` sends (msgpack, :mod:`protocol.codec`). Zenoh's own
#: error replies (a query's ``Timeout``) are ``zenoh/string`` or ``zenoh/bytes``, so a reply of this
#: encoding is one a queryable of ours sent.
REPLY_ENCODING = zenoh.Encoding("application/msgpack")


@dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the Zenoh network.

    ``mode``: ``router`` (hub other processes connect to), ``client``
    (connects to a router) or ``peer``. ``listen`` / ``connect``: Zenoh
    endpoints such as ``tcp/127.0.0.1:7447`` or ``unixsock-stream//tmp/x.sock``.
    ``lease_ms``: how long a frozen peer keeps its liveliness tokens.

    Security (:mod:`protocol.access`, :mod:`protocol.io.credentials`):
    ``credentials_file`` is this process's user and password;
    ``users_file`` (the usrpwd dictionary) and ``access_file`` (the
    ``access_control`` rules) make a router check who connects and what each
    may do. Listening on anything but a unix socket needs ``users_file``:
    an open TCP port would let anyone in. ``config_file`` is a user's own
    Zenoh configuration (JSON5), the base the settings above go on top of.
    """

    mode: str = "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    lease_ms: int = 3000
    config_file: str | None = None
    credentials_file: str | None = None
    users_file: str | None = None
    access_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"must be one of {MODES}, got {self.mode!r}", "zenoh.mode")
        if self.mode == "client" and not self.connect:
            raise ConfigError("a client needs at least one connect endpoint", "zenoh.connect")
        for ep in (*self.listen, *self.connect):
            if not isinstance(ep, str) or "/" not in ep:
                raise ConfigError(f"not a Zenoh endpoint: {ep!r}", "zenoh.endpoint")
        if not (isinstance(self.lease_ms, int) and self.lease_ms >= 100):
            raise ConfigError(f"must be an integer >= 100, got {self.lease_ms!r}", "zenoh.lease_ms")
        open_eps = [ep for ep in self.listen if not ep.startswith("unixsock-stream/")]
        if open_eps and self.users_file is None:
            raise ConfigError(f"listening on {', '.join(open_eps)} needs credentials: pass the run's users file "
                              "(scout credentials), or listen on a unixsock-stream endpoint", "zenoh.listen")
        if (self.access_file is None) != (self.users_file is None):
            raise ConfigError("a users file and access rules go together: users without rules would have every "
                              "right, rules without users would name no one", "zenoh.access")
        for name in ("config_file", "credentials_file", "users_file", "access_file"):
            path = getattr(self, name)
            if path is not None and not os.path.isfile(path):
                raise ConfigError(f"no such file: {path!r}", f"zenoh.{name}")
        if self.users_file is not None and os.stat(self.users_file).st_mode & 0o077:
            raise ConfigError(f"the users file is open to others (mode {os.stat(self.users_file).st_mode & 0o777:o}): "
                              "chmod 600", "zenoh.users_file")

    def to_config(self) -> zenoh.Config:
        if self.config_file is not None:
            try:
                c = zenoh.Config.from_file(self.config_file)
            except zenoh.ZError as e:
                raise ConfigError(f"not a Zenoh configuration ({e})", self.config_file) from None
        else:
            c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        c.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        c.insert_json5("transport/link/tx/keep_alive", json.dumps(4))
        # No shared-memory transport: a chunk whose receiver is descheduled for more than ~100 ms is
        # invalidated by zenoh's SHM watchdog and the message is silently dropped (eclipse-zenoh/zenoh#2628),
        # which stalled loaded runs; it also leaves files in /dev/shm when a process is killed.
        c.insert_json5("transport/shared_memory/enabled", json.dumps(False))
        if self.credentials_file is not None:
            user, password, zid = read_login(self.credentials_file)
            c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
            c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
            if zid is not None:  # a router's fixed id: the routers that dial it know it by that (protocol.access)
                c.insert_json5("id", json.dumps(zid))
        if self.users_file is not None:
            c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(os.path.abspath(self.users_file)))
        if self.access_file is not None:
            try:
                with open(self.access_file) as f:
                    rules = json.load(f)
            except (OSError, ValueError) as e:
                raise ConfigError(f"cannot read access rules ({e})", self.access_file) from None
            c.insert_json5("access_control", json.dumps(rules))
        return c

    def as_args(self) -> list[str]:
        """Command-line arguments that recreate these settings (see ``add_zenoh_args``)."""
        args = ["--zenoh-mode", self.mode, "--lease-ms", str(self.lease_ms)]
        for ep in self.listen:
            args += ["--listen", ep]
        for ep in self.connect:
            args += ["--connect", ep]
        for flag, path in (("--zenoh-config", self.config_file), ("--credentials", self.credentials_file),
                           ("--users", self.users_file), ("--access", self.access_file)):
            if path is not None:
                args += [flag, path]
        return args


def unix_endpoint(name: str = "scout", directory: str | None = None) -> str:
    """A fresh ``unixsock-stream`` endpoint in a private temporary folder."""
    d = directory or tempfile.mkdtemp(prefix="scout-")
    return f"unixsock-stream/{os.path.join(d, name + '.sock')}"


def add_zenoh_args(parser, default_mode: str = "client") -> None:
    """Add ``--zenoh-mode``, ``--listen``, ``--connect``, ``--lease-ms`` to an argparse parser."""
    parser.add_argument("--zenoh-mode", default=default_mode, choices=MODES,
                        help="router (others connect to it), client (connects to a router) or peer")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="a Zenoh endpoint to listen on (repeatable; anything but unixsock-stream/ needs --users)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="a Zenoh endpoint to connect to, e.g. the run's router (repeatable)")
    parser.add_argument("--lease-ms", type=int, default=3000,
                        help="how long a frozen process keeps its liveliness tokens [ms]")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="your own Zenoh configuration (JSON5); scout's settings go on top")
    parser.add_argument("--credentials", default=None, metavar="FILE",
                        help="this process's user and password (a file of scout credentials, mode 0600)")
    parser.add_argument("--users", default=None, metavar="FILE",
                        help="a router's user/password dictionary (scout credentials)")
    parser.add_argument("--access", default=None, metavar="FILE", help="a router's access rules (scout credentials)")


def settings_from_args(args) -> ZenohSettings:
    return ZenohSettings(mode=args.zenoh_mode, listen=tuple(args.listen), connect=tuple(args.connect),
                         lease_ms=args.lease_ms, config_file=args.zenoh_config, credentials_file=args.credentials,
                         users_file=args.users, access_file=args.access)


@contextmanager
def open_session(settings: ZenohSettings, connect_timeout_s: float = 60.0) -> Iterator[zenoh.Session]:
    """Open a Zenoh session that is always closed, whatever happens.

    A client whose router is not listening yet retries for up to
    ``connect_timeout_s`` (processes of a run start in any order, on
    several hosts by hand, and a busy host can take many seconds to start
    a router), saying on stderr that it waits.
    """
    deadline = time.monotonic() + connect_timeout_s
    said = False
    while True:
        try:
            session = zenoh.open(settings.to_config())
            break
        except zenoh.ZError as e:
            if settings.mode != "client" or time.monotonic() >= deadline:
                raise ConfigError(f"cannot open a Zenoh session ({e})", "zenoh.connect") from None
            if not said:
                print(f"waiting up to {connect_timeout_s:.0f} s for a router at {', '.join(settings.connect)}",
                      file=sys.stderr, flush=True)
                said = True
            time.sleep(0.1)
    try:
        yield session
    finally:
        session.close()


def _post(loop: asyncio.AbstractEventLoop, fn, *args) -> None:
    """Hand work to the event loop from a zenoh thread; dropped once the loop has closed (shutdown)."""
    try:
        loop.call_soon_threadsafe(fn, *args)
    except RuntimeError:
        pass


class _Inbox:
    """Samples from zenoh threads into the event loop, one loop wake-up per burst.

    ``call_soon_threadsafe`` writes to the loop's wake-up pipe on every call;
    here only the sample that finds no drain pending schedules one, and the
    drain hands everything that arrived meanwhile to ``deliver``, in the
    loop's thread and in order of arrival. Callbacks of subscriptions that
    share an inbox run on several zenoh threads at once, so the buffer and
    the pending flag change together under a lock (without it, two pushes
    could both see the other's item and neither schedule the drain).
    """

    __slots__ = ("loop", "deliver", "buffer", "lock", "pending")

    def __init__(self, loop: asyncio.AbstractEventLoop, deliver: Callable) -> None:
        self.loop, self.deliver = loop, deliver
        self.buffer: list = []
        self.lock = threading.Lock()
        self.pending = False

    def push(self, item) -> None:
        with self.lock:
            self.buffer.append(item)
            if self.pending:
                return
            self.pending = True
        _post(self.loop, self._drain)

    def _drain(self) -> None:
        with self.lock:
            items, self.buffer = self.buffer, []
            self.pending = False
        deliver = self.deliver
        for item in items:
            deliver(item)


def _guarded(handler: Callable[[str, bytes], None]) -> Callable[[tuple[str, bytes]], None]:
    def deliver(item: tuple[str, bytes]) -> None:
        try:
            handler(*item)
        except Exception:  # a peer's message must never kill the process
            log.exception("error while handling a message on %s (ignored)", item[0])

    return deliver


async def pump(queue: asyncio.Queue, handler: Callable[[str, object], None]) -> None:
    """Hand every ``(key, item)`` of ``queue`` to ``handler``, for ever (cancel the task to stop).

    An exception in ``handler`` is logged and the pump goes on.
    """
    deliver = _guarded(handler)
    while True:
        deliver(await queue.get())


@dataclass
class Bus:
    """An asyncio view of a Zenoh session.

    Received samples arrive in ``asyncio.Queue`` objects as ``(key, payload)``
    pairs (liveliness changes as ``(key, "put" | "delete")``).
    """

    session: zenoh.Session
    loop: asyncio.AbstractEventLoop
    _keep: list = field(default_factory=list)
    _publishers: dict = field(default_factory=dict)
    _subscribers: dict = field(default_factory=dict)  # key -> [zenoh subscriber]
    _inboxes: dict = field(default_factory=dict)  # id(queue) -> _Inbox

    def subscribe(self, key: str, into: asyncio.Queue | None = None) -> asyncio.Queue:
        """Samples on ``key`` as ``(key, payload)`` in a queue: a new one, or ``into`` (from an earlier call).

        Subscriptions that share a queue share its inbox, so samples that
        arrive on one link keep their order across the subscriptions.
        """
        queue: asyncio.Queue = asyncio.Queue() if into is None else into
        inbox = self._inboxes.get(id(queue))
        if inbox is None:
            inbox = self._inboxes[id(queue)] = _Inbox(self.loop, queue.put_nowait)
        self._declare(key, inbox)
        return queue

    def subscribe_handler(self, key: str, handler: Callable[[str, bytes], None]) -> None:
        """Call ``handler(key, payload)`` in the event loop for each sample on ``key``, in order.

        No queue and no task in between (a burst of samples is handled in
        one loop callback). An exception in ``handler`` is logged, never
        raised.
        """
        self._declare(key, _Inbox(self.loop, _guarded(handler)))

    def _declare(self, key: str, inbox: _Inbox) -> None:
        push = inbox.push

        def on_sample(sample: zenoh.Sample) -> None:
            push((str(sample.key_expr), sample.payload.to_bytes()))

        sub = self.session.declare_subscriber(key, on_sample)
        self._keep.append(sub)
        self._subscribers.setdefault(key, []).append(sub)

    def unsubscribe(self, key: str) -> None:
        """Undeclare every subscription on ``key`` (samples already queued stay queued)."""
        for sub in self._subscribers.pop(key, []):
            self._keep.remove(sub)
            sub.undeclare()

    def watch_liveliness(self, key: str) -> asyncio.Queue:
        """Liveliness tokens under ``key``: present ones first (history), then changes."""
        queue: asyncio.Queue = asyncio.Queue()
        loop = self.loop

        def on_sample(sample: zenoh.Sample) -> None:
            kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
            _post(loop, queue.put_nowait, (str(sample.key_expr), kind))

        self._keep.append(self.session.liveliness().declare_subscriber(key, on_sample, history=True))
        return queue

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token that lives as long as this bus's session."""
        self._keep.append(self.session.liveliness().declare_token(key))

    def serve(self, key: str, answer: Callable[[str, bytes], tuple[bool, bytes]]) -> None:
        """Declare a queryable; ``answer(key, payload)`` runs on a zenoh thread and must not block.

        It returns ``(ok, payload)``: ``ok`` False sends an error reply.
        """

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, data = answer(str(query.key_expr), payload)
            if ok:
                query.reply(query.key_expr, data, encoding=REPLY_ENCODING)
            else:
                query.reply_err(data, encoding=REPLY_ENCODING)

        self._keep.append(self.session.declare_queryable(key, on_query))

    def put(self, key: str, payload: bytes) -> None:
        """Publish reliably: congestion control BLOCK (the default DROP loses messages)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
        pub.put(payload)

    def replies(self, key: str, payload: bytes, timeout_s: float = 5.0) -> Iterator[tuple[bool, bytes]]:
        """Query ``key``; every reply, as ``(ok, payload)``, as each comes.

        The replies are read in the loop's own thread, from zenoh's FIFO
        channel, so the loop is blocked while it waits (about 0.3 ms to a
        live world): a callback handler would start one Python thread per
        query (zenoh-python runs each callback handler on its own thread),
        which cost three times the CPU and five times the latency here. Samples
        that arrive meanwhile wait in their inboxes. The wait ends at the
        timeout, or at once when the queried process (or the router) is gone;
        a caller that stops at the first reply it can use waits no longer.

        The query goes to every queryable on ``key`` (``QueryTarget.ALL``:
        under Zenoh's default target, one that declares itself complete may
        be the only one asked) and no reply is consolidated away (Zenoh's
        default keeps one reply per key, the last to come: a rogue that
        answers after the real queryable would replace its reply). Only
        replies a :meth:`serve` answer sent come out: Zenoh's own error
        replies (the string ``Timeout``, from this session or a router on the
        way) carry another encoding and are dropped, so a query that timed out
        gives no reply, not a malformed one.
        """
        for reply in self.session.get(key, payload=payload, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                yield True, reply.ok.payload.to_bytes()
            elif str(reply.err.encoding) == str(REPLY_ENCODING):
                yield False, reply.err.payload.to_bytes()
