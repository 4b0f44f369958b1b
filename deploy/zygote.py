"""A run's zygote: one process that imports the world's and the robots' packages once, then forks them.

A fresh interpreter spends about 1.8 s of CPU importing numpy, scipy, zenoh,
rerun and scout before a robot does anything, and holds about 60 MB of
anonymous memory for those imports alone. The zygote pays that once per run:
it imports everything, freezes the imported objects out of the garbage
collector's reach (``gc.freeze``, so that no collection writes to their pages)
and forks each world and robot process on request. A forked child starts at
once and shares the zygote's pages until it writes to them, so a robot
process's proportional memory (PSS) holds only what it changed.

The zygote never opens a Zenoh session or a Rerun recording (a child forked
after its parent opened a session hung, docs in ``protocol.io.transport``):
each child opens its own. It is started with ``subprocess`` (spawned, never
forked itself), in a session of its own, and every child it forks starts a
session of its own too, so a process group is one process, as with
:func:`deploy.launch.spawn`. Its command line names the run's folder, and so
do its children's (they inherit it); each child's name (``comm``, what ``ps``
and ``pgrep`` show) says what it is: ``scout-world``, ``scout-robot-3``.

The wire between :class:`Zygote` and the zygote is its stdin and stdout, one
JSON object per line. In: ``{"id": N, "argv": [...], "log": PATH, "name":
NAME}``. Out: ``{"id": N, "pid": PID}`` once forked, and ``{"exit": PID,
"code": CODE}`` when a child has ended (CODE as :attr:`subprocess.Popen.returncode`:
negative for a signal). The zygote ends when its stdin closes and its
children have ended, or at once on SIGTERM or SIGINT (children go on).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

#: What the zygote imports before its first fork: everything a world or robot process needs.
PRELOAD = ("numpy", "scipy.ndimage", "scipy.sparse.csgraph", "msgpack", "zenoh", "rerun",
           "agents.io.process", "world.io.process", "deploy.cli")


def _set_name(name: str) -> None:
    """Name the calling process (``comm``, at most 15 bytes) so that ``ps`` and ``pgrep`` tell children apart."""
    try:
        with open(f"/proc/{os.getpid()}/comm", "w") as f:
            f.write(name[:15])
    except OSError:
        pass


def _child(argv: list[str], log_path: str, name: str, keep_out: Sequence[int]) -> int:
    """In a freshly forked child: become the process ``scout ARGV`` would be, run it, return its exit code."""
    os.setsid()
    _set_name(name)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD, signal.SIGPIPE):
        signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
    signal.set_wakeup_fd(-1)
    for fd in keep_out:
        os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(null, 0)  # stdin and stdout were the zygote's pipes
    os.dup2(log, 1)
    os.dup2(log, 2)
    for fd in (null, log):
        if fd > 2:
            os.close(fd)
    from deploy import cli

    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    return code if isinstance(code, int) else 0


def serve(tag: str) -> int:
    """The zygote's own loop (``python -m deploy.zygote TAG``: TAG only names the run in the command line)."""
    _preload()
    r_wake, w_wake = os.pipe()
    os.set_blocking(w_wake, False)
    signal.set_wakeup_fd(w_wake)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # only to wake the select below
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    children: set[int] = set()
    pending = b""
    stdin_open = True
    while stdin_open or children:
        readable, _, _ = select.select([0, r_wake] if stdin_open else [r_wake], [], [], 1.0)
        if r_wake in readable:
            os.read(r_wake, 4096)
        _reap(children)
        if 0 not in readable:
            continue
        chunk = os.read(0, 65536)
        if not chunk:
            stdin_open = False
            continue
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            req = json.loads(line)
            pid = _fork(req, (r_wake, w_wake))
            children.add(pid)
            _say({"id": req["id"], "pid": pid})
    return 0


def _preload() -> None:
    """Import everything of :data:`PRELOAD`, then freeze it out of the garbage collector's reach."""
    import gc
    import importlib

    for name in PRELOAD:
        importlib.import_module(name)
    gc.collect()
    gc.freeze()


