"""``scout experiment``: a study of many seeded runs from one TOML study file, resumable, and its figures.

A study file (``deploy/studies/fig4.toml`` is the paper's Fig. 4) has

- ``[study]``: ``name``, ``description``, ``seeds``;
- ``[base]``: a base scenario, by scenario table (``[base.mission]``,
  ``[base.world]``, ``[base.robot]``); ``--scenario FILE`` replaces it;
- ``[configs.NAME]``: one per configuration, overrides of the base by
  table (``[configs.voronoi.robot] partition = "voronoi"``);
- ``[[figure.panels]]``: ``title``, ``configs`` and their ``labels``, one
  panel per comparison of ``fig4.png``.

Each run (configuration x seed) is a ``scout run`` in its own process,
writing the usual outputs under ``OUT/<config>/seed<K>/``. A run whose
folder holds a complete result (``summary.json`` of a run that evaluated
every step, without failure or stall) for the same resolved scenario
(``scenario.toml``, byte for byte) is not run again; any other run is run
again in its folder, replacing what was there (``scout run --force``). Runs go to local
processes (``jobs`` at once) or to a Dask cluster, with the same folders.
Ctrl-C (or SIGTERM) stops a study cleanly (:func:`run_study`): no further
run starts, the running ones stop and write what they did, and what is
complete is summarised; run again, the study goes on from there.

Each complete run's result for the study is its ``series.csv.gz``
(:func:`load_series`): per step, the run's own OSPA, the explored fraction,
the true and estimated counts, the OSPA recomputed from ``targets.csv`` at
c = 1, 5 and 10 m (p = 1) with its two parts at c = 10 m, and the same for
the oracle on the run's true tracks. It is small (about 100 KB for 4000
steps), so a study's folders can be kept, or committed, without their
``metrics.csv`` and ``targets.csv``: ``scenario.toml``, ``summary.json``
and ``series.csv.gz`` are enough to resume and to summarise.

Then :func:`summarise` reads every run's series and writes ``results.csv``,
``results.md``, ``fig4.png`` (panels of mean OSPA over the seeds, 20 s moving
average, spread across seeds as a band, the oracle's floor dashed) and
``explored.png``.
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import hashlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable

import numpy as np

from deploy import scenario as scen
from protocol.errors import ConfigError, ScoutError
from world.metrics import ospa, ospa_components

STUDIES = Path(__file__).resolve().parent / "studies"

#: Windows [s] of the results table (those that fit in the mission).
WINDOWS_S = ((0, 500), (500, 1000), (1000, 2000), (2000, 3000), (3000, 4000))
#: OSPA cut-offs [m] recomputed from targets.csv (p = 1).
CUTOFFS_M = (1.0, 5.0, 10.0)
#: The cut-off [m] at which the last 1000 s's OSPA is also split into its localisation and cardinality parts
#: (p = 1, so the two add up to the OSPA): how far a configuration is from the floor, and why.
SPLIT_C_M = 10.0
#: Moving average of the figure [s] (the paper's 20 s smoothing).
SMOOTHING_S = 20.0


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    description: str
    seeds: tuple[int, ...]
    base: dict[str, Any]
    configs: dict[str, dict[str, Any]]
    panels: tuple[dict[str, Any], ...]


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a study: a resolved scenario and its folder."""

    config: str
    seed: int
    scenario_toml: str  # the resolved scenario, as scout run writes it
    out: str
    engine: str
    steps: int


def list_studies() -> dict[str, str]:
    """The built-in studies: name -> description."""
    return {p.stem: load_study(p).description for p in sorted(STUDIES.glob("*.toml"))}


def study_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    builtin = STUDIES / f"{name_or_path}.toml"
    if not builtin.exists():
        raise ConfigError(f"no built-in study {name_or_path!r} (built-in: {', '.join(list_studies())}) "
                          "and no such file", "study")
    return builtin


