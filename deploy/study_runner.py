"""The runs of a study (``scout experiment``): each a ``scout run`` in its own process, on threads or on Dask.

Each run (:class:`~deploy.study.RunSpec`) is a ``scout run`` in its own
process (:func:`run_one`), writing the usual outputs under
``OUT/<config>/seed<K>/``. A run already complete
(:func:`~deploy.study.is_complete`) is not run again; any other run is run
again in its folder, replacing what was there (``scout run --force``). Runs
go to local processes (``jobs`` at once, from threads) or to a Dask cluster,
with the same folders. Ctrl-C (or SIGTERM) stops a study cleanly
(:func:`run_study`): no further run starts, the running ones stop and write
what they did, and what is complete is summarised; run again, the study
goes on from there.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable

from deploy.study import RunSpec, is_complete
from deploy.study_series import SERIES, load_series
from protocol.errors import ScoutError

#: How often a study's run checks whether the study was told to stop [s].
STOP_POLL_S = 0.5


def run_one(spec: RunSpec, stop: Callable[[], int] | None = None) -> dict:
    """Run one study run as ``scout run`` in its own process; returns its summary (or the failure).

    ``stop``, if given, is polled while the run goes: once it says 1, the
    run's process gets SIGINT (it stops after its step, writing what it did);
    2, SIGKILL. A run told to stop before it started does not start. Its
    process then has a session of its own, so that a Ctrl-C at the terminal
    reaches it only through ``stop`` (once)."""
    if stop is not None and stop():
        return {"config": spec.config, "seed": spec.seed, "ok": False, "interrupted": True, "started": False,
                "wall_s": 0.0, "error": "not started: the study was interrupted"}
    d = Path(spec.out)
    d.mkdir(parents=True, exist_ok=True)
    (d / SERIES).unlink(missing_ok=True)  # the series of an earlier run in this folder is not this run's
    src = d / "scenario.in.toml"
    src.write_text(spec.scenario_toml)
    t0 = time.monotonic()
    with open(d / "run.log", "w") as log:
        # --force: a run folder without a complete result of this scenario (an earlier scenario's, or a
        # failed or cut-short try) is the study's to replace.
        proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", "--scenario", str(src), "--out", str(d),
                                 "--engine", spec.engine, "--force"], stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=stop is not None)
        code, stopped = _wait_run(proc, stop)
    src.unlink(missing_ok=True)
    wall = time.monotonic() - t0
    if code != 0 or not is_complete(spec):
        if stopped:
            return {"config": spec.config, "seed": spec.seed, "ok": False, "interrupted": True, "started": True,
                    "wall_s": wall, "error": f"stopped (scout run exited with code {code}); see {d / 'run.log'}"}
        return {"config": spec.config, "seed": spec.seed, "ok": False, "wall_s": wall,
                "error": f"scout run exited with code {code}; see {d / 'run.log'}"}
    try:
        load_series(d)  # in the worker: the series of every run is computed in parallel
    except (ScoutError, OSError, ValueError) as e:
        return {"config": spec.config, "seed": spec.seed, "ok": False, "wall_s": wall,
                "error": f"the run finished, but its series could not be written: {e}"}
    return {"config": spec.config, "seed": spec.seed, "ok": True, "wall_s": wall}


def _wait_run(proc: subprocess.Popen, stop: Callable[[], int] | None) -> tuple[int, bool]:
    """The run's exit code once it exits, and whether it was told to stop (SIGINT at level 1, SIGKILL at 2)."""
    if stop is None:
        return proc.wait(), False
    sent = 0
    while True:
        try:
            return proc.wait(timeout=STOP_POLL_S), sent > 0
        except subprocess.TimeoutExpired:
            pass
        level = min(stop(), 2)
        if level > sent:
            proc.send_signal(signal.SIGINT if level == 1 else signal.SIGKILL)
            sent = level


class StudyInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) stopped a study; ``results`` are those of the runs that ended (complete, failed or
    stopped). A ``KeyboardInterrupt``: ``scout experiment`` exits with 130."""

    def __init__(self, results: list[dict]) -> None:
        super().__init__(f"{sum(r['ok'] for r in results)} run(s) complete")
        self.results = results


class _LocalStop:
    """A study's stop level for runs on local threads: 0 go on, 1 stop (SIGINT), 2 kill (SIGKILL)."""

    def __init__(self) -> None:
        self.level = 0

    def __call__(self) -> int:
        return self.level


@dataclasses.dataclass(frozen=True)
class _DaskStop:
    """A study's stop level for runs on a Dask cluster, from two named ``distributed.Event``; polled on the
    workers (no client given: the worker's), raised by the study's own client."""

    name: str

    def __call__(self) -> int:
        from distributed import Event

        if not Event(self.name).is_set():
            return 0
        return 2 if Event(self.name + "-kill").is_set() else 1

    def raise_to(self, level: int, client) -> None:
        from distributed import Event

        Event(self.name if level == 1 else self.name + "-kill", client=client).set()


def _gather(futures: list, completed: Callable, take: Callable[[dict], None],
            escalate: Callable[[int], None]) -> bool:
    """Take each run's result as it ends. A Ctrl-C (or SIGTERM) meanwhile escalates: the first stops the
    study (1: no run starts, the running ones stop and write their outputs), the second kills the running
    runs (2); both go on taking the results of the runs still going; a third leaves at once. Returns
    whether the study was interrupted."""
    pending = list(futures)
    level = 0
    while pending:
        try:
            for f in completed(pending):
                r = None if f.cancelled() else f.result()
                pending.remove(f)
                if r is not None:
                    take(r)
        except KeyboardInterrupt:
            level += 1
            if level > 2:
                raise
            escalate(level)
            pending = [f for f in pending if not f.cancelled()]
    return level > 0