def _say(obj: dict) -> None:
    """One line of the zygote's wire out (its stdout)."""
    os.write(1, (json.dumps(obj) + "\n").encode())


def _reap(children: set[int]) -> None:
    """Collect every child of ``children`` that has ended, saying its exit code."""
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            children.clear()
            break
        if pid == 0:
            break
        children.discard(pid)
        _say({"exit": pid, "code": os.waitstatus_to_exitcode(status)})


def _fork(req: dict, keep_out: Sequence[int]) -> int:
    """Fork the child that ``req`` asks for; returns its pid (in the child: runs it, then exits)."""
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            code = _child(req["argv"], req["log"], req["name"], keep_out)
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    return pid


def _running(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie (an orphan's zombie waits for whoever adopted it)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return False


class Forked:
    """A process the zygote forked, seen like a :class:`subprocess.Popen`: ``pid``, ``args``, ``returncode``,
    ``poll``, ``wait``, ``send_signal``, ``kill``, ``terminate``."""

    def __init__(self, zygote: "Zygote", pid: int, args: list[str]) -> None:
        self._zygote, self.pid, self.args = zygote, pid, args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._zygote._code_of(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._zygote._changed:
            while self.poll() is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                self._zygote._changed.wait(1.0 if left is None else min(left, 1.0))  # (an orphan's end is polled)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)


class Zygote:
    """The supervisor's side of a zygote: :meth:`spawn` forks a ``scout`` process, :meth:`close` ends the zygote.

    A daemon thread reads the zygote's replies and exit reports. If the
    zygote itself dies, a spawn raises :class:`RuntimeError`, and a child
    whose end it could not report counts as exited with code 255 once its pid
    is gone (as :mod:`multiprocessing` does).
    """

    def __init__(self, tag: str, log_path: str) -> None:
        log = open(log_path, "ab")
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "deploy.zygote", tag], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=log, start_new_session=True)
        finally:
            log.close()
        self._changed = threading.Condition()
        self._codes: dict[int, int] = {}
        self._pids: dict[int, int] = {}  # request id -> pid
        self._next_id = 0
        self._eof = False
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self._changed:
                if "exit" in msg:
                    self._codes[msg["exit"]] = msg["code"]
                else:
                    self._pids[msg["id"]] = msg["pid"]
                self._changed.notify_all()
        with self._changed:
            self._eof = True
            self._changed.notify_all()

    def _code_of(self, pid: int) -> int | None:
        with self._changed:
            if pid in self._codes:
                return self._codes[pid]
            if self._eof and not _running(pid):
                return 255
            return None

    def spawn(self, args: Sequence[str], log_path: str, name: str, timeout_s: float) -> Forked:
        """Fork ``scout ARGS`` (the arguments after ``-m deploy.cli``), its output appended to ``log_path``.

        ``name`` becomes the child's process name. RuntimeError if the
        zygote is gone or has not forked it within ``timeout_s`` (its first
        spawn waits for its imports).
        """
        with self._changed:
            rid = self._next_id
            self._next_id += 1
            try:
                self.proc.stdin.write((json.dumps({"id": rid, "argv": list(args), "log": str(log_path),
                                                   "name": name}) + "\n").encode())
                self.proc.stdin.flush()
            except (BrokenPipeError, ValueError):
                raise RuntimeError(f"the zygote is gone (exit code {self.proc.poll()})") from None
            deadline = time.monotonic() + timeout_s
            while rid not in self._pids:
                left = deadline - time.monotonic()
                if self._eof:
                    raise RuntimeError(f"the zygote exited (code {self.proc.wait()}) before forking {name}")
                if left <= 0:
                    raise RuntimeError(f"the zygote did not fork {name} within {timeout_s:.0f} s")
                self._changed.wait(min(left, 1.0))
            pid = self._pids.pop(rid)
        return Forked(self, pid, [sys.executable, "-m", "deploy.cli", *args])

    def close(self, timeout_s: float = 10.0) -> None:
        """Close the zygote's stdin (it ends once its children have) and wait; stop it if it does not."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout_s)
        if not self._reader.is_alive():
            self.proc.stdout.close()


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1] if len(sys.argv) > 1 else ""))