def load_study(path: str | Path) -> Study:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"cannot read {p}: {e.strerror}", "study") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p} is not valid TOML: {e}", "study") from None
    unknown = set(data) - {"study", "base", "configs", "figure"}
    if unknown:
        raise ConfigError(f"unknown table(s) {sorted(unknown)}; use [study], [base], [configs.NAME], "
                          "[[figure.panels]]", "study")
    st = data.get("study", {})
    configs = data.get("configs", {})
    if not configs or not all(isinstance(v, dict) for v in configs.values()):
        raise ConfigError("needs at least one [configs.NAME] table", "study.configs")
    seeds = st.get("seeds", [0])
    if not isinstance(seeds, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ConfigError(f"must be a list of integers, got {seeds!r}", "study.seeds")
    panels = tuple(data.get("figure", {}).get("panels", [{"title": st.get("name", p.stem),
                                                            "configs": list(configs)}]))
    for k, panel in enumerate(panels):
        missing = [c for c in panel.get("configs", []) if c not in configs]
        if missing:
            raise ConfigError(f"names configurations {missing} that the study does not have", f"figure.panels[{k}]")
    study = Study(str(st.get("name", p.stem)), str(st.get("description", "")), tuple(seeds),
                  data.get("base", {}), configs, panels)
    for name in configs:  # a bad value fails now, by name, before anything runs
        try:
            scenario_for(study, name, study.seeds[0] if study.seeds else 0)
        except ConfigError as e:
            raise ConfigError(str(e), f"configs.{name}") from None
    return study


def _merge(base: dict, over: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for table, values in over.items():
        if not isinstance(values, dict):
            raise ConfigError("must be a table of a scenario ([mission], [world], [robot])", table)
        out[table] = {**out.get(table, {}), **values}
    return out


def scenario_for(study: Study, config: str, seed: int, base: dict | None = None,
                 mission: dict | None = None) -> scen.Scenario:
    """The scenario of one run: base (or ``base``), then the configuration, then ``mission`` overrides, then the seed."""
    data = _merge(study.base if base is None else base, study.configs[config])
    data = _merge(data, {"mission": {**{k: v for k, v in (mission or {}).items() if v is not None}, "seed": seed}})
    return scen.from_dict(data)


def plan(study: Study, out: Path, *, seeds=None, configs=None, base: dict | None = None,
         mission: dict | None = None, engine: str = "processes") -> list[RunSpec]:
    """Every run of the study, in configuration then seed order, each with its resolved scenario."""
    names = list(study.configs) if configs is None else list(configs)
    unknown = [c for c in names if c not in study.configs]
    if unknown:
        raise ConfigError(f"unknown configuration(s) {unknown} (the study has {', '.join(study.configs)})", "configs")
    specs = []
    for c in names:
        for k in (study.seeds if seeds is None else seeds):
            sc, _ = scen.resolve_map(scenario_for(study, c, int(k), base, mission))
            specs.append(RunSpec(c, int(k), sc.to_toml(), str(out / c / f"seed{int(k)}"), engine, sc.steps))
    return specs


def is_complete(spec: RunSpec) -> bool:
    """Does the run's folder hold a complete result of this very scenario?"""
    d = Path(spec.out)
    try:
        if (d / "scenario.toml").read_text() != spec.scenario_toml:
            return False
        s = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return (s.get("failed") is None and s.get("stalled") is None and not s.get("interrupted")
            and s.get("steps_evaluated") == spec.steps)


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


# --- the study's results -------------------------------------------------------------------------------


def read_run(folder: Path) -> dict[str, np.ndarray]:
    """One run's series: time, OSPA (metrics.csv, c of the run), explored, counts, and OSPA at CUTOFFS_M."""
    rows = list(csv.DictReader((folder / "metrics.csv").read_text().splitlines()))
    t = np.array([float(r["time_s"]) for r in rows])
    out = {"time_s": t, "ospa_m": np.array([float(r["ospa_m"]) for r in rows]),
           "explored": np.array([float(r["explored_fraction"]) for r in rows]),
           "true": np.array([int(r["true_targets"]) for r in rows]),
           "estimated": np.array([int(r["estimated_targets"]) for r in rows])}
    truth, est = targets_by_time(folder / "targets.csv")
    out.update(_ospa_series(t, truth, est))
    return out


def _ospa_series(times, truth: dict[float, np.ndarray], est: dict[float, np.ndarray]) -> dict[str, np.ndarray]:
    """OSPA (p = 1) per time at every cut-off of CUTOFFS_M, and its two parts at SPLIT_C_M."""
    out: dict[str, np.ndarray] = {}
    for c in CUTOFFS_M:
        if c == SPLIT_C_M:
            parts = np.array([ospa_components(truth.get(x, _NONE), est.get(x, _NONE), c, 1.0) for x in times])
            out[f"ospa_c{c:g}"] = parts[:, 0].reshape(-1)
            out["ospa_loc"] = parts[:, 1].reshape(-1)
            out["ospa_card"] = parts[:, 2].reshape(-1)
        else:
            out[f"ospa_c{c:g}"] = np.array([ospa(truth.get(x, _NONE), est.get(x, _NONE), c, 1.0) for x in times])
    return out


_NONE = np.zeros((0, 2))


def targets_by_time(path: Path) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray]]:
    """``targets.csv`` as {time_s: (K, 2) positions} for the truth and for the estimates."""
    truth: dict[float, list] = {}
    est: dict[float, list] = {}
    for r in csv.DictReader(path.read_text().splitlines()):
        (truth if r["kind"] == "truth" else est).setdefault(float(r["time_s"]), []).append(
            (float(r["x_m"]), float(r["y_m"])))
    return ({k: np.array(v) for k, v in truth.items()}, {k: np.array(v) for k, v in est.items()})


