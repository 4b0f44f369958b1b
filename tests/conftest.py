"""Shared fixtures: real scout processes on a private unix socket, always torn down."""

from __future__ import annotations

import sys

_NUMPY_BEFORE_SCOUT = "numpy" in sys.modules  # (protocol/__init__.py must come first; checked by a test)

import protocol  # noqa: E402,F401  (first: it holds numpy's SIMD dispatch below AVX-512)
import subprocess  # noqa: E402
from pathlib import Path

import pytest

from deploy.launch import scout_command, spawn, stop, wait_for_endpoint
from protocol.io.transport import ZenohSettings, unix_endpoint


class Procs:
    """Starts scout subprocesses that share one Zenoh router endpoint."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.endpoint = unix_endpoint("router", str(tmp))
        self.router = ZenohSettings(mode="router", listen=(self.endpoint,))
        self.client = ZenohSettings(mode="client", connect=(self.endpoint,))
        self.started: list[subprocess.Popen] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        p = spawn(scout_command(*args), str(self.tmp / f"{name}.log"))
        self.started.append(p)
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def wait_for_endpoint(self, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
        wait_for_endpoint(proc, self.endpoint, timeout_s)


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    stop(p.started, grace_s=2.0)


def pytest_collection_modifyitems(config, items):
    """Tests that start real processes (the slowest, 5-50 s each) go first: with the workers of
    pytest-xdist they are spread while the quick ones are still to come, and the quick ones fill the
    end of the suite, so no worker is left with a long test while the other idles."""
    items.sort(key=lambda item: item.get_closest_marker("process") is None)
