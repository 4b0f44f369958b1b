"""Helpers of the tests: find, watch and stop the processes of a run (by its output folder), and
plain reference versions of quantities the PHD tests need."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def measurement_support(model, fov_cells, z) -> np.ndarray:
    """Cells of ``fov_cells`` within the PHD's gate of a measurement ``z`` (2,) or of any of ``Z`` (M, 2)."""
    fov = np.asarray(fov_cells, dtype=np.int64).reshape(-1)
    Z = np.asarray(z, dtype=float).reshape(-1, 2)
    keep = [c for c in fov.tolist()
            if any(np.hypot(*(zz - model.geometry.cell_to_world(model.geometry.unflat(np.array([c])))[0]))
                   <= model.gate_radius_m for zz in Z)]
    return np.array(keep, dtype=np.int64)


def fov_free_area_m2(model, free_mask, fov_cells) -> float:
    """Area [m^2] of the free cells of a field of view (the clutter's support)."""
    free = np.asarray(free_mask, dtype=bool).reshape(-1)
    return float(sum(bool(free[c]) for c in np.asarray(fov_cells, dtype=np.int64).tolist())) * model.cell_area_m2


def run_processes(text: str) -> dict[int, str]:
    """Live processes whose command line contains ``text`` (every child of a run names its folder): pid -> line."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = next((ln for ln in (entry / "status").read_text().splitlines() if ln.startswith("State:")), "")
        except OSError:
            continue
        if text in cmdline and "zombie" not in state:
            found[int(entry.name)] = cmdline
    return found


def processes_mentioning(text: str) -> list[int]:
    return sorted(run_processes(text))


def pids_of_role(out: Path, role: str) -> list[int]:
    """Pids of the run's ``scout <role>`` processes (role: world, robot)."""
    return [pid for pid, line in run_processes(str(out)).items() if f" deploy.cli {role} " in line]


def start_cli_run(out: Path, *extra: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "deploy.cli", "run", "--map", "procedural:3", "--robots", "3", "--targets", "4",
            "--duration", "5000", "--seed", "1", "--out", str(out), *extra]
    log = open(out.parent / "supervisor.log", "wb")
    try:
        return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    finally:
        log.close()


def wait_for_steps(out: Path, proc: subprocess.Popen, n: int, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    metrics = out / "metrics.csv"
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended early"
        if metrics.exists() and len(metrics.read_text().splitlines()) > n:
            return
        time.sleep(0.5)
    raise AssertionError(f"fewer than {n} steps after {timeout_s} s")


def stop_all(proc: subprocess.Popen, out: Path) -> None:
    """Test cleanup: nothing of this run may outlive the test, whatever happened."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)
    for pid in processes_mentioning(str(out)):
        try:
            os.killpg(pid, 9)
        except OSError:
            pass


def assert_nothing_left(out: Path, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while processes_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert processes_mentioning(str(out)) == []
