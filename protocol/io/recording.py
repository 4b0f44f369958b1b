"""The Rerun recording every scout process writes its part of.

All processes of a run use one application id (``scout``) and one recording
id (the run id), so their parts form one recording: each process saves its
own ``.rrd`` file (merged by the supervisor at the end) and, when watched
live, also streams to a viewer. Entity paths, like keys, are a shared contract.

Every 2-D entity is in metres, in the world frame, y up: a hover over a point
reads its position [m], over a grid image the cell ``(ix, iy)``. Rerun's 2-D
view draws y down (its view coordinates are ignored in 2-D), so each tree's
root (``world``, ``robots``, ``maps``) holds one static ``Transform3D`` that
turns y over, and nothing below it is flipped; the view's own "hover
position" line is in the view's frame, so its y reads negated. A grid layer is an image of one pixel
per cell, pixel ``(u, v)`` being cell ``(ix, iy) = (u, v)`` (row 0 at the
grid's lower edge), placed by the entity's ``Transform3D``: translation the
image's lower-left corner [m], scale the cell size [m]. The layers, from the
bottom up:

- ``world/map`` (static, world process): the ground-truth map, an image
  (walls dark, free space light, outside grey).
- ``world/explored`` (world process, every :data:`EXPLORED_EVERY_STEPS`
  steps): the team's explored map, the cells some robot has seen, as a
  ``SegmentationImage`` over the map: class 0 ``explored`` (clear), 1
  ``unknown`` (shaded); its ``AnnotationContext`` (static) names them.
- ``robots/<id>/cell`` (robot process, every ``log_every_steps`` steps and
  at its last step): the robot's power cell P_i, a ``SegmentationImage``
  cropped to the cell's bounding box, class id the robot's id
  (:data:`NO_CELL` outside the cell, clear); its ``AnnotationContext``
  (static) names the class ``robot <id>`` in the robot's colour. Over the
  team they make one segmentation of the building by owner (each robot
  logs its own: the cells are known to their robots only).
- ``robots/<id>/phd`` (likewise): the PHD mass the robot holds on its cell,
  a heat-map image (RGBA) over the same crop: clear below :data:`PHD_MIN`,
  then yellow to dark red up to :data:`PHD_MAX` expected targets per cell,
  log-scaled (:func:`phd_heat`). Over the team, the team's PHD.
- ``robots/<id>/trajectory`` (likewise): the path so far, a line
  (thinned to at most :data:`PATH_POINTS` points).
- ``robots/<id>/frontiers`` (likewise): its frontier cells l_i, points.
- ``robots/<id>/estimates`` (each step): its target estimates, rings in
  the robot's colour.
- ``world/targets`` (each step): the true targets, small dark points, no
  labels.
- ``robots/<id>/goal`` (each step): its temporary goal, a small point
  labelled with the strategy (shown on hover only); ``.../strategy``: the
  strategy code, a time series.
- ``robots/<id>/pose`` (each step): its pose, a disc in its colour;
  ``world/robots``: the true poses, white dots labelled with the robots'
  ids (white on the label's dark box reads in any robot's colour).
- ``maps/<id>`` (robot process, with its cell, when it changed): the
  robot's own map (``RobotCore.states``), a ``SegmentationImage``: class 0
  ``unknown``, 1 ``free``, 2 ``occupied`` (state + 1). Not in the building
  view: the blueprint shows robot 0's on a tab of its own.
- ``metrics/ospa``, ``metrics/explored``, ``metrics/strategy/<name>``,
  ``metrics/targets/true|estimated``: time series (supervisor).
- ``legend`` (static, supervisor): what the building view shows, a
  markdown ``TextDocument`` (:data:`LEGEND`).

Style that does not change (colours, radii, draw order, annotation contexts,
placements of whole-grid images) is logged once, static. Time is the
simulation clock (``sim_time``, the timeline the blueprint opens on) and the
step number (``step``).

Rerun (about half a second and 55 MB to import) is loaded by the first call
that opens or logs a recording, not by importing this module: a run that
records nothing (``scout run --engine inmemory``, a world or robot process
given no ``.rrd`` file and no viewer) never loads it. The module is cached
(:func:`_rr`), so a per-step call pays one cached lookup.
"""

from __future__ import annotations

import functools
import logging
from datetime import timedelta
from typing import TYPE_CHECKING

import numpy as np

from protocol.grid import FREE, OCCUPIED, GridGeometry

if TYPE_CHECKING:
    import rerun as rr

