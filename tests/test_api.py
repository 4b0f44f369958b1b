"""The Python API (deploy/api.py): a scenario, a run on either engine, its results as arrays."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from deploy import api
from protocol.errors import ConfigError


def _small():
    return api.scenario(mission={"map": "procedural:3", "robots": 3, "targets": 4, "duration_s": 20, "seed": 5,
                                 "log_every_steps": 50})


def test_a_run_gives_its_files_back_as_arrays(tmp_path):
    res = api.run(_small(), tmp_path / "run")
    with (tmp_path / "run" / "metrics.csv").open() as f:  # read independently
        rows = list(csv.DictReader(f))
    assert len(rows) == res.summary["steps_evaluated"] == 20
    assert np.array_equal(res.metrics["step"], np.arange(20))
    assert np.allclose(res.metrics["ospa_m"], [float(r["ospa_m"]) for r in rows])
    for step in (0, 7, 19):
        row = rows[step]
        assert res.truth(step).shape == (int(row["true_targets"]), 2)
        assert res.estimates(step).shape == (int(row["estimated_targets"]), 2)
    assert res.truth(0).shape[0] == 4
    again = api.load(tmp_path / "run")
    assert again.summary == res.summary and all(np.array_equal(again.metrics[k], res.metrics[k]) for k in res.metrics)
    with pytest.raises(ConfigError, match="not evaluated"):
        res.truth(20)


@pytest.mark.process
def test_both_engines_give_the_same_arrays(tmp_path):
    mem = api.run(_small(), tmp_path / "mem", engine="inmemory")
    proc = api.run(_small(), tmp_path / "proc", engine="processes")
    assert proc.summary["engine"] == "processes" and mem.summary["engine"] == "inmemory"
    for k in ("ospa_m", "explored_fraction", "estimated_targets", "phd_mass"):
        assert np.array_equal(mem.metrics[k], proc.metrics[k]), k
    assert np.array_equal(mem.estimates(19), proc.estimates(19))


def test_bad_requests_are_refused_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="engine"):
        api.run(_small(), tmp_path / "x", engine="gpu")
    with pytest.raises(ConfigError, match="takes no"):
        api.run(_small(), tmp_path / "x", viewer=True)
    with pytest.raises(ConfigError, match="not the folder of a run"):
        api.load(tmp_path / "nothing")
    with pytest.raises(ConfigError):
        api.scenario(mission={"robots": -1})
