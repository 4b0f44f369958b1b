"""The Rerun recording every scout process writes its part of.

All processes of a run use one application id (``scout``) and one recording
id (the run id), so their parts form one recording: each process saves its
own ``.rrd`` file (merged by the supervisor at the end) and, when watched
live, also streams to a viewer. Entity paths, like keys, are a shared contract:

- ``world/map`` (static): the ground-truth map; ``world/targets``,
  ``world/robots``: true positions each step.
- ``robots/<id>/pose``, ``.../goal`` (labelled with the strategy),
  ``.../estimates``, ``.../frontiers`` (l_i), and every few steps the heavy
  layers ``.../fov``, ``.../cell`` (power cell boundary), ``.../phd`` and
  ``.../trajectory``.
- ``metrics/ospa``, ``metrics/explored``, ``metrics/strategy/<name>``,
  ``metrics/targets/true|estimated``: time series (supervisor).

2-D entities are in map pixels: ``u = (x - x0) / res``, ``v = ny - (y - y0) / res``,
so the map image and the points line up with y pointing up. Time is the
simulation clock (``sim_time``) and the step number (``step``).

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


@functools.cache
def _rr():
    """The ``rerun`` module (with ``rerun.blueprint`` loaded), imported on the first call."""
    import rerun
    import rerun.blueprint  # noqa: F401 - used as rerun.blueprint by send_blueprint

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


def to_px(geometry: GridGeometry, xy_m: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    o = np.asarray(geometry.origin_m)
    u = (xy[:, 0] - o[0]) / geometry.resolution_m
    v = geometry.ny - (xy[:, 1] - o[1]) / geometry.resolution_m
    return np.stack([u, v], axis=1)


def _cells_px(geometry: GridGeometry, flat: np.ndarray) -> np.ndarray:
    return to_px(geometry, geometry.cell_to_world(geometry.unflat(np.asarray(flat, dtype=np.int64))))


def set_time(rec: rr.RecordingStream, step: int, time_s: float) -> None:
    rec.set_time("step", sequence=int(step))
    rec.set_time("sim_time", duration=float(time_s))


def log_map(rec: rr.RecordingStream, geometry: GridGeometry, cells: np.ndarray) -> None:
    """The ground-truth map as a static image (walls dark, free light, unknown grey)."""
    rr = _rr()
    img = np.full(cells.shape, 128, np.uint8)
    img[cells == FREE] = 245
    img[cells == OCCUPIED] = 40
    rec.log("world/map", rr.Image(img[::-1]), static=True)


def log_truth(rec: rr.RecordingStream, geometry: GridGeometry, truth) -> None:
    rr = _rr()
    set_time(rec, truth.step, truth.time_s)
    rec.log("world/targets", rr.Points2D(to_px(geometry, truth.target_positions_m), radii=0.8,
                                         colors=[255, 255, 255], labels=[str(i) for i in truth.target_ids]))
    rec.log("world/robots", rr.Points2D(to_px(geometry, truth.robot_poses_m), radii=0.6, colors=[0, 0, 0]))


class RobotLog:
    """One robot's layers in the recording; the per-step ones are sent in columns, every few steps.

    Each step adds the robot's pose, goal (labelled with the strategy), target
    estimates and strategy code to a buffer; :meth:`flush` sends the buffer
    with ``send_columns`` (one call per entity, however many steps), on both
    timelines. The recording holds the same rows as one ``log`` per step would
    write, at a fraction of the cost; a live viewer sees them up to one flush
    late. Colours, radii and the pose label do not change over a run: they are
    logged once, static. The heavy ``layers`` are logged at once when given.
    """

    def __init__(self, rec: rr.RecordingStream, geometry: GridGeometry, robot: int) -> None:
        rr = _rr()
        self.rec, self.geometry, self.robot = rec, geometry, int(robot)
        self.base = base = f"robots/{robot}"
        colour = robot_colour(robot)
        rec.log(f"{base}/pose", rr.Points2D.from_fields(radii=1.0, colors=colour, labels=[str(robot)]), static=True)
        rec.log(f"{base}/goal", rr.Points2D.from_fields(radii=0.7, colors=colour), static=True)
        rec.log(f"{base}/estimates", rr.Points2D.from_fields(radii=0.9, colors=[255, 0, 0]), static=True)
        self._rows: list[tuple] = []

    def add(self, pose_m: np.ndarray, result, time_s: float, layers: dict | None = None) -> None:
        """Buffer one step of ``result`` (a ``StepResult``); log ``layers`` (see :func:`log_layers`) now."""
        g = self.geometry
        self._rows.append((int(result.step), float(time_s), to_px(g, pose_m).reshape(2), to_px(g, result.goal_m).reshape(2),
                           STRATEGY_NAMES.get(result.strategy, "?"), to_px(g, result.estimates.positions_m).reshape(-1, 2),
                           float(result.strategy)))
        if layers is not None:
            set_time(self.rec, result.step, time_s)
            log_layers(self.rec, g, self.robot, layers)

    def flush(self) -> None:
        """Send the buffered steps (nothing when empty)."""
        rows, self._rows = self._rows, []
        if not rows:
            return
        rr = _rr()
        steps, times, poses, goals, labels, estimates, strategies = zip(*rows)
        idx = [rr.TimeColumn("step", sequence=list(steps)), rr.TimeColumn("sim_time", duration=list(times))]
        base, send = self.base, self.rec.send_columns
        send(f"{base}/pose", idx, rr.Points2D.columns(positions=np.array(poses)))
        send(f"{base}/goal", idx, rr.Points2D.columns(positions=np.array(goals), labels=list(labels)))
        send(f"{base}/estimates", idx, rr.Points2D.columns(positions=np.concatenate(estimates)).partition(
            [len(e) for e in estimates]))
        send(f"{base}/strategy", idx, rr.Scalars.columns(scalars=np.array(strategies)))


def log_layers(rec: rr.RecordingStream, geometry: GridGeometry, robot: int, layers: dict) -> None:
    """A robot's heavy layers at the current time: frontiers, the edge of its cell, field of view, PHD.

    ``layers`` (see ``RobotCore.layers``): ``own`` (bool grid of P_i),
    ``frontier`` and ``fov`` (flat cells), ``phd`` (grid of held PHD mass).
    """
    rr = _rr()
    g = geometry
    base = f"robots/{robot}"
    colour = robot_colour(robot)
    own = layers["own"]
    rec.log(f"{base}/frontiers", rr.Points2D(_cells_px(g, layers["frontier"]), radii=0.5, colors=[255, 200, 0]))
    edge = own & ~_eroded(own)
    rec.log(f"{base}/cell", rr.Points2D(_cells_px(g, np.flatnonzero(edge.ravel())), radii=0.35, colors=colour))
    rec.log(f"{base}/fov", rr.Points2D(_cells_px(g, layers["fov"]), radii=0.2, colors=np.append(colour, 60)))
    phd = np.asarray(layers["phd"]).ravel()
    cells = np.flatnonzero(phd > 0.01)
    rec.log(f"{base}/phd", rr.Points2D(_cells_px(g, cells), radii=np.clip(phd[cells], 0.05, 1.0),
                                       colors=[200, 0, 200, 120]))


def _eroded(mask: np.ndarray) -> np.ndarray:
    m = mask.copy()
    m[1:, :] &= mask[:-1, :]
    m[:-1, :] &= mask[1:, :]
    m[:, 1:] &= mask[:, :-1]
    m[:, :-1] &= mask[:, 1:]
    return m


def log_trajectory(rec: rr.RecordingStream, geometry: GridGeometry, robot: int, poses_m: np.ndarray) -> None:
    rr = _rr()
    rec.log(f"robots/{robot}/trajectory", rr.LineStrips2D([to_px(geometry, poses_m)], colors=robot_colour(robot),
                                                          radii=0.15))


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


def send_blueprint(rec: rr.RecordingStream) -> None:
    """The layout: the map with everything on it, and the time series beside it."""
    rrb = _rr().blueprint
    bp = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="building", origin="/", contents=["/world/**", "/robots/**"]),
            rrb.Vertical(
                rrb.TimeSeriesView(name="OSPA [m]", origin="/metrics/ospa"),
                rrb.TimeSeriesView(name="explored fraction", origin="/metrics/explored"),
                rrb.TimeSeriesView(name="robots per strategy", origin="/metrics/strategy"),
                rrb.TimeSeriesView(name="targets", origin="/metrics/targets"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
    rec.send_blueprint(bp)