APP_ID = "scout"
log = logging.getLogger(__name__)
STRATEGY_NAMES = {0: "none", 1: "explore", 2: "cover", 3: "track"}
_PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
                     [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212],
                     [0, 128, 128], [220, 190, 255], [170, 110, 40], [255, 250, 200], [128, 0, 0],
                     [170, 255, 195], [128, 128, 0], [255, 215, 180], [0, 0, 128], [128, 128, 128]], np.uint8)

#: The world logs the team's explored map every this many steps.
EXPLORED_EVERY_STEPS = 5
#: Class id of the pixels of a robot's cell image that are not in its cell (drawn clear).
NO_CELL = 65535
#: The PHD heat map's range [expected targets per cell]: clear below PHD_MIN, full colour at PHD_MAX.
PHD_MIN, PHD_MAX = 1e-3, 1.0
#: Colour of unknown space over the map (RGBA): the explored map's shade.
UNKNOWN_SHADE = (30, 40, 80, 170)
#: The heat map's colours from PHD_MIN to PHD_MAX (RGB), evenly spaced in log mass.
_HEAT = np.array([[255, 225, 60], [250, 150, 30], [225, 60, 20], [150, 0, 40]], float)
#: Radius of the ring drawn around a target estimate [m].
ESTIMATE_RING_M = 1.0
#: A robot's logged path has at most about this many points (thinned evenly).
PATH_POINTS = 500
#: Draw order of each layer (higher on top).
_ORDER = {"map": -30.0, "explored": -20.0, "cell": -12.0, "phd": -10.0, "trajectory": 5.0, "frontiers": 10.0,
          "estimates": 20.0, "targets": 25.0, "goal": 28.0, "pose": 30.0, "robots": 31.0}


@functools.cache
def _rr():
    """The ``rerun`` module (with ``rerun.blueprint`` loaded), imported on the first call."""
    import rerun
    import rerun.blueprint  # noqa: F401 - used as rerun.blueprint by blueprint()

    return rerun


def robot_colour(robot: int) -> np.ndarray:
    return _PALETTE[robot % len(_PALETTE)]


def open_recording(recording_id: str, path: str | None = None, connect_url: str | None = None) -> rr.RecordingStream:
    """A recording stream of the run: saved to ``path`` and/or streamed to a viewer at ``connect_url``.

    With both, every chunk goes to both sinks (Rerun's tee: ``set_sinks``), so a
    live run still leaves its file; the file is complete even when no viewer
    is listening at ``connect_url``.
    """
    rr = _rr()
    # Rows are batched into chunks for this long (Rerun's default is 0.2 s: at a few steps per second
    # that is a chunk per logged row, whose overhead dominated both CPU and file size); a live viewer
    # gets them sooner.
    tick = timedelta(seconds=0.5 if connect_url else 2.0)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id,
                             batcher_config=rr.ChunkBatcherConfig(flush_tick=tick))
    sinks = []
    if path:
        sinks.append(rr.FileSink(path))
    if connect_url:
        sinks.append(rr.GrpcSink(connect_url))
    if sinks:
        rec.set_sinks(*sinks)
    return rec


def close_recording(rec: rr.RecordingStream, timeout_s: float = 30.0) -> None:
    """Flush (bounded: a viewer that is gone or stalls must not hang the process), then close every sink.

    A failed flush (no viewer at the URL: Rerun raises after a few seconds) is
    logged, not raised; ``disconnect`` still finishes the file.
    """
    try:
        rec.flush(timeout_sec=timeout_s)
    except Exception as e:  # noqa: BLE001 - rerun raises a bare RuntimeError
        log.warning("recording flush failed (the file sink is still closed): %s", e)
    rec.disconnect()


def set_time(rec: rr.RecordingStream, step: int, time_s: float) -> None:
    rec.set_time("step", sequence=int(step))
    rec.set_time("sim_time", duration=float(time_s))


def _y_up(rec: rr.RecordingStream, root: str) -> None:
    """The one flip of tree ``root``: its frame is the world frame [m] with y up (the 2-D view draws y down)."""
    rec.log(root, _rr().Transform3D(scale=[1.0, -1.0, 1.0]), static=True)


def _place(rec: rr.RecordingStream, path: str, geometry: GridGeometry, corner: tuple[int, int] = (0, 0),
           static: bool = False) -> None:
    """Place the grid image at ``path`` in metres: its pixel ``(u, v)`` is cell ``corner + (u, v)`` (``(ix, iy)``)."""
    x0, y0 = geometry.origin_m
    res = geometry.resolution_m
    rec.log(path, _rr().Transform3D(translation=[x0 + corner[0] * res, y0 + corner[1] * res, 0.0],
                                    scale=[res, res, 1.0]), static=static)


