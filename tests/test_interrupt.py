"""Ctrl-C and SIGTERM stop the in-memory engine and a study cleanly, and the in-memory engine shows progress.

Each test starts real ``scout`` processes, signals them once a run has
written a few steps, and checks what they leave: the steps done, written,
``"interrupted": true``, exit code 130, and in a study no further run.
"""

from __future__ import annotations

import csv
import json
import os
import pty
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCOUT = [sys.executable, "-m", "deploy.cli"]
ROOT = Path(__file__).resolve().parent.parent
# Long enough never to end before the signal (600 steps; a few hundred per second at most).
LONG_RUN = ["run", "--engine", "inmemory", "--map", "procedural:3", "--robots", "4", "--targets", "4",
            "--duration", "600", "--seed", "1"]
# Four runs of 600 steps, one at a time: three are still queued when the first has written a few steps.
LONG_STUDY = ["experiment", "fig4", "--configs", "full,voronoi", "--seeds", "0,1", "--duration", "600",
              "--robots", "4", "--engine", "inmemory", "--jobs", "1"]


def _start(args: list[str], tmp: Path, name: str, **kw) -> subprocess.Popen:
    """``args`` in a process of their own, its output in ``tmp/name.out`` and ``tmp/name.err``."""
    with open(tmp / f"{name}.out", "w") as out, open(tmp / f"{name}.err", "w") as err:
        return subprocess.Popen(args, cwd=ROOT, stdout=out, stderr=err, **kw)


def _rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except OSError:
        return 0


def _signal_after_rows(proc: subprocess.Popen, pattern: str, folder: Path, rows: int, sig: int,
                       timeout_s: float = 240.0) -> None:
    """Send ``sig`` to ``proc`` once a ``metrics.csv`` under ``folder`` (glob ``pattern``) has ``rows`` rows."""
    deadline = time.monotonic() + timeout_s
    while not any(_rows(p) >= rows for p in folder.glob(pattern)):
        assert proc.poll() is None, f"exited with {proc.returncode} before {rows} steps"
        assert time.monotonic() < deadline, f"no {rows} steps in {timeout_s} s"
        time.sleep(0.1)
    proc.send_signal(sig)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_in_memory_run_writes_the_steps_it_did_and_exits_130(tmp_path, sig):
    out = tmp_path / "run"
    proc = _start([*SCOUT, *LONG_RUN, "--out", str(out)], tmp_path, "run")
    try:
        _signal_after_rows(proc, "metrics.csv", out, 5, sig)
        code = proc.wait(timeout=60)
    finally:
        proc.kill()
    stdout, stderr = (tmp_path / "run.out").read_text(), (tmp_path / "run.err").read_text()
    assert code == 130, stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    metrics = list(csv.DictReader((out / "metrics.csv").read_text().splitlines()))
    n = len(metrics)
    assert summary["interrupted"] is True and summary["failed"] is None and summary["stalled"] is None
    assert 5 <= n < 600 and summary["steps_evaluated"] == n
    assert [int(r["step"]) for r in metrics] == list(range(n))  # every step done, in order, none half-written
    times = {r["time_s"] for r in csv.DictReader((out / "targets.csv").read_text().splitlines())}
    # The truth and estimates of the same steps: none of a step not in metrics.csv.
    assert times <= {r["time_s"] for r in metrics} and max(times, key=float) == metrics[-1]["time_s"]
    assert f"interrupted after {n} step(s)" in stderr
    # The progress line, as the process engine prints it off a terminal: at once, then every 10 s.
    assert "real time  explored" in stdout and "S1/S2/S3" in stdout and "\r" not in stdout


def test_the_in_memory_progress_line_rewrites_itself_on_a_terminal(tmp_path):
    master, slave = pty.openpty()
    short = [("20" if a == "600" else a) for a in LONG_RUN]
    proc = subprocess.Popen([*SCOUT, *short, "--out", str(tmp_path / "run")], cwd=ROOT, stdout=slave,
                            stderr=subprocess.DEVNULL)
    os.close(slave)
    chunks = []
    try:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # the terminal's other end closed: the run is over
                break
            if not data:
                break
            chunks.append(data)
        assert proc.wait(timeout=120) == 0
    finally:
        proc.kill()
        os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    assert "\r[" in text and "S1/S2/S3" in text, text[-2000:]


def test_an_interrupted_study_starts_no_further_run_summarises_and_exits_130(tmp_path):
    out = tmp_path / "study"
    proc = _start([*SCOUT, *LONG_STUDY, "--out", str(out)], tmp_path, "study")
    try:
        _signal_after_rows(proc, "*/seed*/metrics.csv", out, 5, signal.SIGINT)
        code = proc.wait(timeout=90)
    finally:
        proc.kill()
    stdout, stderr = (tmp_path / "study.out").read_text(), (tmp_path / "study.err").read_text()
    assert code == 130, stderr[-2000:]
    # Seed by seed: full/seed0 runs first; the three queued runs never started (no folder).
    assert sorted(p.relative_to(out).as_posix() for p in out.glob("*/seed*")) == ["full/seed0"]
    run = out / "full" / "seed0"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["steps_evaluated"] == _rows(run / "metrics.csv") >= 5
    assert "STOPPED full/seed0" in stdout and "0 of 4 runs complete, 1 stopped, 3 not started" in stdout, stdout
    assert (out / "results.md").exists() and "none complete" in (out / "results.md").read_text()
    assert "Traceback" not in stderr, stderr[-2000:]


_DASK_STUDY = """
import sys
from pathlib import Path
from dask.distributed import LocalCluster
from deploy.study import load_study, plan, study_path
from deploy.study_runner import StudyInterrupted, run_study

study = load_study(study_path("fig4"))
specs = plan(study, Path(sys.argv[1]), seeds=[0, 1, 2], configs=["full"], engine="inmemory",
             mission=dict(duration_s=600.0, robots=4))
with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
    try:
        run_study(specs, dask_address=cluster.scheduler_address, report=print,
                  on_interrupt=lambda: print("on_interrupt", flush=True))
    except StudyInterrupted as e:
        print("results", [(r["seed"], r["ok"], r.get("interrupted")) for r in e.results], flush=True)
        sys.exit(130)
"""


def test_an_interrupted_study_on_dask_stops_its_running_run_and_starts_no_other(tmp_path):
    out = tmp_path / "dask"
    (tmp_path / "study.py").write_text(_DASK_STUDY)
    proc = _start([sys.executable, str(tmp_path / "study.py"), str(out)], tmp_path, "dask",
                  env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        _signal_after_rows(proc, "*/seed*/metrics.csv", out, 5, signal.SIGINT)
        code = proc.wait(timeout=90)
    finally:
        proc.kill()
    stdout = (tmp_path / "dask.out").read_text()
    assert code == 130, (tmp_path / "dask.err").read_text()[-2000:]
    assert "on_interrupt" in stdout and "results [(0, False, True)]" in stdout, stdout
    assert sorted(p.name for p in (out / "full").iterdir()) == ["seed0"]  # seeds 1 and 2 never started
    assert json.loads((out / "full" / "seed0" / "summary.json").read_text())["interrupted"] is True
