"""scout bench scale: the buildings grown with the fleet, the end of the exploration phase, and a smoke run."""

from __future__ import annotations

import csv

import numpy as np

from deploy import scale
from world.building import builtin_map


def test_the_building_keeps_the_paper_mission_s_free_area_per_robot():
    for robots in (10, 50, 200):
        spec = scale.building_for(robots, seed=0)
        grid = builtin_map(spec, resolution_m=1.0)
        per_robot = float(np.sum(grid.reachable_free())) / robots
        assert 0.7 * scale.FREE_AREA_PER_ROBOT_M2 < per_robot < 1.3 * scale.FREE_AREA_PER_ROBOT_M2, (spec, per_robot)


def test_the_exploration_phase_ends_at_the_threshold_or_on_a_plateau():
    rising = list(np.linspace(0.0, 0.9, 200))
    assert not scale.exploration_over(rising, 0.95)
    assert scale.exploration_over(rising + [0.96], 0.95)
    plateau = rising + [0.9] * scale.PLATEAU_STEPS
    assert not scale.exploration_over(plateau[:-1], 0.95) and scale.exploration_over(plateau, 0.95)
    assert not scale.exploration_over([0.1] * scale.PLATEAU_STEPS, 0.95)  # too early to call a plateau


def test_a_small_scale_run_writes_its_table_and_plot(tmp_path, capsys):
    assert scale.main([4], ["inmemory"], seed=0, explored=0.9, window=3, max_steps=400, out=tmp_path,
                      agents_per_process=1) == 0
    rows = list(csv.DictReader((tmp_path / "scale.csv").read_text().splitlines()))
    assert len(rows) == 1 and rows[0]["engine"] == "inmemory" and int(rows[0]["robots"]) == 4
    assert float(rows[0]["cpu_ms"]) > 0 and float(rows[0]["kb"]) > 0 and float(rows[0]["links"]) >= 1
    assert float(rows[0]["kb:robot_state"]) > 0 and (tmp_path / "scale.png").stat().st_size > 1000
    assert "| inmemory | 4 |" in capsys.readouterr().out
