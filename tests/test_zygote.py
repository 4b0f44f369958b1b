"""The run's zygote (deploy.zygote): forked processes behave as spawned ones do, seen from the supervisor."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from deploy.launch import process_name, stop
from deploy.zygote import Zygote


def _wait_for(predicate, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


@pytest.fixture
def zygote(tmp_path):
    z = Zygote(str(tmp_path), str(tmp_path / "zygote.log"))
    yield z
    z.close()


def test_a_forked_router_is_named_in_its_own_session_and_killed_like_a_spawned_process(zygote, tmp_path):
    sock = tmp_path / "r.sock"
    router = zygote.spawn(["router", "--listen", f"unixsock-stream/{sock}"], tmp_path / "router.log",
                          "scout-router", 120.0)
    try:
        _wait_for(lambda: "router listening" in (tmp_path / "router.log").read_text(errors="replace")
                  if (tmp_path / "router.log").exists() else False)
        assert process_name(router.pid) == "scout-router"
        assert os.getpgid(router.pid) == router.pid  # its own process group, as spawn's start_new_session
        with open(f"/proc/{router.pid}/cmdline", "rb") as f:
            assert str(tmp_path).encode() in f.read()  # every process of a run names the run's folder
        assert router.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            router.wait(0.2)
        router.send_signal(signal.SIGSTOP)
        stop([router], grace_s=2.0)  # resumed, then SIGINT: the router leaves cleanly
        assert router.returncode == 0
    finally:
        router.kill()


def test_exit_codes_are_those_of_the_command_and_of_the_signal(zygote, tmp_path):
    bad = zygote.spawn(["no-such-command"], tmp_path / "bad.log", "scout-bad", 120.0)
    assert bad.wait(60) == 2  # argparse's error
    assert "invalid choice" in (tmp_path / "bad.log").read_text()
    sock = tmp_path / "k.sock"
    victim = zygote.spawn(["router", "--listen", f"unixsock-stream/{sock}"], tmp_path / "k.log", "scout-k", 120.0)
    _wait_for(lambda: process_name(victim.pid) == "scout-k")
    victim.kill()
    assert victim.wait(60) == -signal.SIGKILL
    assert victim.poll() == -signal.SIGKILL


def test_a_dead_zygote_is_an_error_and_its_orphans_count_as_ended(tmp_path):
    z = Zygote(str(tmp_path), str(tmp_path / "zygote.log"))
    sock = tmp_path / "o.sock"
    child = z.spawn(["router", "--listen", f"unixsock-stream/{sock}"], tmp_path / "o.log", "scout-orphan", 120.0)
    try:
        z.proc.kill()
        z.proc.wait()
        with pytest.raises(RuntimeError, match="zygote"):
            z.spawn(["router"], tmp_path / "x.log", "scout-x", 5.0)
        assert child.poll() is None  # the orphan still runs: nobody can know its code yet
        os.kill(child.pid, signal.SIGKILL)
        _wait_for(lambda: child.poll() is not None)
        assert child.returncode == 255  # gone, with no zygote left to report how
    finally:
        try:
            os.kill(child.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        z.close()


def test_the_zygote_ends_once_its_input_closes_and_its_children_have_ended(zygote, tmp_path):
    done = zygote.spawn(["--help"], tmp_path / "help.log", "scout-help", 120.0)
    assert done.wait(60) == 0
    assert "usage: scout" in (tmp_path / "help.log").read_text()
    zygote.close()
    assert zygote.proc.returncode == 0
