"""The series of a study's runs: what each complete run contributes to ``scout experiment``, and its cache.

Each complete run's result for the study is its ``series.csv.gz``
(:func:`load_series`): per step, the run's own OSPA, the explored fraction,
the true and estimated counts, the OSPA recomputed from ``targets.csv`` at
c = 1, 5 and 10 m (p = 1) with its two parts at c = 10 m, and the same for
the oracle (:mod:`world.oracle`) on the run's true tracks. It is small
(about 100 KB for 4000 steps), so a study's folders can be kept, or
committed, without their ``metrics.csv`` and ``targets.csv``:
``scenario.toml``, ``summary.json`` and ``series.csv.gz`` are enough to
resume and to summarise. Its first line names the scenario it is the
series of (its SHA-256); a series of another scenario is computed again
from the raw outputs, or refused when they are gone.
"""

from __future__ import annotations

import csv
import gzip
import hashlib
import io
from pathlib import Path

import numpy as np

from deploy import scenario as scen
from protocol.errors import ConfigError
from world.metrics import ospa, ospa_components
from world.oracle import oracle_estimates

#: OSPA cut-offs [m] recomputed from targets.csv (p = 1).
CUTOFFS_M = (1.0, 5.0, 10.0)
#: The cut-off [m] at which the last 1000 s's OSPA is also split into its localisation and cardinality parts
#: (p = 1, so the two add up to the OSPA): how far a configuration is from the floor, and why.
SPLIT_C_M = 10.0
#: The OSPA series recomputed from targets.csv: at each of CUTOFFS_M, and its two parts at SPLIT_C_M. The
#: oracle has these; the results table averages them over the last 1000 s.
OSPA_SERIES = tuple(f"ospa_c{c:g}" for c in CUTOFFS_M) + ("ospa_loc", "ospa_card")

#: A run's series file, and its columns with their printed digits (OSPA to 0.1 mm).
SERIES = "series.csv.gz"
_SERIES_COLUMNS = {"time_s": 3, "ospa_m": 4, "explored": 6, "true": 0, "estimated": 0,
                   **{f"{w}{k}": 4 for w in ("", "oracle_") for k in OSPA_SERIES}}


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


def truth_tracks(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The true tracks of ``targets.csv``: id -> (times (T,), positions (T, 2))."""
    tracks: dict[int, list] = {}
    for r in csv.DictReader(path.read_text().splitlines()):
        if r["kind"] == "truth":
            tracks.setdefault(int(r["id"]), []).append((float(r["time_s"]), float(r["x_m"]), float(r["y_m"])))
    return {i: (np.array([p[0] for p in v]), np.array([p[1:] for p in v])) for i, v in tracks.items()}


def oracle_series(folder: Path, sc: scen.Scenario, times: np.ndarray) -> dict[str, np.ndarray]:
    """OSPA of the oracle over a run's true tracks at ``times`` (the series of :func:`read_run`), seeded by
    the run's seed."""
    tracks = truth_tracks(folder / "targets.csv")
    est = oracle_estimates(tracks, sc.world.noise_var_m2, sc.world.dt_s, np.random.default_rng([sc.mission.seed, 4]))
    truth, _ = targets_by_time(folder / "targets.csv")
    return _ospa_series(times, truth, est)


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
        _write_series(folder, path, scenario)
    return _read_series(path)


def _write_series(folder: Path, path: Path, scenario: str) -> None:
    """Compute a run's series from its raw outputs and write it to ``path``, headed by ``scenario`` (the
    SHA-256 of its scenario.toml)."""
    run = read_run(folder)
    oracle = oracle_series(folder, scen.load(folder / "scenario.toml"), run["time_s"])
    table = {**{k: run[k] for k in _SERIES_COLUMNS if not k.startswith("oracle_")},
             **{f"oracle_{k}": oracle[k] for k in OSPA_SERIES}}
    text = io.StringIO()
    text.write(f"# scenario sha256 {scenario}\n" + ",".join(_SERIES_COLUMNS) + "\n")
    for row in zip(*(table[k] for k in _SERIES_COLUMNS)):
        text.write(",".join(f"{v:.{d}f}" if d else str(int(v)) for v, d in zip(row, _SERIES_COLUMNS.values()))
                   + "\n")
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(gzip.compress(text.getvalue().encode(), mtime=0))
    tmp.replace(path)  # whole or absent: a run cut short mid-write leaves no half series


def _read_series(path: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The series file ``path`` as ``(run, oracle)``."""
    rows = list(csv.DictReader(_series_text(path).splitlines()[1:]))
    try:
        cols = {k: np.array([float(r[k]) for r in rows]) for k in _SERIES_COLUMNS}
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{path} is not a series of this version (column or value {e})", "series") from None
    for k in ("true", "estimated"):
        cols[k] = cols[k].astype(int)
    run = {k: v for k, v in cols.items() if not k.startswith("oracle_")}
    return run, {k: cols[f"oracle_{k}"] for k in OSPA_SERIES}


def _series_text(path: Path) -> str:
    try:
        return gzip.decompress(path.read_bytes()).decode()
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path} is not a gzipped series: {e}", "series") from None