def _window_mean(t: np.ndarray, y: np.ndarray, lo: float, hi: float) -> float:
    sel = (t >= lo) & (t < hi)
    return float(y[sel].mean()) if sel.any() else math.nan


#: The series averaged over the last 1000 s in the results table.
_LAST_1000_S = tuple(f"ospa_c{c:g}" for c in CUTOFFS_M) + ("ospa_loc", "ospa_card")


def results_table(study: Study, runs: dict[str, dict[int, dict[str, np.ndarray]]], duration_s: float) -> list[dict]:
    """Per configuration: mean and standard deviation over seeds of each figure of the results table."""
    windows = [(lo, min(hi, duration_s)) for lo, hi in WINDOWS_S if lo < duration_s]
    last = (max(0.0, duration_s - 1000.0), duration_s)
    rows = []
    for c in study.configs:
        per_seed = runs.get(c, {})
        if not per_seed:
            continue
        figures: dict[str, list[float]] = {}
        for r in per_seed.values():
            t = r["time_s"]
            for lo, hi in windows:
                figures.setdefault(f"ospa_{lo:g}_{hi:g}_s", []).append(_window_mean(t, r["ospa_m"], lo, hi))
            for key in _LAST_1000_S:
                figures.setdefault(f"{key}_last_1000_s", []).append(_window_mean(t, r[key], *last))
            figures.setdefault("final_estimated", []).append(float(r["estimated"][-1]))
            figures.setdefault("final_true", []).append(float(r["true"][-1]))
            reach = np.flatnonzero(r["explored"] >= 0.99)
            figures.setdefault("time_to_99pct_explored_s", []).append(float(t[reach[0]]) if reach.size else math.nan)
        row = {"config": c, "seeds": len(per_seed)}
        for k, v in figures.items():
            a = np.array(v, dtype=float)
            row[f"{k}_mean"] = float(np.nanmean(a)) if np.isfinite(a).any() else math.nan
            row[f"{k}_std"] = float(np.nanstd(a)) if np.isfinite(a).any() else math.nan
            row[f"{k}_missing"] = int((~np.isfinite(a)).sum())
        rows.append(row)
    return rows


def smooth(y: np.ndarray, dt_s: float, window_s: float = SMOOTHING_S) -> np.ndarray:
    """Trailing moving average over ``window_s`` (shorter at the start)."""
    n = max(1, int(round(window_s / dt_s)))
    c = np.cumsum(np.insert(np.asarray(y, dtype=float), 0, 0.0))
    k = np.arange(1, len(y) + 1)
    lo = np.maximum(0, k - n)
    return (c[k] - c[lo]) / (k - lo)


#: The oracle's Kalman filter: white-noise acceleration of this spectral density per axis [m^2/s^3]. The
#: targets keep a random velocity (speed uniform below 1.5 m/s, so E|v|^2 = 0.75 m^2/s^2) and draw a new
#: one at 0.1 per second: E|dv|^2 = 2 * 0.75 per change, 0.15 m^2/s^3 in all, 0.075 per axis.
ORACLE_ACCEL_PSD = 0.075


