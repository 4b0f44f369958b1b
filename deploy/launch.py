"""Start and stop scout processes, and never leave one behind (a run's world and robots: :mod:`deploy.zygote`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def scout_command(*args: str) -> list[str]:
    """The command line that runs ``scout ARGS`` with this interpreter."""
    return [sys.executable, "-m", "deploy.cli", *args]


def process_name(pid: int) -> str:
    """A process's name (``comm``: ``scout-world``, ``scout-robot-3`` for a run's forked processes); "" if gone."""
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def spawn(args: Sequence[str], log_path: str | None = None, env: dict | None = None) -> subprocess.Popen:
    """Start a child in its own process group (so the whole group can be stopped)."""
    out = open(log_path, "ab") if log_path else None
    try:
        return subprocess.Popen(list(args), stdout=out or subprocess.DEVNULL, stderr=subprocess.STDOUT if out else None,
                                stdin=subprocess.DEVNULL, start_new_session=True, env=env)
    finally:
        if out:
            out.close()


def group_alive(pgid: int) -> bool:
    """Whether any live (non-zombie) process is in process group ``pgid`` (read from ``/proc``)."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path("/proc", d, "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # state ppid pgrp ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def stop(procs: Sequence[subprocess.Popen], grace_s: float = 3.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL each child's process group until all are gone (frozen ones resumed).

    A group is gone when its leader has exited and no other process of it is left (a wrapper's own child, such
    as the Rerun binary under its Python launcher, can outlive the wrapper by a moment)."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGCONT)  # a stopped process would not act on the signals below
            except ProcessLookupError:
                pass
    for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        live = [p for p in procs if p.poll() is None or group_alive(p.pid)]
        if not live:
            return
        for p in live:
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        for p in live:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        while any(group_alive(p.pid) for p in live) and time.monotonic() < deadline:
            time.sleep(0.05)


def wait_all(procs: Sequence[subprocess.Popen], timeout_s: float) -> list[int | None]:
    """Wait for every child to exit (up to ``timeout_s`` overall); their return codes (None = still running)."""
    deadline = time.monotonic() + timeout_s
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(max(0.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            codes.append(None)
    return codes


def wait_for_endpoint(proc: subprocess.Popen, endpoint: str, timeout_s: float = 30.0,
                      report=None, report_every_s: float = 10.0) -> None:
    """Block until ``proc`` listens on the unix-socket ``endpoint`` (its socket file exists).

    A busy machine can take minutes to import a process's packages: ``report(waited_s)`` is called
    every ``report_every_s`` meanwhile. RuntimeError if ``proc`` exits first or ``timeout_s`` passes.
    """
    path = endpoint.split("/", 1)[1]
    t0 = time.monotonic()
    next_report = t0 + report_every_s
    while not os.path.exists(path):
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with code {proc.returncode} before listening: {proc.args}")
        now = time.monotonic()
        if now - t0 > timeout_s:
            raise RuntimeError(f"no listener on {endpoint} after {timeout_s} s")
        if report is not None and now >= next_report:
            report(now - t0)
            next_report = now + report_every_s
        time.sleep(0.02)
