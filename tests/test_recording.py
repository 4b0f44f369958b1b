"""The robot's recording layers: per-step rows sent in columns hold what one log per step would."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun.chunk as rc

from agents.core import StepResult
from protocol.io import recording
from protocol.grid import GridGeometry
from protocol.messages import MotionCommand, TargetEstimates


def _result(step: int, n_est: int) -> StepResult:
    est = np.arange(2 * n_est, dtype=float).reshape(-1, 2) + step
    return StepResult(step=step, command=MotionCommand(step=step, robot=3, waypoint_m=np.zeros(2)),
                      estimates=TargetEstimates(step=step, sender=3, positions_m=est, weights=np.ones(n_est)),
                      strategy=1 + step % 3, goal_m=np.array([step, 1.0]), beta_m=1.0, nusc_U=0.0,
                      links=(), neighbours=())


def test_robot_log_rows_are_the_steps_added(tmp_path):
    g = GridGeometry(0.5, (0.0, 0.0), (20, 30))
    path = tmp_path / "r.rrd"
    rec = recording.open_recording("test-run", str(path))
    log = recording.RobotLog(rec, g, 3)
    counts = [0, 2, 1, 3, 0, 1, 2]
    for step, n in enumerate(counts):
        layers = None
        if step == 4:
            layers = {"own": np.ones(g.shape, bool), "frontier": np.array([5]), "fov": np.array([1, 2]),
                      "phd": np.full(g.shape, 0.5)}
        log.add(np.array([step * 0.5, 2.0]), _result(step, n), float(step), layers)
        if step == 3:
            log.flush()  # two flushes: rows must not be lost or repeated
    log.flush()
    log.flush()  # an empty flush sends nothing
    recording.close_recording(rec)
    chunks = list(rc.RrdReader(str(path)).stream())
    by = {}
    for ch in chunks:
        by.setdefault(str(ch.entity_path), []).append(ch)
    temporal = lambda p: sum(ch.num_rows for ch in by[p] if not ch.is_static)  # noqa: E731
    static = lambda p: sum(ch.num_rows for ch in by[p] if ch.is_static)  # noqa: E731
    for p in ("/robots/3/pose", "/robots/3/goal", "/robots/3/estimates", "/robots/3/strategy"):
        assert temporal(p) == len(counts), p
    for p in ("/robots/3/pose", "/robots/3/goal", "/robots/3/estimates"):
        assert static(p) == 1, p
    assert temporal("/robots/3/phd") == 1 and temporal("/robots/3/fov") == 1
    # The estimates column keeps each step's points together: the row of step k has counts[k] points.
    rows = pa.Table.from_batches([ch.to_record_batch() for ch in by["/robots/3/estimates"] if not ch.is_static])
    pos_col = next(c for c in rows.column_names if "positions" in c.lower())
    step_col = next(c for c in rows.column_names if c == "step" or c.endswith(":step") or c.endswith("step"))
    got = {int(s): len(p) if p is not None else 0 for s, p in zip(rows[step_col].to_pylist(), rows[pos_col].to_pylist())}
    assert got == dict(enumerate(counts))