def _cells_m(geometry: GridGeometry, flat: np.ndarray) -> np.ndarray:
    """Centres [m] of the cells of flat indices ``flat``, ``(n, 2)``."""
    return geometry.cell_to_world(geometry.unflat(np.asarray(flat, dtype=np.int64))).reshape(-1, 2)


def phd_heat(mass: np.ndarray) -> np.ndarray:
    """The heat-map image (RGBA, uint8) of a grid of PHD mass per cell [expected targets].

    Clear below :data:`PHD_MIN`; from there to :data:`PHD_MAX` the colour runs
    through :data:`_HEAT` and the opacity rises, both with ``log10`` of the mass.
    """
    m = np.asarray(mass, dtype=float)
    t = np.clip(np.log10(np.maximum(m, PHD_MIN) / PHD_MIN) / np.log10(PHD_MAX / PHD_MIN), 0.0, 1.0)
    stops = np.linspace(0.0, 1.0, len(_HEAT))
    out = np.empty(m.shape + (4,), np.uint8)
    for c in range(3):
        out[..., c] = np.interp(t, stops, _HEAT[:, c]).astype(np.uint8)
    out[..., 3] = np.where(m >= PHD_MIN, 90 + 150 * t, 0).astype(np.uint8)
    return out


def log_map(rec: rr.RecordingStream, geometry: GridGeometry, cells: np.ndarray) -> None:
    """The world's static part: the flip of ``world``, the ground-truth map and the styles of its layers."""
    rr = _rr()
    _y_up(rec, "world")
    img = np.full(cells.shape, 128, np.uint8)
    img[cells == FREE] = 245
    img[cells == OCCUPIED] = 40
    _place(rec, "world/map", geometry, static=True)
    rec.log("world/map", rr.Image(img, draw_order=_ORDER["map"]), static=True)
    _place(rec, "world/explored", geometry, static=True)
    rec.log("world/explored", rr.AnnotationContext([(0, "explored", (0, 0, 0, 0)), (1, "unknown", UNKNOWN_SHADE)]),
            static=True)
    rec.log("world/targets", rr.Points2D.from_fields(radii=0.45, colors=[20, 20, 20], draw_order=_ORDER["targets"]),
            static=True)
    rec.log("world/robots", rr.Points2D.from_fields(radii=0.3, colors=[255, 255, 255], draw_order=_ORDER["robots"]),
            static=True)


def log_truth(rec: rr.RecordingStream, geometry: GridGeometry, truth, known: np.ndarray | None = None) -> None:
    """The ground truth of a step [m]; every :data:`EXPLORED_EVERY_STEPS` steps also ``known`` (bool grid: the
    cells some robot has seen) as the team's explored map."""
    rr = _rr()
    set_time(rec, truth.step, truth.time_s)
    rec.log("world/targets", rr.Points2D.from_fields(positions=np.asarray(truth.target_positions_m).reshape(-1, 2)))
    rec.log("world/robots", rr.Points2D.from_fields(positions=np.asarray(truth.robot_poses_m).reshape(-1, 2),
                                                    labels=[str(i) for i in truth.robot_ids]))
    if known is not None and truth.step % EXPLORED_EVERY_STEPS == 0:
        rec.log("world/explored", rr.SegmentationImage((~np.asarray(known, bool)).astype(np.uint8), opacity=1.0,
                                                       draw_order=_ORDER["explored"]))