def truth_tracks(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The true tracks of ``targets.csv``: id -> (times (T,), positions (T, 2))."""
    tracks: dict[int, list] = {}
    for r in csv.DictReader(path.read_text().splitlines()):
        if r["kind"] == "truth":
            tracks.setdefault(int(r["id"]), []).append((float(r["time_s"]), float(r["x_m"]), float(r["y_m"])))
    return {i: (np.array([p[0] for p in v]), np.array([p[1:] for p in v])) for i, v in tracks.items()}


def oracle_estimates(tracks: dict[int, tuple[np.ndarray, np.ndarray]], noise_var_m2: float, dt_s: float,
                     rng: np.random.Generator, accel_psd: float = ORACLE_ACCEL_PSD,
                     p_d: float = 1.0) -> dict[float, np.ndarray]:
    """The floor: every target measured in every step (noise covariance ``noise_var_m2`` I), each filtered by
    a constant-velocity Kalman filter on its true associations. Returns {time_s: (K, 2) estimates}.

    With ``p_d < 1`` each measurement after a track's first is missed with probability ``1 - p_d`` (drawn
    after the noise), and the filter predicts through the miss: a tracker that never loses a missed target."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt_s
    q1 = accel_psd * np.array([[dt_s**3 / 3, dt_s**2 / 2], [dt_s**2 / 2, dt_s]])
    Q = np.zeros((4, 4))
    Q[np.ix_([0, 2], [0, 2])] = q1
    Q[np.ix_([1, 3], [1, 3])] = q1
    H = np.eye(2, 4)
    R = noise_var_m2 * np.eye(2)
    out: dict[float, list] = {}
    for tid in sorted(tracks):
        times, pos = tracks[tid]
        z = pos + rng.normal(0.0, math.sqrt(noise_var_m2), pos.shape)
        seen = rng.random(len(pos)) < p_d if p_d < 1.0 else np.ones(len(pos), bool)
        x = np.array([z[0, 0], z[0, 1], 0.0, 0.0])
        P = np.diag([noise_var_m2, noise_var_m2, 1.0, 1.0])  # speed below 1.5 m/s: about 1 m/s a priori
        for k, t in enumerate(times):
            if k:
                x, P = F @ x, F @ P @ F.T + Q
            if k and seen[k]:
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                x = x + K @ (z[k] - H @ x)
                P = (np.eye(4) - K @ H) @ P
            out.setdefault(float(t), []).append(x[:2].copy())
    return {t: np.array(v) for t, v in out.items()}


def oracle_series(folder: Path, sc: scen.Scenario, times: np.ndarray) -> dict[str, np.ndarray]:
    """OSPA of the oracle over a run's true tracks at ``times`` (the series of :func:`read_run`), seeded by
    the run's seed."""
    tracks = truth_tracks(folder / "targets.csv")
    est = oracle_estimates(tracks, sc.world.noise_var_m2, sc.world.dt_s, np.random.default_rng([sc.mission.seed, 4]))
    truth, _ = targets_by_time(folder / "targets.csv")
    return _ospa_series(times, truth, est)


#: A run's series file, and its columns with their printed digits (OSPA to 0.1 mm).
SERIES = "series.csv.gz"
_SERIES_COLUMNS = {"time_s": 3, "ospa_m": 4, "explored": 6, "true": 0, "estimated": 0,
                   **{f"{w}{k}": 4 for w in ("", "oracle_") for k in _LAST_1000_S}}


