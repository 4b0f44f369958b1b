"""Studies (``scout experiment``) and the in-memory engine they can run on."""

from __future__ import annotations

import csv
import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

RUN = [sys.executable, "-m", "deploy.cli", "run", "--map", "procedural:3", "--robots", "5", "--targets", "4",
       "--duration", "60", "--seed", "1", "--d-f", "15"]


@pytest.mark.process
def test_the_in_memory_engine_writes_the_same_metrics_and_targets_as_the_processes(tmp_path):
    """Same scenario, both engines: byte-identical metrics.csv and targets.csv, on a short mission in
    which robots explore, cover and track."""
    outs = {}
    for engine in ("processes", "inmemory"):
        outs[engine] = tmp_path / engine
        res = subprocess.run([*RUN, "--engine", engine, "--out", str(outs[engine])], capture_output=True,
                             text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
    for name in ("metrics.csv", "targets.csv", "scenario.toml"):
        assert (outs["processes"] / name).read_bytes() == (outs["inmemory"] / name).read_bytes(), name
    rows = list(csv.DictReader((outs["inmemory"] / "metrics.csv").read_text().splitlines()))
    assert len(rows) == 60
    for column in ("robots_explore", "robots_cover", "robots_track"):
        assert any(int(r[column]) > 0 for r in rows), column
    assert any(float(r["ospa_m"]) < 10.0 for r in rows)  # targets were seen and estimated
    import json

    audit = json.loads((outs["inmemory"] / "summary.json").read_text())
    assert audit["neighbour_audit"]["steps_checked"] == 10 and audit["neighbour_audit"]["messages_checked"] > 100
    assert audit["neighbour_violations"] == 0


STUDY = ["fig4", "--configs", "full,voronoi", "--seeds", "0,1", "--duration", "60", "--robots", "4",
         "--engine", "inmemory"]


def _experiment(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", "experiment", *args], capture_output=True, text=True,
                          timeout=900)


def test_a_shortened_study_writes_every_output_and_a_second_call_runs_nothing_again(tmp_path):
    from deploy.study_series import load_series, read_run

    out = tmp_path / "study"
    res = _experiment(*STUDY, "--out", str(out), "--jobs", "2")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "4/4 runs" in res.stdout
    for name in ("results.md", "results.csv", "fig4.png", "explored.png"):
        assert (out / name).stat().st_size > 0, name
    for config in ("full", "voronoi"):
        for seed in (0, 1):
            run = out / config / f"seed{seed}"
            for name in ("metrics.csv", "targets.csv", "summary.json", "scenario.toml", "series.csv.gz"):
                assert (run / name).exists(), (run, name)
            assert len((run / "metrics.csv").read_text().splitlines()) == 61
            series, floor = load_series(run)  # the run's result for the study, to 0.1 mm of OSPA
            raw = read_run(run)
            for key in ("ospa_m", "ospa_c1", "ospa_c10", "ospa_loc", "explored"):
                np.testing.assert_allclose(series[key], raw[key], rtol=0, atol=6e-5)
            assert np.array_equal(series["estimated"], raw["estimated"]) and len(floor["ospa_c10"]) == 60
    md = (out / "results.md").read_text()
    assert "| full | 2 |" in md and "| voronoi | 2 |" in md and "| oracle (floor) | 2 |" in md
    rows = list(csv.DictReader((out / "results.csv").read_text().splitlines()))
    assert [r["config"] for r in rows] == ["full", "voronoi", "oracle (floor)"]
    for r in rows:  # p = 1: the two parts add up to the OSPA at c = 10 m
        parts = float(r["ospa_loc_last_1000_s_mean"]) + float(r["ospa_card_last_1000_s_mean"])
        assert parts == pytest.approx(float(r["ospa_c10_last_1000_s_mean"]), rel=1e-5), r
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/seed*/*")}
    again = _experiment(*STUDY, "--out", str(out), "--jobs", "2")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "4 of 4 runs already complete: not run again" in again.stdout and "/4 runs (" not in again.stdout
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/seed*/*")} == stamps
    # Kept without their raw outputs (as a study is committed), the runs still resume and summarise the same.
    md = (out / "results.md").read_text()
    for p in [*out.glob("*/seed*/metrics.csv"), *out.glob("*/seed*/targets.csv")]:
        p.unlink()
    (out / "results.md").unlink()
    stripped = _experiment(*STUDY, "--out", str(out), "--jobs", "2")
    assert "4 of 4 runs already complete" in stripped.stdout and (out / "results.md").read_text() == md
    assert "Code of the runs: " in md and "none complete" not in md
    # Summarise only: nothing runs, even for a run that is not complete (here: a third seed).
    only = _experiment(*[("0,1,2" if a == "0,1" else a) for a in STUDY], "--out", str(out), "--summarise-only")
    assert only.returncode == 0 and "4 of 6 runs complete: summarising those" in only.stdout, only.stdout
    assert not (out / "full" / "seed2").exists() and (out / "results.md").read_text() == md
    # A different scenario is a different result: a run is complete only for the very scenario it ran.
    shorter = _experiment("fig4", "--configs", "full", "--seeds", "0", "--duration", "30", "--robots", "4",
                          "--engine", "inmemory", "--out", str(out))
    assert shorter.returncode == 0 and "1/1 runs (0 already complete)" in shorter.stdout, shorter.stdout
    assert len(load_series(out / "full" / "seed0")[0]["time_s"]) == 30  # its own series, not the earlier run's


def test_a_study_on_a_dask_cluster_writes_the_same_runs(tmp_path):
    from dask.distributed import LocalCluster

    from deploy.study import load_study, plan, study_path
    from deploy.study_runner import run_study

    study = load_study(study_path("fig4"))
    mission = dict(duration_s=30.0, robots=4)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        specs = plan(study, tmp_path / "dask", seeds=[0, 1], configs=["full"], mission=mission, engine="inmemory")
        lines: list[str] = []
        done = run_study(specs, dask_address=cluster.scheduler_address, report=lines.append)
        assert [r["ok"] for r in done] == [True, True] and len(lines) == 2
        assert run_study(specs, dask_address=cluster.scheduler_address, report=lines.append) == []
    local = plan(study, tmp_path / "local", seeds=[0], configs=["full"], mission=mission, engine="inmemory")
    assert [r["ok"] for r in run_study(local, jobs=1, report=lambda _: None)] == [True]
    for name in ("metrics.csv", "targets.csv", "scenario.toml"):
        assert (Path(specs[0].out) / name).read_bytes() == (Path(local[0].out) / name).read_bytes()


def _ospa_by_permutation(x: np.ndarray, y: np.ndarray, c: float) -> tuple[float, float, float]:
    """OSPA (p = 1) straight from its definition, by brute force over every assignment: (total, loc, card)."""
    if len(x) > len(y):
        x, y = y, x
    m, n = len(x), len(y)
    if n == 0:
        return 0.0, 0.0, 0.0
    best = min(sum(min(c, float(np.linalg.norm(x[i] - y[perm[i]]))) for i in range(m))
               for perm in itertools.permutations(range(n), m))
    return (best + c * (n - m)) / n, best / n, c * (n - m) / n


def test_ospa_at_each_cutoff_from_targets_csv_matches_its_definition(tmp_path):
    from deploy.study_series import CUTOFFS_M, SPLIT_C_M, read_run

    rng = np.random.default_rng(3)
    rows = ["time_s,kind,id,x_m,y_m"]
    metrics = ["time_s,step,ospa_m,explored_fraction,true_targets,estimated_targets,robots_explore,"
               "robots_cover,robots_track,phd_mass"]
    expected = {c: [] for c in CUTOFFS_M}
    split = []
    for k in range(6):
        truth = rng.uniform(0, 12, (int(rng.integers(0, 5)), 2)).round(4)
        est = rng.uniform(0, 12, (int(rng.integers(0, 5)), 2)).round(4)
        rows += [f"{k:.3f},truth,{i},{p[0]:.4f},{p[1]:.4f}" for i, p in enumerate(truth)]
        rows += [f"{k:.3f},estimate,0.{i},{p[0]:.4f},{p[1]:.4f}" for i, p in enumerate(est)]
        metrics.append(f"{k:.3f},{k},0,0,{len(truth)},{len(est)},0,0,0,0")
        for c in CUTOFFS_M:
            expected[c].append(_ospa_by_permutation(truth, est, c)[0])
        split.append(_ospa_by_permutation(truth, est, SPLIT_C_M)[1:])
    (tmp_path / "targets.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "metrics.csv").write_text("\n".join(metrics) + "\n")
    got = read_run(tmp_path)
    for c in CUTOFFS_M:
        np.testing.assert_allclose(got[f"ospa_c{c:g}"], expected[c], rtol=0, atol=1e-12)
    assert any(0 < e < c for c in CUTOFFS_M for e in expected[c])  # not only empty or cut-off sets
    # the localisation and cardinality parts at SPLIT_C_M
    np.testing.assert_allclose(np.c_[got["ospa_loc"], got["ospa_card"]], split, rtol=0, atol=1e-12)
    assert any(lo > 0 and ca > 0 for lo, ca in split)


def test_the_oracle_filters_each_true_track_below_its_measurement_noise():
    from world.oracle import oracle_estimates

    t = np.arange(200.0)
    tracks = {7: (t, np.c_[1.0 + 0.8 * t, 5.0 - 0.3 * t]), 9: (t[50:], np.c_[np.full(150, 20.0), np.full(150, 3.0)])}
    est = oracle_estimates(tracks, 0.25, 1.0, np.random.default_rng(0))
    assert len(est[10.0]) == 1 and len(est[60.0]) == 2  # a track counts from its first step
    err = [np.linalg.norm(est[s][0] - tracks[7][1][int(s)]) for s in t[100:]]
    raw = 0.5 * np.sqrt(np.pi / 2)  # mean distance of a measurement from the truth (sigma = 0.5 m)
    assert 0.0 < np.mean(err) < 0.8 * raw


def test_the_oracle_with_misses_predicts_through_them():
    """p_d = 0: no measurement after the first, so a target at rest keeps the first measurement as its
    estimate (velocity 0 a priori); p_d = 0.8: a moving target's mean error is above the one with every
    measurement, and still below a raw measurement's (it coasts at its estimated velocity)."""
    from world.oracle import oracle_estimates

    t = np.arange(100.0)
    rest = {3: (t, np.c_[np.full(100, 4.0), np.full(100, 2.0)])}
    rng = np.random.default_rng(5)
    z0 = np.array([4.0, 2.0]) + rng.normal(0.0, 0.5, (100, 2))[0]
    est = oracle_estimates(rest, 0.25, 1.0, np.random.default_rng(5), p_d=0.0)
    for s in t:
        np.testing.assert_allclose(est[s][0], z0, atol=1e-12)
    moving = {7: (t, np.c_[1.0 + 0.8 * t, 5.0 - 0.3 * t])}
    full = oracle_estimates(moving, 0.25, 1.0, np.random.default_rng(1))
    missed = oracle_estimates(moving, 0.25, 1.0, np.random.default_rng(1), p_d=0.8)
    err = {name: np.mean([np.linalg.norm(e[s][0] - moving[7][1][int(s)]) for s in t[50:]])
           for name, e in (("full", full), ("missed", missed))}
    raw = 0.5 * np.sqrt(np.pi / 2)  # mean distance of a measurement from the truth
    assert err["full"] < err["missed"] < raw, err


def test_a_series_that_is_not_the_runs_own_is_refused_by_name(tmp_path):
    from deploy.study_series import SERIES, load_series
    from protocol.errors import ConfigError

    (tmp_path / "scenario.toml").write_text("[mission]\nseed = 1\n")
    with pytest.raises(ConfigError, match="has neither series.csv.gz nor the metrics.csv and targets.csv"):
        load_series(tmp_path)
    (tmp_path / SERIES).write_bytes(b"not gzip")
    with pytest.raises(ConfigError, match="not a gzipped series"):
        load_series(tmp_path)
    import gzip

    (tmp_path / SERIES).write_bytes(gzip.compress(b"# scenario sha256 0000\ntime_s\n"))
    with pytest.raises(ConfigError, match="another scenario.*targets.csv is gone"):
        load_series(tmp_path)


@pytest.mark.parametrize("fault", ["freeze:1@3:5", "drop:0.1", "delay:50", "duplicate:0.1", "corrupt:0.1"])
def test_the_in_memory_engine_refuses_the_faults_that_need_processes_or_a_network(tmp_path, fault):
    from deploy import scenario as scen
    from deploy.inmemory import run_inmemory
    from protocol.errors import ConfigError

    sc = scen.from_dict({"mission": dict(map="procedural:3", robots=3, targets=2, duration_s=5.0),
                         "faults": {"inject": ["kill:0@2", fault]}})
    with pytest.raises(ConfigError, match="kills only"):
        run_inmemory(sc, tmp_path / "out")
    assert not (tmp_path / "out" / "metrics.csv").exists()