class RobotLog:
    """One robot's layers in the recording; the per-step ones are sent in columns, every few steps.

    Each step adds the robot's pose, goal (labelled with the strategy), target
    estimates and strategy code to a buffer; :meth:`flush` sends the buffer
    with ``send_columns`` (one call per entity, however many steps), on both
    timelines. The recording holds the same rows as one ``log`` per step would
    write, at a fraction of the cost; a live viewer sees them up to one flush
    late. Colours, radii, draw orders and the annotation contexts do not
    change over a run: they are logged once, static. The heavy ``layers`` (:func:`robot_layers`) are logged at once when given,
    with the path so far, thinned to at most :data:`PATH_POINTS` points.
    """

    def __init__(self, rec: rr.RecordingStream, geometry: GridGeometry, robot: int) -> None:
        rr = _rr()
        self.rec, self.geometry, self.robot = rec, geometry, int(robot)
        self.base = base = f"robots/{robot}"
        colour = robot_colour(robot)
        for root in ("robots", "maps"):  # (every robot logs the same: one static row each)
            _y_up(rec, root)
        rec.log(f"{base}/pose", rr.Points2D.from_fields(radii=1.0, colors=colour, draw_order=_ORDER["pose"]),
                static=True)
        rec.log(f"{base}/goal", rr.Points2D.from_fields(radii=0.5, colors=colour, show_labels=False,
                                                        draw_order=_ORDER["goal"]), static=True)
        rec.log(f"{base}/estimates", rr.Ellipses2D.from_fields(colors=colour, line_radii=0.15,
                                                               draw_order=_ORDER["estimates"]), static=True)
        rec.log(f"{base}/cell", rr.AnnotationContext([(self.robot, f"robot {robot}", colour),
                                                      (NO_CELL, "", (0, 0, 0, 0))]), static=True)
        rec.log(f"{base}/frontiers", rr.Points2D.from_fields(radii=0.3, colors=colour,
                                                             draw_order=_ORDER["frontiers"]), static=True)
        rec.log(f"{base}/trajectory", rr.LineStrips2D.from_fields(radii=0.1, colors=np.append(colour, 140),
                                                                  draw_order=_ORDER["trajectory"]), static=True)
        _place(rec, f"maps/{robot}", geometry, static=True)
        rec.log(f"maps/{robot}", rr.AnnotationContext([(0, "unknown", (95, 100, 120)), (1, "free", (245, 245, 245)),
                                                       (2, "occupied", (40, 40, 40))]), static=True)
        self._rows: list[tuple] = []
        self._path: list[np.ndarray] = []  # its poses [m], one per step added
        self._last: tuple[int, float] | None = None  # the (step, time [s]) last added
        self._known: np.ndarray | None = None  # its own map as last logged

    def add(self, pose_m: np.ndarray, result, time_s: float, layers: dict | None = None) -> None:
        """Buffer one step of ``result`` (a ``StepResult``); log ``layers`` (see :func:`log_layers`) now."""
        pose = np.asarray(pose_m, float).reshape(2)
        self._path.append(pose)
        self._last = (int(result.step), float(time_s))
        self._rows.append((int(result.step), float(time_s), pose,
                           np.asarray(result.goal_m, float).reshape(2), STRATEGY_NAMES.get(result.strategy, "?"),
                           np.asarray(result.estimates.positions_m, float).reshape(-1, 2), float(result.strategy)))
        if layers is not None:
            self._log_layers(layers)

    def _log_layers(self, layers: dict) -> None:
        """``layers`` and the path so far, at the step last added; its own map only if it changed since it was
        last logged (once the building is mapped, it no longer does)."""
        rr = _rr()
        known = layers.get("known")
        if known is not None and self._known is not None and np.array_equal(known, self._known):
            layers = {k: v for k, v in layers.items() if k != "known"}
        elif known is not None:
            self._known = np.array(known)
        set_time(self.rec, *self._last)
        log_layers(self.rec, self.geometry, self.robot, layers)
        path = np.array(self._path)
        self.rec.log(f"{self.base}/trajectory", rr.LineStrips2D.from_fields(
            strips=[path[:: max(1, len(path) // PATH_POINTS)]]))

    def flush(self, layers: dict | None = None) -> None:
        """Send the buffered steps (nothing when empty); with ``layers``, also log them at the step last added
        (a run's end: its last step need not be one of the every few whose layers were logged)."""
        if layers is not None and self._last is not None:
            self._log_layers(layers)
        rows, self._rows = self._rows, []
        if not rows:
            return
        rr = _rr()
        steps, times, poses, goals, labels, estimates, strategies = zip(*rows)
        idx = [rr.TimeColumn("step", sequence=list(steps)), rr.TimeColumn("sim_time", duration=list(times))]
        base, send = self.base, self.rec.send_columns
        send(f"{base}/pose", idx, rr.Points2D.columns(positions=np.array(poses)))
        send(f"{base}/goal", idx, rr.Points2D.columns(positions=np.array(goals), labels=list(labels)))
        centres = np.concatenate(estimates)
        send(f"{base}/estimates", idx, rr.Ellipses2D.columns(
            centers=centres, half_sizes=np.full_like(centres, ESTIMATE_RING_M)).partition([len(e) for e in estimates]))
        send(f"{base}/strategy", idx, rr.Scalars.columns(scalars=np.array(strategies)))


def robot_layers(core) -> dict:
    """What :func:`log_layers` takes of a ``RobotCore``: its ``layers()`` and its own map (``known``)."""
    return {**core.layers(), "known": core.states}


def log_layers(rec: rr.RecordingStream, geometry: GridGeometry, robot: int, layers: dict) -> None:
    """A robot's heavy layers at the current time: its cell, its PHD, its frontiers and its own map.

    ``layers``: ``own`` (bool grid of P_i), ``frontier`` (flat cells) and
    ``phd`` (grid of held PHD mass), as ``RobotCore.layers`` gives them (its
    ``fov`` is not logged: the explored map shows what was seen), and
    optionally ``known`` (its own map, ``RobotCore.states``).
    """
    rr = _rr()
    base = f"robots/{robot}"
    own = np.asarray(layers["own"], bool)
    rows, cols = np.flatnonzero(own.any(axis=1)), np.flatnonzero(own.any(axis=0))
    if rows.size:
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        crop = own[r0:r1, c0:c1]
        for layer in ("cell", "phd"):
            _place(rec, f"{base}/{layer}", geometry, (int(c0), int(r0)))
        rec.log(f"{base}/cell", rr.SegmentationImage(np.where(crop, robot, NO_CELL).astype(np.uint16), opacity=0.4,
                                                     draw_order=_ORDER["cell"]))
        phd = np.where(crop, np.asarray(layers["phd"])[r0:r1, c0:c1], 0.0)
        rec.log(f"{base}/phd", rr.Image(bytes=phd_heat(phd).tobytes(), width=phd.shape[1], height=phd.shape[0],
                                        color_model="RGBA", datatype="u8", draw_order=_ORDER["phd"]))
    else:  # it holds no cell now: none is shown
        for layer in ("cell", "phd"):
            rec.log(f"{base}/{layer}", rr.Clear(recursive=False))
    rec.log(f"{base}/frontiers", rr.Points2D.from_fields(positions=_cells_m(geometry, layers["frontier"])))
    if layers.get("known") is not None:
        rec.log(f"maps/{robot}", rr.SegmentationImage((np.asarray(layers["known"]) + 1).astype(np.uint8),
                                                      opacity=1.0))


def log_metrics(rec: rr.RecordingStream, step: int, time_s: float, ospa_m: float, explored: float,
                strategies: dict[int, int], true_count: int, est_count: int) -> None:
    rr = _rr()
    set_time(rec, step, time_s)
    rec.log("metrics/ospa", rr.Scalars(float(ospa_m)))
    rec.log("metrics/explored", rr.Scalars(float(explored)))
    rec.log("metrics/targets/true", rr.Scalars(float(true_count)))
    rec.log("metrics/targets/estimated", rr.Scalars(float(est_count)))
    for s in (1, 2, 3):
        rec.log(f"metrics/strategy/{STRATEGY_NAMES[s]}", rr.Scalars(float(strategies.get(s, 0))))


def blueprint():
    """The layout: the building (explored map, cells, PHD, robots, targets) large, the time series beside it,
    a tab with robot 0's own map, on the simulation clock (following the newest data)."""
    rrb = _rr().blueprint
    building = ["/world/**", "/robots/**"]
    whole_run = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                      end=rrb.TimeRangeBoundary.infinite()))

    def series(name: str, origin: str):
        return rrb.TimeSeriesView(name=name, origin=origin, axis_x=whole_run)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(
                rrb.Spatial2DView(name="building", origin="/", contents=building),
                rrb.Spatial2DView(name="robot 0's own map", origin="/",
                                  contents=["/maps/0", "/robots/0/pose", "/robots/0/frontiers", "/world/targets"]),
            ),
            rrb.Vertical(
                series("OSPA [m]", "/metrics/ospa"),
                series("explored fraction", "/metrics/explored"),
                series("robots per strategy", "/metrics/strategy"),
                series("targets", "/metrics/targets"),
                rrb.TextDocumentView(name="legend", origin="/legend"),
                row_shares=[3, 3, 3, 3, 2],
            ),
            column_shares=[3, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="following"),
    )


#: What the building view shows (markdown), logged beside it as ``legend``.
LEGEND = ("**Grey**: not seen yet. **Colours**: power cells, frontier dotted. **Yellow to red**: PHD (log). "
          "**Black dots**: targets; **rings**: estimates; **lines**: paths.")


def send_blueprint(rec: rr.RecordingStream) -> None:
    """Send :func:`blueprint` and its ``legend`` (static; one process does: the supervisor)."""
    rr = _rr()
    rec.log("legend", rr.TextDocument(LEGEND, media_type=rr.MediaType.MARKDOWN), static=True)
    rec.send_blueprint(blueprint())
