"""The recording's layers, read back from the file: rows, images and placements in metres, the blueprint."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun.chunk as rc

from agents.core import StepResult
from protocol.grid import FREE, OCCUPIED, UNKNOWN, GridGeometry
from protocol.io import recording
from protocol.messages import GroundTruth, MotionCommand, TargetEstimates

GEOMETRY = GridGeometry(0.5, (1.0, -2.0), (6, 8))  # a lower-left corner off the origin, cells of half a metre


def _result(step: int, n_est: int) -> StepResult:
    est = np.arange(2 * n_est, dtype=float).reshape(-1, 2) + step
    return StepResult(step=step, command=MotionCommand(step=step, robot=3, waypoint_m=np.zeros(2)),
                      estimates=TargetEstimates(step=step, sender=3, positions_m=est, weights=np.ones(n_est)),
                      strategy=1 + step % 3, goal_m=np.array([step, 1.0]), beta_m=1.0, nusc_U=0.0,
                      links=(), neighbours=())


def _read(path) -> dict[str, list[tuple[int | None, dict]]]:
    """Entity path -> its rows in the file: (step, or None for a static row; {component: value})."""
    out: dict[str, list] = {}
    for ch in rc.RrdReader(str(path)).stream():
        rb = ch.to_record_batch()
        names = [n for n in rb.schema.names if ":" in n]  # components (not row ids or timelines)
        steps = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * ch.num_rows
        cols = {n: rb.column(n).to_pylist() for n in names}
        for k in range(ch.num_rows):
            out.setdefault(str(ch.entity_path), []).append(
                (steps[k], {n: cols[n][k] for n in names if cols[n][k] is not None}))
    return out


def _merged(rows: list[tuple[int | None, dict]], step: int | None) -> dict:
    """The components of the rows of ``step`` (None: the static rows), merged."""
    got: dict = {}
    for s, comps in rows:
        if s == step:
            got.update(comps)
    return got


def _image(comps: dict, kind: str) -> np.ndarray:
    """The image of archetype ``kind`` in a row: ``(h, w)`` of its integer type, or ``(h, w, 4)`` for RGBA bytes."""
    fmt = comps[f"{kind}:format"][0]
    h, w = fmt["height"], fmt["width"]
    buf = bytes(comps[f"{kind}:buffer"][0])
    per_pixel = len(buf) // (h * w)
    if kind == "Image":
        return np.frombuffer(buf, np.uint8).reshape(h, w, per_pixel)
    return np.frombuffer(buf, {1: np.uint8, 2: np.uint16}[per_pixel]).reshape(h, w)


def _placement(comps: dict) -> tuple[list[float], list[float]]:
    return comps["Transform3D:translation"][0], comps["Transform3D:scale"][0]


def _flat(geometry: GridGeometry, ixy) -> int:
    return int(geometry.flat(np.array(ixy)))


def test_robot_log_rows_are_the_steps_added_in_metres(tmp_path):
    g = GEOMETRY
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
    # The heavy layers of step 4: the cell and the PHD (an image and its placement), the path so far.
    rows = _read(path)
    for p in ("/robots/3/cell", "/robots/3/phd", "/robots/3/trajectory", "/robots/3/frontiers"):
        assert {s for s, _ in rows[p] if s is not None} == {4}, p
    assert "/robots/3/fov" not in rows
    assert _merged(rows["/robots/3/trajectory"], 4)["LineStrips2D:strips"] == [[[k * 0.5, 2.0] for k in range(5)]]
    # Positions are the metres given, not pixels: the pose of step k is (k / 2, 2).
    for s, comps in rows["/robots/3/pose"]:
        if s is not None:
            assert comps["Points2D:positions"] == [[s * 0.5, 2.0]]
    assert _merged(rows["/robots/3/frontiers"], 4)["Points2D:positions"] == [
        list(g.cell_to_world(np.array(g.unflat(np.array(5)))))]
    # The estimates column keeps each step's rings together: the row of step k has counts[k] centres.
    rows = pa.Table.from_batches([ch.to_record_batch() for ch in by["/robots/3/estimates"] if not ch.is_static])
    pos_col = next(c for c in rows.column_names if "centers" in c.lower())
    step_col = next(c for c in rows.column_names if c == "step" or c.endswith(":step") or c.endswith("step"))
    got = {int(s): len(p) if p is not None else 0 for s, p in zip(rows[step_col].to_pylist(), rows[pos_col].to_pylist())}
    assert got == dict(enumerate(counts))


def test_the_cell_is_a_segmentation_by_owner_cropped_and_placed_in_metres(tmp_path):
    g = GEOMETRY
    own = np.zeros(g.shape, bool)
    own[1, 2:6] = True  # an L: rows 1..3, columns 2..5
    own[2:4, 2] = True
    phd = np.zeros(g.shape)
    phd[1, 3] = 0.5
    phd[1, 4] = recording.PHD_MIN / 10  # held, but below the heat map's range
    phd[5, 7] = 0.9  # outside the cell: not this robot's to show
    states = np.full(g.shape, UNKNOWN, np.int8)
    states[:, :4] = FREE
    states[0, :] = OCCUPIED
    path = tmp_path / "c.rrd"
    rec = recording.open_recording("test-run", str(path))
    recording.RobotLog(rec, g, 7)
    recording.set_time(rec, 20, 20.0)
    recording.log_layers(rec, g, 7, {"own": own, "frontier": np.array([], np.int64), "phd": phd, "known": states})
    recording.set_time(rec, 40, 40.0)
    recording.log_layers(rec, g, 7, {"own": np.zeros(g.shape, bool), "frontier": np.array([], np.int64), "phd": phd})
    recording.close_recording(rec)
    rows = _read(path)

    cell = _merged(rows["/robots/7/cell"], 20)
    img = _image(cell, "SegmentationImage")
    assert img.shape == (3, 4)  # the cell's bounding box, row 0 at its lower edge
    assert np.array_equal(img == 7, own[1:4, 2:6])  # the class id is the owner's id, in its cell
    assert np.all(img[~own[1:4, 2:6]] == recording.NO_CELL)
    x0, y0 = g.origin_m
    assert _placement(cell) == ([x0 + 2 * 0.5, y0 + 1 * 0.5, 0.0], [0.5, 0.5, 1.0])  # lower-left corner [m]
    # The annotation context names the owner's class, in its colour, and draws the rest clear.
    classes = {c["class_id"]: c["class_description"]["info"] for c in
               _merged(rows["/robots/7/cell"], None)["AnnotationContext:context"][0]}
    assert classes[7]["label"] == "robot 7"
    assert classes[7]["color"] >> 8 == int.from_bytes(bytes(recording.robot_colour(7)), "big")
    assert classes[recording.NO_CELL]["color"] & 0xFF == 0  # alpha 0

    heat = _merged(rows["/robots/7/phd"], 20)
    rgba = _image(heat, "Image")
    assert rgba.shape == (3, 4, 4) and _placement(heat) == _placement(cell)
    shown = rgba[..., 3] > 0
    assert np.argwhere(shown).tolist() == [[0, 1]]  # cell (3, 1): the only mass in the cell in range
    assert np.array_equal(rgba[0, 1], recording.phd_heat(np.array(0.5)))

    # The robot's own map: one pixel per cell of the whole grid, the class its state + 1, at the origin.
    known = _merged(rows["/maps/7"], 20)
    assert np.array_equal(_image(known, "SegmentationImage"), states + 1)
    assert _placement(_merged(rows["/maps/7"], None)) == ([x0, y0, 0.0], [0.5, 0.5, 1.0])

    # A robot that holds no cell shows none (its earlier one is cleared), nor a PHD.
    for p in ("/robots/7/cell", "/robots/7/phd"):
        assert "Clear:is_recursive" in _merged(rows[p], 40), p
    assert 40 not in {s for s, _ in rows["/maps/7"]}  # no map given


def test_the_explored_map_shades_what_no_robot_has_seen_every_few_steps(tmp_path):
    g = GEOMETRY
    cells = np.full(g.shape, FREE, np.int8)
    cells[0, :] = OCCUPIED
    path = tmp_path / "w.rrd"
    rec = recording.open_recording("test-run", str(path))
    recording.log_map(rec, g, cells)
    knowns = {}
    for step in range(7):
        known = np.zeros(g.shape, bool)
        known[:, : step + 1] = True
        knowns[step] = known
        truth = GroundTruth(step=step, time_s=float(step), target_ids=np.array([4, 9]),
                            target_positions_m=np.array([[1.25, -1.75], [3.0, 0.5 + step]]),
                            robot_ids=np.array([0]), robot_poses_m=np.array([[2.0, -1.0]]), explored_fraction=0.1)
        recording.log_truth(rec, g, truth, known)
    recording.close_recording(rec)
    rows = _read(path)

    explored = rows["/world/explored"]
    every = recording.EXPLORED_EVERY_STEPS
    assert sorted(s for s, _ in explored if s is not None) == [k for k in range(7) if k % every == 0]
    for k in (0, every):
        img = _image(_merged(explored, k), "SegmentationImage")
        assert np.array_equal(img == 1, ~knowns[k]) and np.all(img[knowns[k]] == 0)  # 1: unknown, 0: explored
    static = _merged(explored, None)
    assert _placement(static) == ([*g.origin_m, 0.0], [0.5, 0.5, 1.0])
    classes = {c["class_id"]: c["class_description"]["info"] for c in static["AnnotationContext:context"][0]}
    assert classes[0]["label"] == "explored" and classes[0]["color"] & 0xFF == 0  # clear
    assert classes[1]["label"] == "unknown" and classes[1]["color"] & 0xFF == recording.UNKNOWN_SHADE[3]

    # The true map: a pixel per cell, row 0 at the grid's lower edge (walls there), placed as the explored map.
    world_map = _merged(rows["/world/map"], None)
    img = _image(world_map, "Image")[..., 0]
    assert np.all(img[0] == 40) and np.all(img[1:] == 245)
    assert _placement(world_map) == _placement(static)
    # Metres, y up: the one flip is the tree's root; the targets are the truth's positions, unlabelled.
    assert _merged(rows["/world"], None)["Transform3D:scale"] == [[1.0, -1.0, 1.0]]
    assert _merged(rows["/world/targets"], 3)["Points2D:positions"] == [[1.25, -1.75], [3.0, 3.5]]
    assert not any("labels" in c for _, comps in rows["/world/targets"] for c in comps)
    assert _merged(rows["/world/robots"], 3)["Points2D:labels"] == ["0"]  # the robots are labelled with their ids


def test_the_final_flush_logs_the_layers_of_the_last_step(tmp_path):
    g = GEOMETRY
    path = tmp_path / "f.rrd"
    rec = recording.open_recording("test-run", str(path))
    log = recording.RobotLog(rec, g, 2)
    own = np.zeros(g.shape, bool)
    own[3, 3] = True
    states = np.full(g.shape, UNKNOWN, np.int8)
    for step in range(3):  # only step 0 is a heavy one
        layers = {"own": own, "frontier": np.array([0]), "phd": np.zeros(g.shape), "known": states} if step == 0 else None
        log.add(np.array([1.0 + step, 0.0]), _result(step, 1), float(step), layers)
        if step == 0:
            log.flush()
    own[3, 4] = True
    log.flush({"own": own, "frontier": np.array([0]), "phd": np.zeros(g.shape), "known": states.copy()})
    recording.close_recording(rec)
    rows = _read(path)
    assert sorted(s for s, _ in rows["/robots/2/cell"] if s is not None) == [0, 0, 2, 2]  # image and placement
    assert _image(_merged(rows["/robots/2/cell"], 2), "SegmentationImage").tolist() == [[2, 2]]
    assert _merged(rows["/robots/2/trajectory"], 2)["LineStrips2D:strips"] == [[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]]
    assert len([s for s, _ in rows["/robots/2/pose"] if s is not None]) == 3
    # Its own map is logged at step 0 only: at the end it had not changed.
    assert [s for s, _ in rows["/maps/2"] if s is not None] == [0]


def test_the_own_map_is_logged_again_once_it_changed(tmp_path):
    g = GEOMETRY
    path = tmp_path / "m.rrd"
    rec = recording.open_recording("test-run", str(path))
    log = recording.RobotLog(rec, g, 1)
    states = np.full(g.shape, UNKNOWN, np.int8)
    for step in range(4):
        if step == 2:
            states[2, 2] = FREE  # the map changes in place (RobotCore.states does)
        log.add(np.zeros(2), _result(step, 0), float(step),
                {"own": np.zeros(g.shape, bool), "frontier": np.array([], np.int64), "phd": np.zeros(g.shape),
                 "known": states})
    log.flush()
    recording.close_recording(rec)
    rows = _read(path)
    assert [s for s, _ in rows["/maps/1"] if s is not None] == [0, 2]
    assert _image(_merged(rows["/maps/1"], 2), "SegmentationImage")[2, 2] == FREE + 1


def test_the_phd_heat_map_is_clear_below_its_range_and_darkens_with_the_mass():
    mass = np.array([0.0, recording.PHD_MIN / 2, recording.PHD_MIN, 0.01, 0.1, recording.PHD_MAX, 10.0])
    heat = recording.phd_heat(mass)
    assert heat.dtype == np.uint8 and heat.shape == (7, 4)
    assert heat[0, 3] == heat[1, 3] == 0 and np.all(heat[2:, 3] > 0)
    assert np.all(np.diff(heat[2:, 3].astype(int)) >= 0) and heat[4, 3] > heat[2, 3]
    assert np.all(np.diff(heat[2:6, 1].astype(int)) < 0)  # green falls: yellow towards dark red
    assert np.array_equal(heat[5], heat[6])  # saturated at PHD_MAX


def test_the_blueprint_opens_on_the_simulation_clock_with_the_building_large():
    bp = recording.blueprint()
    assert bp.time_panel.timeline == "sim_time"
    tabs, series = bp.root_container.contents
    building = tabs.contents[0]
    assert type(building).__name__ == "Spatial2DView" and building.origin == "/"
    assert set(building.contents) >= {"/world/**", "/robots/**"} and not any("/maps" in c for c in building.contents)
    assert bp.root_container.column_shares[0] > bp.root_container.column_shares[1]
    assert {v.origin for v in series.contents} >= {"/metrics/ospa", "/metrics/explored"}
