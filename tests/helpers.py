"""Helpers of the tests: find, watch and stop the processes of a run (by its output folder), and
plain reference versions of quantities the PHD tests need, and a ROS map writer for map fixtures."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from protocol.grid import FREE, OCCUPIED


@dataclasses.dataclass(frozen=True)
class Delivery:
    step: int
    sender: int
    to: int
    kind: str


def record_deliveries(router) -> list[Delivery]:
    """From now on, every message an InMemoryRouter delivers, in order (it becomes the router's ``watch``)."""
    log: list[Delivery] = []
    router.watch = lambda frm, to, msg: log.append(Delivery(getattr(msg, "step", -1), frm, to, type(msg).KIND))
    return log


def messages_equal(a, b) -> bool:
    """True when ``a`` and ``b`` are the same message kind with equal fields (arrays: same dtype, shape
    and elements, NaNs equal; scalars with ``==``)."""
    if type(a) is not type(b) or not dataclasses.is_dataclass(a):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray)) or x.dtype != y.dtype or x.shape != y.shape:
                return False
            if not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
                return False
        elif not (x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))):
            return False
    return True


def save_ros_map(grid, yaml_path, image_name: str | None = None) -> Path:
    """Write an OccupancyGrid as a ROS map, as ROS's map_saver does: a trinary image (free 254,
    occupied 0, unknown 205) and its YAML file (thresholds 0.65 / 0.196). Returns the image's path."""
    yaml_path = Path(yaml_path)
    image_name = image_name if image_name is not None else yaml_path.stem + ".pgm"
    image_path = yaml_path.parent / image_name
    pixels = np.full(grid.cells.shape, 205, dtype=np.uint8)
    pixels[grid.cells == FREE] = 254
    pixels[grid.cells == OCCUPIED] = 0
    meta = {"image": image_name, "resolution": float(grid.geometry.resolution_m),
            "origin": [float(grid.geometry.origin_m[0]), float(grid.geometry.origin_m[1]), 0.0],
            "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary"}
    image_format = "PPM" if image_path.suffix.lower() in (".pgm", ".pnm") else None  # None: from the suffix
    Image.fromarray(np.ascontiguousarray(np.flipud(pixels))).save(image_path, format=image_format)
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
    return image_path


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
    """Live processes whose command line contains ``text`` (every process of a run names its folder): pid -> line."""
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
    """Pids of the run's ``scout <role>`` processes (role: world, robot): their names say (``scout-robot-1``)."""
    from deploy.launch import process_name

    return [pid for pid in run_processes(str(out)) if process_name(pid).startswith(f"scout-{role}")]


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
