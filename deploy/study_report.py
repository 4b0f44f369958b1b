"""The report of a study (``scout experiment``): its results table, in CSV and markdown, and its figures.

:func:`summarise` reads the series (:mod:`deploy.study_series`) of every
complete run and writes ``results.csv``, ``results.md``, ``<study>.png``
(``fig4.png`` for the paper's; panels of mean OSPA over the seeds, 20 s moving average, spread across
seeds as a band, the oracle's floor dashed) and ``explored.png``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from deploy import scenario as scen
from deploy.study import RunSpec, Study, is_complete
from deploy.study_series import CUTOFFS_M, OSPA_SERIES, SPLIT_C_M, load_series

#: Windows [s] of the results table (those that fit in the mission).
WINDOWS_S = ((0, 500), (500, 1000), (1000, 2000), (2000, 3000), (3000, 4000))
#: Moving average of the figure [s] (the paper's 20 s smoothing).
SMOOTHING_S = 20.0


def summarise(study: Study, specs: list[RunSpec], out: Path) -> list[dict]:
    """Write results.csv, results.md, <study name>.png and explored.png for the complete runs of ``specs``."""
    runs: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    oracle: dict[int, dict[str, np.ndarray]] = {}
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
        rows.append(_oracle_row(runs, oracle, duration, c_run))
    _write_csv(out / "results.csv", rows)
    (out / "results.md").write_text(_results_markdown(study, rows, duration, c_run, sorted(commits)))
    if runs:
        _plot_ospa(study, runs, oracle, c_run, out / f"{study.name}.png")
        _plot_explored(study, runs, out / "explored.png")
    return rows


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
            for key in OSPA_SERIES:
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


def _oracle_row(runs: dict[str, dict[int, dict[str, np.ndarray]]], oracle: dict[int, dict[str, np.ndarray]],
                duration: float, c_run: float | None) -> dict:
    """The oracle's row of the results table: mean and standard deviation over its seeds, the last 1000 s at
    each cut-off and, at the runs' own c, the windows."""
    last = (max(0.0, duration - 1000.0), duration)
    row: dict[str, Any] = {"config": "oracle (floor)", "seeds": len(oracle)}
    t = next(iter(next(iter(runs.values())).values()))["time_s"]
    for key in OSPA_SERIES:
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
    return row


def _window_mean(t: np.ndarray, y: np.ndarray, lo: float, hi: float) -> float:
    sel = (t >= lo) & (t < hi)
    return float(y[sel].mean()) if sel.any() else math.nan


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


def smooth(y: np.ndarray, dt_s: float, window_s: float = SMOOTHING_S) -> np.ndarray:
    """Trailing moving average over ``window_s`` (shorter at the start)."""
    n = max(1, int(round(window_s / dt_s)))
    c = np.cumsum(np.insert(np.asarray(y, dtype=float), 0, 0.0))
    k = np.arange(1, len(y) + 1)
    lo = np.maximum(0, k - n)
    return (c[k] - c[lo]) / (k - lo)
