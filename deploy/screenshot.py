#!/usr/bin/env python3
"""Check the recording the way a user sees it: run a short mission, open the viewer on it, save a screenshot.

Usage::

    python3 deploy/screenshot.py                      # writes docs/viewer.png
    python3 deploy/screenshot.py --rrd runs/x/recording.rrd --png /tmp/view.png

It runs ``scout run`` (a short mission, by default 8 robots for 150 simulated
seconds on the paper's map) into a temporary folder, starts a virtual display
(Xvfb), opens the venv's Rerun viewer on the mission's ``recording.rrd``
(with the recording's own blueprint, as a user opening the file gets it) and
lets the viewer save its own screenshot (``rerun --screenshot-to``, the
viewer's last frame once the recording is loaded; the blueprint follows the
newest data, so the picture is the end of the mission). The recording's size
is printed.

It needs, besides the project's venv (``python3 deploy/dev.py setup`` makes
it; it holds the pinned ``rerun-sdk`` and its viewer, ``.venv/bin/rerun``):

- Linux with ``Xvfb`` (Debian: ``apt-get install xvfb``);
- a Vulkan driver: without a GPU, Mesa's software one (Debian:
  ``apt-get install mesa-vulkan-drivers``; the viewer warns that it is a
  software rasteriser, and a 1600x1000 frame takes it some seconds).

The virtual screen is wider than twice the viewer's window: Xvfb's pointer
rests at the screen's centre, which then lies outside the window, so no
hover tooltip covers the picture. The viewer's configuration and data go to
a temporary folder (its analytics off), and every process it starts (the
mission, Xvfb, the viewer) is stopped by its own id when done.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV_BIN = ROOT / ".venv" / "bin"
WINDOW = (1280, 800)  # the viewer's window [logical points]
SCREEN = (7200, 2400)  # the virtual screen [pixels]: its centre is off the window, even at 2 pixels per point


def run_mission(out: Path, robots: int, duration_s: float, seed: int) -> Path:
    """A short mission into ``out``; its merged recording."""
    cmd = [str(VENV_BIN / "python"), "-m", "deploy.cli", "run", "--robots", str(robots), "--duration",
           str(duration_s), "--seed", str(seed), "--out", str(out), "--force"]
    print("screenshot: " + " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    rrd = out / "recording.rrd"
    if not rrd.exists():
        sys.exit(f"screenshot: the mission wrote no recording ({out / 'summary.json'})")
    return rrd


def start_xvfb() -> tuple[subprocess.Popen, str]:
    """A virtual display of :data:`SCREEN` (Xvfb picks a free display number); the process and ``DISPLAY``."""
    if shutil.which("Xvfb") is None:
        sys.exit("screenshot: Xvfb is not installed (Debian: apt-get install xvfb mesa-vulkan-drivers)")
    read, write = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", f"{SCREEN[0]}x{SCREEN[1]}x24",
                             "-nolisten", "tcp"], pass_fds=(write,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(write)
    with os.fdopen(read) as f:
        number = f.readline().strip()
    if not number:
        stop(xvfb)
        sys.exit("screenshot: Xvfb did not start")
    return xvfb, f":{number}"


def stop(proc: subprocess.Popen) -> None:
    """Stop ``proc`` and its process group (the ``rerun`` command is a Python wrapper around the binary)."""
    if proc.poll() is not None:
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(5.0)
            return
        except subprocess.TimeoutExpired:
            continue


def screenshot(rrd: Path, png: Path, display: str, home: Path, timeout_s: float) -> None:
    """Open the viewer on ``rrd`` on ``display`` and let it save its screenshot to ``png``."""
    env = dict(os.environ, DISPLAY=display, XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data"),
               XDG_CACHE_HOME=str(home / "cache"))
    rerun = str(VENV_BIN / "rerun")
    subprocess.run([rerun, "analytics", "disable"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    log = home / "viewer.log"
    with open(log, "wb") as out:
        viewer = subprocess.Popen([rerun, "--bind", "127.0.0.1", "--port", "auto", "--screenshot-to", str(png),
                                   "--window-size", f"{WINDOW[0]}x{WINDOW[1]}", str(rrd)],
                                  env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            viewer.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pass
        finally:
            stop(viewer)
    if not png.exists():
        tail = log.read_text(errors="replace").splitlines()[-5:]
        sys.exit("screenshot: the viewer saved no screenshot:\n  " + "\n  ".join(tail))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--png", default=str(ROOT / "docs" / "viewer.png"), help="where the screenshot goes")
    p.add_argument("--rrd", default=None, help="screenshot this recording instead of running a mission")
    p.add_argument("--robots", type=int, default=8, help="robots of the mission")
    p.add_argument("--duration", type=float, default=150.0, help="simulated seconds of the mission")
    p.add_argument("--seed", type=int, default=1, help="the mission's seed")
    p.add_argument("--keep", default=None, metavar="DIR", help="keep the mission's outputs in DIR")
    p.add_argument("--timeout", type=float, default=300.0, help="give the viewer this long [s]")
    args = p.parse_args(argv)
    if not (VENV_BIN / "rerun").exists():
        sys.exit(f"screenshot: no viewer at {VENV_BIN / 'rerun'} (python3 deploy/dev.py setup makes the venv)")
    with tempfile.TemporaryDirectory(prefix="scout-screenshot-") as tmp:
        home = Path(tmp)
        if args.rrd:
            rrd = Path(args.rrd)
        else:
            rrd = run_mission(Path(args.keep) if args.keep else home / "run", args.robots, args.duration, args.seed)
        print(f"screenshot: {rrd} holds {rrd.stat().st_size / 1e6:.2f} MB", flush=True)
        xvfb, display = start_xvfb()
        try:
            t0 = time.monotonic()
            screenshot(rrd, Path(args.png), display, home, args.timeout)
        finally:
            stop(xvfb)
    print(f"screenshot: {args.png} ({time.monotonic() - t0:.0f} s in the viewer)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