class _Interrupts:
    """Ctrl-C and SIGTERM raise KeyboardInterrupt (main thread only; the earlier handlers are put back). Set
    here, not inherited: a study started in the background of a script ignores SIGINT otherwise."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self) -> None:
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._raise) for s in self.SIGNALS}

    @staticmethod
    def _raise(signum, frame) -> None:
        raise KeyboardInterrupt

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)


def run_study(specs: list[RunSpec], jobs: int = 1, dask_address: str | None = None,
              report: Callable[[str], None] = print, on_interrupt: Callable[[], Any] | None = None) -> list[dict]:
    """Run every spec that has no complete result yet; ``report`` gets one progress line per finished run.

    Ctrl-C or SIGTERM stops the study: runs not started yet never start
    (cancelled, or told to stop as they start), the running runs' processes
    get SIGINT and write what they did (a second Ctrl-C kills them), then
    ``on_interrupt`` (``scout experiment``: summarise the complete runs) and
    :class:`StudyInterrupted` with the results of the runs that ended. The
    complete runs are kept: run again, the study resumes after them."""
    # Seed by seed (every configuration of seed 0, then of seed 1, ...): a study cut short still
    # compares every configuration on the same seeds.
    order = {c: k for k, c in enumerate(dict.fromkeys(s.config for s in specs))}
    todo = sorted((s for s in specs if not is_complete(s)), key=lambda s: (s.seed, order[s.config]))
    skipped = len(specs) - len(todo)
    done: list[dict] = []
    t0 = time.monotonic()

    def progress(r: dict) -> None:
        if r.get("interrupted") and not r.get("started"):
            return  # a run that never started: not one that ended
        done.append(r)
        n, total = skipped + len(done), len(specs)
        elapsed = time.monotonic() - t0
        eta = elapsed / len(done) * (len(todo) - len(done))
        width = 24
        bar = "#" * round(width * n / max(total, 1))
        if r["ok"]:
            status = ""
        elif r.get("interrupted"):
            status = f"  STOPPED {r['config']}/seed{r['seed']}: {r['error']}"
        else:
            status = f"  FAILED {r['config']}/seed{r['seed']}: {r['error']}"
        report(f"[{bar:.<{width}}] {n}/{total} runs ({skipped} already complete)  elapsed {_hms(elapsed)}  "
               f"ETA {_hms(eta)}  last {r['config']}/seed{r['seed']} {r['wall_s']:.0f} s{status}")

    if skipped:
        report(f"{skipped} of {len(specs)} runs already complete: not run again")
    if not todo:
        return done
    with _Interrupts():
        if (_run_on_dask(todo, dask_address, progress) if dask_address else _run_locally(todo, jobs, progress)):
            _interrupted(specs, skipped, done, report, on_interrupt)
    return done


def _run_locally(todo: list[RunSpec], jobs: int, take: Callable[[dict], None]) -> bool:
    """The runs on ``jobs`` threads (each run is its own process); whether a Ctrl-C interrupted them."""
    stop = _LocalStop()
    pool = ThreadPoolExecutor(max_workers=max(1, jobs))

    def escalate(level: int) -> None:
        stop.level = level
        pool.shutdown(wait=False, cancel_futures=True)  # the runs not started: never

    try:
        return _gather([pool.submit(run_one, s, stop) for s in todo], as_completed, take, escalate)
    except KeyboardInterrupt:  # while submitting, or a third Ctrl-C: still no run starts
        escalate(max(stop.level, 1))
        raise
    finally:
        pool.shutdown(wait=True)


def _run_on_dask(todo: list[RunSpec], address: str, take: Callable[[dict], None]) -> bool:
    """The runs on the Dask cluster at ``address``; whether a Ctrl-C interrupted them."""
    from dask.distributed import Client, as_completed as dask_completed

    with Client(address) as client:
        stop = _DaskStop(f"scout-study-stop-{os.getpid()}-{time.time_ns()}")
        futures = [client.submit(run_one, s, stop, pure=False, key=f"{s.config}-seed{s.seed}-{os.getpid()}")
                   for s in todo]
        return _gather(futures, dask_completed, take, lambda level: stop.raise_to(level, client))


def _interrupted(specs: list[RunSpec], skipped: int, done: list[dict], report: Callable[[str], None],
                 on_interrupt: Callable[[], Any] | None) -> None:
    """Report a study stopped by Ctrl-C, summarise what is complete (``on_interrupt``), and raise
    :class:`StudyInterrupted`."""
    complete = skipped + sum(r["ok"] for r in done)
    stopped = sum(bool(r.get("interrupted")) for r in done)
    report(f"scout experiment: interrupted: {complete} of {len(specs)} runs complete, {stopped} stopped, "
           f"{len(specs) - skipped - len(done)} not started; run the study again to go on")
    if on_interrupt is not None:
        try:
            on_interrupt()
        except ScoutError as e:
            report(f"scout experiment: the complete runs could not be summarised: {e}")
    raise StudyInterrupted(done)


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