def load_series(folder: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A complete run's series and its oracle's: ``(run, oracle)``, keyed as :func:`read_run` keys them.

    Read from ``series.csv.gz`` if the folder has it; else computed from
    ``metrics.csv``, ``targets.csv`` and ``scenario.toml`` and written there.
    """
    path = folder / SERIES
    raw = (folder / "metrics.csv").exists() and (folder / "targets.csv").exists()
    try:
        scenario = hashlib.sha256((folder / "scenario.toml").read_bytes()).hexdigest()
    except OSError as e:
        raise ConfigError(f"{folder} has no readable scenario.toml ({e.strerror})", "series") from None
    if path.exists():
        try:
            header = _series_text(path).partition("\n")[0]
        except ConfigError:
            if not raw:
                raise
            header = ""  # unreadable, but the raw outputs are there to compute it again
        if header != f"# scenario sha256 {scenario}":
            if not raw:
                raise ConfigError(f"{path} is the series of another scenario than {folder / 'scenario.toml'}, "
                                  "and the run's metrics.csv or targets.csv is gone: run it again", "series")
            path.unlink()
    if not path.exists():
        if not raw:
            raise ConfigError(f"{folder} has neither {SERIES} nor the metrics.csv and targets.csv to compute it "
                              "from: run it again", "series")
        run = read_run(folder)
        oracle = oracle_series(folder, scen.load(folder / "scenario.toml"), run["time_s"])
        table = {**{k: run[k] for k in _SERIES_COLUMNS if not k.startswith("oracle_")},
                 **{f"oracle_{k}": oracle[k] for k in _LAST_1000_S}}
        text = io.StringIO()
        text.write(f"# scenario sha256 {scenario}\n" + ",".join(_SERIES_COLUMNS) + "\n")
        for row in zip(*(table[k] for k in _SERIES_COLUMNS)):
            text.write(",".join(f"{v:.{d}f}" if d else str(int(v)) for v, d in zip(row, _SERIES_COLUMNS.values()))
                       + "\n")
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(gzip.compress(text.getvalue().encode(), mtime=0))
        tmp.replace(path)  # whole or absent: a run cut short mid-write leaves no half series
    rows = list(csv.DictReader(_series_text(path).splitlines()[1:]))
    try:
        cols = {k: np.array([float(r[k]) for r in rows]) for k in _SERIES_COLUMNS}
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{path} is not a series of this version (column or value {e})", "series") from None
    for k in ("true", "estimated"):
        cols[k] = cols[k].astype(int)
    run = {k: v for k, v in cols.items() if not k.startswith("oracle_")}
    return run, {k: cols[f"oracle_{k}"] for k in _LAST_1000_S}


def _series_text(path: Path) -> str:
    try:
        return gzip.decompress(path.read_bytes()).decode()
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path} is not a gzipped series: {e}", "series") from None


def summarise(study: Study, specs: list[RunSpec], out: Path) -> list[dict]:
    """Write results.csv, results.md, fig4.png and explored.png for the complete runs of ``specs``."""
    runs: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    oracle: dict[int, dict[float, np.ndarray]] = {}
    duration = 0.0
    c_run = None
    commits: set[str] = set()
    for s in specs:
        if not is_complete(s):
            continue
        folder = Path(s.out)
        r, o = load_series(folder)
        runs.setdefault(s.config, {})[s.seed] = r
        sc = scen.load(folder / "scenario.toml")
        duration = max(duration, sc.mission.duration_s)
        c_run = sc.mission.ospa_c_m
        commits.add(_code_of(folder))
        if s.seed not in oracle:  # the same seed gives the same targets in every configuration
            oracle[s.seed] = o
    rows = results_table(study, runs, duration)
    if oracle:
        last = (max(0.0, duration - 1000.0), duration)
        row: dict[str, Any] = {"config": "oracle (floor)", "seeds": len(oracle)}
        t = next(iter(next(iter(runs.values())).values()))["time_s"]
        for key in _LAST_1000_S:
            v = np.array([_window_mean(t[: len(o[key])], o[key], *last) for o in oracle.values()])
            row[f"{key}_last_1000_s_mean"] = float(v.mean())
            row[f"{key}_last_1000_s_std"] = float(v.std())
        for lo, hi in WINDOWS_S:
            if lo < duration and c_run in CUTOFFS_M:
                key = f"ospa_c{c_run:g}"
                v = np.array([_window_mean(t[: len(o[key])], o[key], lo, min(hi, duration))
                              for o in oracle.values()])
                row[f"ospa_{lo:g}_{min(hi, duration):g}_s_mean"] = float(v.mean())
                row[f"ospa_{lo:g}_{min(hi, duration):g}_s_std"] = float(v.std())
        rows.append(row)
    _write_csv(out / "results.csv", rows)
    (out / "results.md").write_text(_results_markdown(study, rows, duration, c_run, sorted(commits)))
    if runs:
        _plot_ospa(study, runs, oracle, c_run, out / "fig4.png")
        _plot_explored(study, runs, out / "explored.png")
    return rows


def _code_of(folder: Path) -> str:
    """The code a run ran, from its summary: a commit (``+modified`` if the checkout had changes), or ``unknown``."""
    try:
        code = json.loads((folder / "summary.json").read_text()).get("code") or {}
    except (OSError, ValueError):
        code = {}
    commit = code.get("commit")
    return "unknown" if not commit else commit[:12] + ("+modified" if code.get("modified") else "")


def _write_csv(path: Path, rows: list[dict]) -> None:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def _pm(row: dict, key: str, digits: int = 3) -> str:
    m, s = row.get(f"{key}_mean"), row.get(f"{key}_std")
    if m is None or (isinstance(m, float) and math.isnan(m)):
        return "never" if row.get(f"{key}_missing") else "-"
    missing = row.get(f"{key}_missing", 0)
    return f"{m:.{digits}f} ± {s:.{digits}f}" + (f" ({missing} never)" if missing else "")


def _results_markdown(study: Study, rows: list[dict], duration: float, c_run: float | None,
                      commits: list[str] = ()) -> str:
    windows = [(lo, min(hi, duration)) for lo, hi in WINDOWS_S if lo < duration]
    lines = [f"# Study {study.name}", "", study.description, "",
             f"Code of the runs: {', '.join(commits) or 'none complete'}.", "",
             f"Mean ± standard deviation over seeds. OSPA with p = 1; the windows at c = "
             f"{'-' if c_run is None else format(c_run, 'g')} m (the runs' "
             f"own), then the last 1000 s at each c, recomputed from targets.csv, and its localisation and "
             f"cardinality parts at c = {SPLIT_C_M:g} m (they add up). The oracle sees every target "
             "in every step with the same noise and filters each with a Kalman filter on its true "
             "associations.", ""]
    head = (["configuration", "seeds"] + [f"OSPA {lo:g}-{hi:g} s" for lo, hi in windows]
            + [f"last 1000 s, c = {c:g} m" for c in CUTOFFS_M]
            + [f"of which localisation / cardinality (c = {SPLIT_C_M:g} m)", "final estimated / true",
               "99 % explored [s]"])
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["config"], str(r["seeds"])]
        cells += [_pm(r, f"ospa_{lo:g}_{hi:g}_s") for lo, hi in windows]
        cells += [_pm(r, f"ospa_c{c:g}_last_1000_s") for c in CUTOFFS_M]
        loc, card = r.get("ospa_loc_last_1000_s_mean"), r.get("ospa_card_last_1000_s_mean")
        cells.append("-" if loc is None else f"{loc:.3f} / {card:.3f}")
        est = r.get("final_estimated_mean")
        cells.append("-" if est is None else f"{est:.1f} / {r['final_true_mean']:.1f}")
        cells.append(_pm(r, "time_to_99pct_explored_s", 0))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_ospa(study: Study, runs, oracle, c_run, path: Path) -> None:
    plt = _pyplot()
    panels = study.panels
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), sharey=True, squeeze=False)
    colours = ["black", "tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple"]
    for ax, panel in zip(axes[0], panels):
        labels = panel.get("labels", panel["configs"])
        for k, (c, label) in enumerate(zip(panel["configs"], labels)):
            per_seed = runs.get(c)
            if not per_seed:
                continue
            n = min(len(r["time_s"]) for r in per_seed.values())
            t = next(iter(per_seed.values()))["time_s"][:n]
            dt = float(t[1] - t[0]) if n > 1 else 1.0
            ys = np.array([smooth(r["ospa_m"][:n], dt) for r in per_seed.values()])
            col = colours[k % len(colours)]
            ax.plot(t, ys.mean(axis=0), color=col, lw=1.4 if k == 0 else 1.0, label=f"{label} ({_seeds(len(ys))})")
            ax.fill_between(t, ys.min(axis=0), ys.max(axis=0), color=col, alpha=0.15, lw=0)
        if oracle and c_run in CUTOFFS_M:
            key = f"ospa_c{c_run:g}"
            n = min(len(o[key]) for o in oracle.values())
            floor = np.mean([smooth(o[key][:n], 1.0) for o in oracle.values()], axis=0)
            ax.plot(np.arange(n) * dt, floor, "--", color="grey", lw=1.0, label="oracle (floor)")
        ax.set_title(panel.get("title", ""))
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel(f"OSPA [m] (c = {c_run:g} m, p = 1, {SMOOTHING_S:g} s average)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_explored(study: Study, runs, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for c in study.configs:
        per_seed = runs.get(c)
        if not per_seed:
            continue
        n = min(len(r["time_s"]) for r in per_seed.values())
        t = next(iter(per_seed.values()))["time_s"][:n]
        ax.plot(t, np.mean([r["explored"][:n] for r in per_seed.values()], axis=0),
                color="black" if c == next(iter(study.configs)) else None, label=f"{c} ({_seeds(len(per_seed))})")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("explored fraction (mean over seeds)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
