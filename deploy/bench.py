"""Benchmarks that print figures (never asserted in tests; the machines are noisy).

- ``scout bench visibility``: median time of one robot's field of view on
  the paper map (12 m lidar), over poses spread through the building.
- ``scout bench world``: world steps per second with N scripted robots as
  separate processes over Zenoh, next to the pure world's own step time.
- ``scout bench robot``: one robot's cost per step (median, and by part) in
  the paper mission under the in-memory router.
- ``scout bench phd-gap``: the L1 gap, step by step, between the team's PHD
  in the paper mission (in memory, each robot with its own map) and an
  omniscient centralised filter (the true map, every robot's measurements),
  with a plot when ``--plot`` names a file.
- ``scout bench tracking``: where the paper mission's OSPA comes from (in
  memory, one seed): its localisation and cardinality parts, the share of
  targets inside some robot's field of view, the error of the targets in
  view by speed (with its along-track part: the lag of a random-walk
  motion model behind a target that keeps its velocity), and the oracle's
  floor over the same steps.
- ``scout bench estimators``: the same mission scored with other settings
  of the estimate extraction (peak density, region radius, minimum mass),
  re-extracted in every step from the very PHD each robot holds. The
  estimates do not steer the robots, so one run scores every setting.
- ``scout bench phd-floor``: the paper's filter, centralised, seeing every
  target in every step (the targets of the paper mission, no robots): the
  floor of the PHD itself, beside the oracle Kalman filters' floors.
- ``scout bench shadow``: the paper mission with the team's PHD steering,
  and beside it two omniscient centralised filters fed every robot's scans
  on the true map, the paper's PHD and the TOMB/P (:mod:`agents.tomb`): what
  each filter makes of the very measurements the team took.
- ``scout bench scale``: a robot's cost as the team and its building grow
  together, in both engines (``deploy/scale.py``).
"""

from __future__ import annotations

import os
import re
import statistics
import tempfile
import time

import numpy as np

from deploy.launch import scout_command, spawn, stop, wait_all, wait_for_endpoint
from deploy.maps import fleet_starts, load_map
from protocol.io.transport import ZenohSettings, unix_endpoint


def bench_visibility(repeats: int) -> None:
    from world.sensing import field_of_view

    grid = load_map("paper")
    rng = np.random.default_rng(0)
    free = np.flatnonzero(grid.reachable_free().ravel())
    poses = grid.geometry.cell_to_world(grid.geometry.unflat(free[rng.integers(0, len(free), 50)]))
    times, sizes = [], []
    for k in range(repeats):
        q = poses[k % len(poses)]
        t = time.perf_counter()
        fov = field_of_view(grid.occupied, grid.geometry, q, 12.0)
        times.append(time.perf_counter() - t)
        sizes.append(len(fov))
    print(f"visibility, paper map at {grid.resolution_m} m, 12 m range, {repeats} calls: "
          f"median {statistics.median(times) * 1e3:.3f} ms, p90 {np.percentile(times, 90) * 1e3:.3f} ms, "
          f"mean cells seen {np.mean(sizes):.0f}")


def bench_world(robots: int, steps: int) -> None:
    from world.sim import World

    grid = load_map("paper")
    w = World(grid, fleet_starts(grid, robots), seed=0)
    t = time.perf_counter()
    for _ in range(20):
        w.advance({i: w.poses_m[i] + [0.0, 1.0] for i in w.robots})
    pure_ms = (time.perf_counter() - t) / 20 * 1e3
    print(f"pure world step (targets, motion, {robots} fields of view, detections): {pure_ms:.2f} ms")

    out = tempfile.mkdtemp(prefix="scout-bench-")
    ep = unix_endpoint("world", out)
    wz = ZenohSettings(mode="router", listen=(ep,)).as_args()
    cz = ZenohSettings(mode="client", connect=(ep,)).as_args()
    world = spawn(scout_command("world", "--robots", str(robots), "--steps", str(steps), *wz), os.path.join(out, "world.log"))
    procs = [world]
    try:
        wait_for_endpoint(world, ep)
        procs += [spawn(scout_command("fake-robot", "--id", str(i), *cz), os.path.join(out, f"robot-{i}.log"))
                  for i in range(robots)]
        codes = wait_all(procs[:1], 600)
    finally:
        stop(procs)
    text = open(os.path.join(out, "world.log")).read()
    m = re.search(r"world: (\d+) steps in ([\d.]+) s \(([\d.]+) steps/s\)", text)
    if codes[0] != 0 or not m:
        print(f"world run failed (code {codes[0]}); log: {out}/world.log")
        return
    print(f"world over Zenoh, {robots} scripted robots as separate processes, {m.group(1)} steps: "
          f"{m.group(3)} steps/s ({float(m.group(2)) / int(m.group(1)) * 1e3:.1f} ms per step)")


PARTS = {
    "distances (graph + Dijkstra)": ("agents/geodesic.py:", ("__init__", "fields", "to_field")),
    "partition (power cells)": ("agents/partition.py:", ("power_cells", "adjacent_pairs")),
    "PHD (kernel, update, estimates)": ("agents/phd.py:", ("full", "partial_normalisers", "apply_update",
                                                          "extract_estimates", "total_normalisers")),
    "frontiers and goals": ("agents/planner.py:", ("frontier_mask", "frontier_goal", "geodesic_centre",
                                                   "weighted_centroid", "nusc")),
    "path (next waypoint)": ("agents/geodesic.py:", ("next_waypoint",)),
}


def bench_robot(robots: int, steps: int, warmup: int = 20) -> None:
    """Per-robot cost of one step on the paper map, by part (cProfile), and its median."""
    import cProfile
    import pstats

    from agents.core import RobotCore
    from deploy.inmemory import InMemoryRun
    from world.sim import World

    grid = load_map("paper")
    run = InMemoryRun.create(World(grid, fleet_starts(grid, robots), seed=0))
    per_robot: list[float] = []
    orig_start, orig_recv = RobotCore.start_step, RobotCore.receive
    acc: dict[int, float] = {}

    def timed(fn):
        def wrapper(self, *a, **k):
            t = time.perf_counter()
            try:
                return fn(self, *a, **k)
            finally:
                acc[self.id] = acc.get(self.id, 0.0) + time.perf_counter() - t
        return wrapper

    for _ in range(warmup):
        run.step()
    RobotCore.start_step, RobotCore.receive = timed(orig_start), timed(orig_recv)
    try:
        for _ in range(steps):  # timed, not profiled
            acc.clear()
            run.step()
            per_robot.extend(acc.values())
    finally:
        RobotCore.start_step, RobotCore.receive = orig_start, orig_recv
    prof = cProfile.Profile()
    for _ in range(steps):  # profiled, for the breakdown
        prof.enable()
        run.step()
        prof.disable()
    m = run.metrics[-1]
    print(f"robot step, paper map, {robots} robots, steps {warmup}..{warmup + 2 * steps} "
          f"(explored {m.explored:.0%} at the end):")
    print(f"  per robot-step: median {statistics.median(per_robot) * 1e3:.2f} ms, "
          f"p90 {np.percentile(per_robot, 90) * 1e3:.2f} ms, mean links {np.mean([len(c.links) for c in run.router.cores.values()]):.1f}")
    stats = pstats.Stats(prof).stats
    n = steps * robots
    total = sum(v[2] for v in stats.values())  # tottime of everything profiled
    print(f"  breakdown (cumulative time per robot-step, profiled, so slower than above; total {total / n * 1e3:.2f} ms):")
    for label, (path, names) in PARTS.items():
        cum = sum(v[3] for (f, _line, fn), v in stats.items() if f.endswith(path[:-1]) and fn in names)
        print(f"    {label:34s} {cum / n * 1e3:6.2f} ms")
    codec_t = sum(v[3] for (f, _l, fn), v in stats.items() if f.endswith("protocol/codec.py") and fn in ("encode", "decode"))
    print(f"    {'wire codec (router, not the core)':34s} {codec_t / n * 1e3:6.2f} ms")


def bench_phd_gap(robots: int, steps: int, plot: str | None) -> None:
    """L1 gap between the team's PHD and an omniscient centralised filter, per step.

    The reference starts from the uniform prior on the true free space and
    runs :func:`agents.phd.centralised_step` (Eq. 1 on the true map, then
    Eq. 2 for every sensor in id order) with the measurements the robots
    got. The team's PHD is all the robots hold, known or unknown cells (mass
    on what is truly a wall counts as gap). They differ by design: robots
    predict with their own partial maps and keep the prior on cells not yet
    known.
    """
    from agents import phd as phdlib
    from deploy.inmemory import InMemoryRun
    from protocol.grid import FREE
    from world.sim import World

    grid = load_map("paper")
    run = InMemoryRun.create(World(grid, fleet_starts(grid, robots), seed=0))
    cores = run.router.cores
    model = next(iter(cores.values())).model
    free = grid.cells == FREE
    kernel = phdlib.motion_kernel(model, free)
    central = phdlib.prior_grid(model, free)
    gap, rel = [], []
    for _ in range(steps):
        w = run.world
        readings = {i: w.reading(i) for i in cores}
        sensors = [(i, np.sort(r.seen_cells[r.seen_states == FREE]).astype(np.int64), r.detections_m)
                   for i, r in readings.items()]
        results = run.router.run_step(readings)
        central = phdlib.centralised_step(model, free, central, sensors, kernel=kernel)
        team = sum(np.where(c.held, c.weights, 0.0) for c in cores.values()).reshape(free.shape)
        gap.append(float(np.abs(np.where(free, team, 0.0) - central).sum() + team[~free].sum()))
        rel.append(gap[-1] / float(central.sum()))
        w.advance({i: r.command.waypoint_m for i, r in results.items()})
    gap_a, rel_a = np.array(gap), np.array(rel)
    worst = int(np.argmax(rel_a))
    print(f"PHD gap to the omniscient centralised filter, paper map, {robots} robots, {steps} steps, seed 0:")
    print(f"  L1 gap / central mass: mean {rel_a.mean():.2e}, median {np.median(rel_a):.2e}, "
          f"worst {rel_a[worst]:.2e} at step {worst}; last 100 steps mean {rel_a[-100:].mean():.2e}")
    print(f"  L1 gap [targets]: mean {gap_a.mean():.3f}, worst {gap_a.max():.3f}")
    for k in (0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000):
        if k < steps:
            print(f"  step {k:5d}: gap {gap_a[k]:.4f} ({rel_a[k]:.2e} of the central mass)")
    if plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 3.2))
        ax.semilogy(np.arange(steps), np.maximum(rel_a, 1e-16), lw=1)
        ax.set_xlabel("step (1 s)")
        ax.set_ylabel("L1 gap / central mass")
        ax.set_title(f"Team PHD vs omniscient centralised filter ({robots} robots, paper map, seed 0)")
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(plot, dpi=110)
        print(f"  plot: {plot}")


def bench_shadow(seed: int, steps: int, skip: int) -> None:
    """The paper mission (in memory, seed ``seed``) and two shadow filters on its scans (c = 10 m, p = 1).

    The team runs the paper's method (its PHD steers it). Beside it, on the
    true map and from the same prior, an omniscient centralised PHD
    (:func:`agents.phd.centralised_step`) and an omniscient centralised
    TOMB/P take every robot's scan of each step, sensor by sensor in id
    order. Their OSPA over steps ``skip``..``steps - 1`` against the team's
    says what each filter makes of the same measurements; the TOMB/P does not
    steer, so its figure is not the full method's with it.
    """
    from agents import phd as phdlib
    from agents import tomb as tomblib
    from protocol.grid import FREE
    from world.metrics import ospa_components

    c_m = 10.0
    sc, world, run = _paper_mission(seed)
    cores = run.router.cores
    cfg = sc.robot_config()
    g = world.geometry
    model = cfg.phd_model(g)
    free = world.grid.cells == FREE
    kernel = phdlib.motion_kernel(model, free)
    central = phdlib.prior_grid(model, free)
    tomb = tomblib.TombModel()
    F, Q = tomblib.cv_matrices(model.dt_s, tomb.accel_psd_m2_s3)
    tracks, undetected = tomblib.Tracks.empty(), phdlib.prior_grid(model, free).ravel()
    free_flat = free.ravel()
    parts: dict[str, list] = {"team (its PHD)": [], "central PHD": [], "central TOMB/P": []}
    cpu_s = {"central PHD": 0.0, "central TOMB/P": 0.0}
    for k in range(steps):
        readings = {i: world.reading(i) for i in cores}
        sensors = [(i, np.sort(r.seen_cells[r.seen_states == FREE]).astype(np.int64), r.detections_m)
                   for i, r in sorted(readings.items())]
        results = run.router.run_step(readings)
        t0 = time.process_time()
        central = phdlib.centralised_step(model, free, central, sensors, kernel=kernel)
        t1 = time.process_time()
        tracks, undetected = tomblib.predict(model, tomb, tracks, undetected, free, kernel, F, Q)
        for i, fov, z in sensors:
            tracks, undetected = tomblib.scan_update(model, tomb, tracks, undetected, free_flat, fov, z, k, i)
        cpu_s["central PHD"] += t1 - t0
        cpu_s["central TOMB/P"] += time.process_time() - t1
        if k >= skip:
            truth = world.targets.positions_m
            team = np.concatenate([res.estimates.positions_m for res in results.values()] or [np.zeros((0, 2))])
            cells = np.flatnonzero(free_flat)
            est_c = phdlib.extract_estimates(g, cells, central.ravel()[cells], min_mass=cfg.estimate_min_mass)[0]
            for name, est in (("team (its PHD)", team), ("central PHD", est_c.reshape(-1, 2)),
                              ("central TOMB/P", tomblib.estimates(tracks, tomb))):
                parts[name].append(ospa_components(truth, est, c_m, 1.0))
        world.advance({i: res.command.waypoint_m for i, res in results.items()})
    print(f"shadow filters on the paper mission's scans, seed {seed}, steps {skip}-{steps - 1} (c = {c_m:g} m, p = 1), "
          f"{len(cores)} robots:")
    for name, rows in parts.items():
        P = np.array(rows, dtype=OSPA_PARTS)
        print(f"  {name:16s} OSPA {P['ospa_m'].mean():.3f} m = localisation {P['localisation_m'].mean():.3f} + "
              f"cardinality {P['cardinality_m'].mean():.3f}")
    print("  CPU per step (all the robots' scans): "
          + ", ".join(f"{name} {1e3 * v / steps:.1f} ms" for name, v in cpu_s.items()))


def _paper_mission(seed: int):
    """The default scenario (the paper mission) with ``seed``, in memory: ``(scenario, world, run)``."""
    from deploy import scenario as scen
    from deploy.inmemory import InMemoryRun
    from world.sim import World

    sc = scen.with_overrides(scen.Scenario(), mission={"seed": seed})
    m = sc.mission
    grid = load_map(m.map, m.resolution_m, m.start_m)
    world = World(grid, fleet_starts(grid, m.robots, m.deployment), sc.world_config(), seed=m.seed)
    return sc, world, InMemoryRun.create(world, sc.robot_config())


#: The OSPA of one step and its two parts, as :func:`world.metrics.ospa_components` gives them (p = 1: they
#: add up).
OSPA_PARTS = np.dtype([("ospa_m", float), ("localisation_m", float), ("cardinality_m", float)])
#: The targets and the team's estimates of one step.
TARGET_COUNTS = np.dtype([("targets", int), ("estimates", int)])
#: One target in one step of ``scout bench tracking``: in some robot's view (1) or not (0); matched to an
#: estimate within 3 m (1) or not (0); the matched estimate's error [m] (inf: none); the target's speed
#: [m/s]; the error's component along the target's motion of the last step [m] (negative: the estimate
#: lags); the targets in its holder's cell (0: no robot holds its cell); the distance to its holder [m]; the
#: holder's strategy (1 explore, 2 cover, 3 track; -1: no holder).
TRACKED_TARGET = np.dtype([("in_view", float), ("tracked", float), ("error_m", float), ("speed_m_s", float),
                           ("along_track_m", float), ("targets_in_holder_cell", float),
                           ("holder_distance_m", float), ("holder_strategy", float)])


def bench_tracking(seed: int, steps: int, skip: int) -> None:
    """The tracking error budget of the paper mission over steps ``skip..steps-1`` (c = 10 m, p = 1).

    A target is *in view* when its cell is among the cells some robot saw
    this step. Targets and estimates are matched as OSPA matches them (the
    optimal assignment, distances cut at c); a matched pair counts as a
    track when it is closer than 3 m. Along-track error: the component of
    (estimate - target) along the target's motion of the last step
    (negative: the estimate lags behind). For the targets out of view: who
    holds their cell (the robot whose held PHD cells contain it), how many
    targets that robot's cell holds, and how far the target is from it.
    For the targets in view without an estimate within 3 m: whether some
    robot detected them (a detection within 1.5 m, 3 sigma) in this step and
    the one before, and the team's PHD mass within 3 m of them.
    """
    from collections import Counter

    from world.metrics import ospa_components

    c_m, near_m = 10.0, 3.0
    sc, world, run = _paper_mission(seed)
    g = world.geometry
    parts, counts, in_view, tracks_by_id = [], [], [], {}
    rows = []  # per target and step of the window: a TRACKED_TARGET
    prev = world.targets.positions_m.copy()
    detected_before: dict[int, bool] = {}
    centres = g.cell_to_world(g.unflat(np.arange(g.size)))
    untracked = Counter()  # in view, no estimate within near_m: (detected now, detected the step before), mass
    for k in range(steps):
        truth = _record_truth(world, tracks_by_id)
        readings = {i: world.reading(i) for i in run.router.cores}
        results = run.router.run_step(readings)
        ids = world.targets.ids.tolist()
        detected = _detected(readings, ids, truth)
        if k >= skip:
            est = np.concatenate([r.estimates.positions_m.reshape(-1, 2) for r in results.values()])
            parts.append(ospa_components(truth, est, c_m, 1.0))
            counts.append((len(truth), len(est)))
            targets, team = _tracked_targets(g, run.router.cores, readings, results, truth, est, prev,
                                             sc.world.dt_s, c_m, near_m)
            in_view.append(targets["in_view"].mean() if len(truth) else 1.0)
            rows += zip(*(targets[name] for name in TRACKED_TARGET.names))
            nearest = _min_distance(truth, est) if len(est) else np.full(len(truth), np.inf)
            for t, p, v, d in zip(ids, truth, targets["in_view"], nearest):
                if v and d >= near_m:
                    untracked[(detected[t], detected_before.get(t, False))] += 1
                    untracked["mass"] += float(team[np.sum((centres - p) ** 2, axis=1) < near_m**2].sum())
        prev, detected_before = truth, detected
        world.advance({i: r.command.waypoint_m for i, r in results.items()})
    P, C = np.array(parts, dtype=OSPA_PARTS), np.array(counts, dtype=TARGET_COUNTS)
    R = np.array(rows, dtype=TRACKED_TARGET)
    floor = _oracle_floor(*_true_tracks(tracks_by_id), sc.world.noise_var_m2, sc.world.dt_s, seed, skip, c_m)
    print(f"tracking error budget, paper mission, seed {seed}, steps {skip}-{steps - 1} (c = {c_m:g} m, p = 1):")
    print(f"  OSPA {P['ospa_m'].mean():.3f} m = localisation {P['localisation_m'].mean():.3f} + cardinality "
          f"{P['cardinality_m'].mean():.3f}; oracle floor {floor:.3f} m")
    print(f"  targets {C['targets'].mean():.2f}, estimates {C['estimates'].mean():.2f} per step; "
          f"in some robot's view: {np.mean(in_view):.3f} of the targets")
    _print_by_view(R, near_m)
    _print_untracked(untracked, len(P), near_m)
    _print_lost(R, len(P))
    _print_by_speed(R)


def _record_truth(world, tracks_by_id: dict[int, list]) -> np.ndarray:
    """The targets' true positions now, each also appended to its track: id -> [(time_s, position)]."""
    truth = world.targets.positions_m.copy()
    for tid, p in zip(world.targets.ids.tolist(), truth):
        tracks_by_id.setdefault(tid, []).append((world.time_s, p))
    return truth


def _detected(readings: dict, ids: list[int], truth: np.ndarray) -> dict[int, bool]:
    """Target id -> whether some robot's detection of this step lies within 1.5 m (3 sigma) of it."""
    dets = np.concatenate([r.detections_m.reshape(-1, 2) for r in readings.values()])
    return {t: bool(len(dets)) and float(np.min(np.linalg.norm(dets - p, axis=1))) < 1.5 for t, p in zip(ids, truth)}


def _tracked_targets(g, cores: dict, readings: dict, results: dict, truth: np.ndarray, est: np.ndarray,
                     prev: np.ndarray, dt_s: float, c_m: float, near_m: float) -> tuple[dict, np.ndarray]:
    """One step's targets, column by column as :data:`TRACKED_TARGET` names them, and the team's PHD per cell."""
    from collections import Counter

    seen = np.zeros(g.size, bool)
    for r in readings.values():
        seen[np.asarray(r.seen_cells, dtype=np.int64)] = True
    view = seen[g.flat(g.world_to_cell(truth))] if len(truth) else np.zeros(0, bool)
    err, signed = _matched_errors(truth, est, c_m)
    moved = truth - prev if len(prev) == len(truth) else np.zeros_like(truth)
    holder, team = _holders(g, cores)
    h = holder[g.flat(g.world_to_cell(truth))] if len(truth) else np.zeros(0, int)
    per_holder = Counter(h.tolist())
    return {"in_view": view, "tracked": err < near_m, "error_m": err,
            "speed_m_s": np.linalg.norm(moved, axis=1) / dt_s,
            "along_track_m": np.einsum("ij,ij->i", signed, moved) / np.maximum(np.linalg.norm(moved, axis=1), 1e-12),
            "targets_in_holder_cell": [per_holder[x] if x >= 0 else 0 for x in h],
            "holder_distance_m": [np.linalg.norm(readings[x].pose_m - p) if x >= 0 else np.nan
                                  for x, p in zip(h, truth)],
            "holder_strategy": [results[x].strategy if x >= 0 else -1 for x in h]}, team


def _matched_errors(truth: np.ndarray, est: np.ndarray, c_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Each target's distance to the estimate OSPA matches it with (the optimal assignment, distances cut at
    ``c_m``; inf: none) and that estimate minus the target (0: none)."""
    from scipy.optimize import linear_sum_assignment

    err = np.full(len(truth), np.inf)
    signed = np.zeros((len(truth), 2))
    if len(truth) and len(est):
        d = np.linalg.norm(truth[:, None] - est[None], axis=-1)
        ti, ei = linear_sum_assignment(np.minimum(d, c_m))
        err[ti] = d[ti, ei]
        signed[ti] = est[ei] - truth[ti]
    return err, signed


def _holders(g, cores: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the robot that holds it in its PHD (-1: none) and the team's PHD."""
    holder, team = np.full(g.size, -1), np.zeros(g.size)
    for i in sorted(cores):
        c = cores[i]
        holder[c.held] = i
        team[c.held] += c.weights[c.held]
    return holder, team


def _true_tracks(tracks_by_id: dict[int, list]) -> tuple[dict, dict[float, list]]:
    """The true tracks as the oracle takes them, id -> (times (T,), positions (T, 2)), and the true positions
    by time: time_s -> [position]."""
    tracks = {t: (np.array([a for a, _ in v]), np.array([b for _, b in v])) for t, v in tracks_by_id.items()}
    truth_at: dict[float, list] = {}
    for tid, (ts, ps) in tracks.items():
        for t, p in zip(ts, ps):
            truth_at.setdefault(float(t), []).append(p)
    return tracks, truth_at


def _oracle_floor(tracks: dict, truth_at: dict[float, list], noise_var_m2: float, dt_s: float, seed: int,
                  skip: int, c_m: float, p_d: float = 1.0) -> float:
    """Mean OSPA (p = 1) of the oracle (:func:`world.oracle.oracle_estimates`, seeded by ``seed``) on the
    true tracks, from step ``skip`` on."""
    from world.metrics import ospa
    from world.oracle import oracle_estimates

    oracle = oracle_estimates(tracks, noise_var_m2, dt_s, np.random.default_rng([seed, 4]), p_d=p_d)
    return np.mean([ospa(np.array(truth_at[t]), oracle[t], c_m, 1.0) for t in sorted(oracle)[skip:]])


def _print_by_view(R: np.ndarray, near_m: float) -> None:
    """The targets in view and out of view (rows of :data:`TRACKED_TARGET`): how many have an estimate near."""
    for name, sel in (("in view", R["in_view"] > 0), ("out of view", R["in_view"] == 0)):
        if not sel.any():
            continue
        r = R[sel]
        tracked = r[r["tracked"] > 0]
        line = f"  {name}: {sel.sum()} target-steps, {len(tracked) / len(r):.3f} with an estimate within {near_m:g} m"
        if len(tracked):
            line += (f" (error mean {tracked['error_m'].mean():.3f} m, median "
                     f"{np.median(tracked['error_m']):.3f} m)")
        print(line)


def _print_untracked(untracked, steps: int, near_m: float) -> None:
    """The targets in view without an estimate near, per step: were they detected, and the PHD mass near them."""
    n_un = sum(v for key, v in untracked.items() if key != "mass")
    if n_un:
        print(f"  in view without an estimate within {near_m:g} m: {n_un / steps:.2f} targets per step; detected "
              f"(this step, the one before): " + ", ".join(
                  f"{'yes' if a else 'no'}/{'yes' if b else 'no'} {untracked[(a, b)] / n_un:.3f}"
                  for a in (True, False) for b in (True, False))
              + f"; the team's PHD mass within {near_m:g} m: mean {untracked['mass'] / n_un:.3f}")


def _print_lost(R: np.ndarray, steps: int) -> None:
    """The targets out of view and untracked, per step: whom their holder's cell holds, and how far it is."""
    from collections import Counter

    lost = R[(R["in_view"] == 0) & (R["tracked"] == 0)]
    if len(lost):
        share = Counter(min(int(k), 3) for k in lost["targets_in_holder_cell"])
        names = {0: "no holder", 1: "alone in its holder's cell", 2: "with 1 other target", 3: "with 2 or more others"}
        print(f"  out of view and untracked: {len(lost) / steps:.2f} targets per step; "
              + ", ".join(f"{names[k]} {share[k] / len(lost):.3f}" for k in sorted(share)))
        held = lost[lost["targets_in_holder_cell"] > 0]
        if len(held):
            strat = Counter(int(x) for x in held["holder_strategy"])
            print(f"    distance to its holder: mean {np.nanmean(held['holder_distance_m']):.1f} m, median "
                  f"{np.nanmedian(held['holder_distance_m']):.1f} m; holder's strategy (1 explore, 2 cover, 3 track): "
                  + ", ".join(f"{k}: {strat[k] / len(held):.3f}" for k in sorted(strat)))


def _print_by_speed(R: np.ndarray) -> None:
    """The targets in view and tracked, by speed: their error and its along-track part."""
    r = R[(R["in_view"] > 0) & (R["tracked"] > 0)]
    for lo, hi in ((0.0, 0.3), (0.3, 0.6), (0.6, 0.9), (0.9, 1.2), (1.2, np.inf)):
        b = r[(r["speed_m_s"] >= lo) & (r["speed_m_s"] < hi)]
        if len(b):
            print(f"  in view, speed {lo:.1f}-{hi:.1f} m/s: {len(b):6d} target-steps, error mean "
                  f"{b['error_m'].mean():.3f} m, along-track mean {b['along_track_m'].mean():+.3f} m")


#: The estimate extraction settings ``scout bench estimators`` scores: (peak density [1/m^2], region radius [m],
#: minimum mass); the first is the robots' default.
ESTIMATOR_VARIANTS = ((0.02, 2.0, 0.05),) + tuple(
    (pk, rr, mn) for pk in (0.02, 0.005, 0.0025, 0.001) for rr in (2.0, 3.0, 4.0) for mn in (0.05, 0.1)
    if (pk, rr, mn) != (0.02, 2.0, 0.05))


#: The "hold" variant of ``scout bench estimators``: (peak density [1/m^2], minimum mass) of the peaks it keeps
#: near the team's previous estimates, and how near [m] (a target moves at most 1.5 m a step).
HOLD_SETTING = (0.002, 0.005)
HOLD_RADIUS_M = 2.5


def bench_estimators(seed: int, steps: int, skip: int) -> None:
    """Mean OSPA (c = 10 m, p = 1) of each extraction setting over steps ``skip``..``steps-1`` and its second half.

    Each robot's estimates are re-extracted from its own PHD and its
    neighbours' near its cells, as :meth:`agents.core.RobotCore.finish`
    does, with a halo of the region radius plus the 1 m merge radius.

    One more variant, "hold" (not a robot option): the robots' setting,
    plus the peaks down to :data:`HOLD_SETTING` that lie within
    :data:`HOLD_RADIUS_M` of one of the team's "hold" estimates of the step
    before (and not within the 1 m merge radius of one it reports anyway):
    a target whose PHD mass collapsed after missed detections keeps its
    estimate. It uses the whole team's previous estimates, which no robot
    has.
    """
    from agents import phd as phdlib
    from world.metrics import ospa

    sc, world, run = _paper_mission(seed)
    g = world.geometry
    score = np.zeros((max(0, steps - skip), len(ESTIMATOR_VARIANTS) + 1, 2))
    held_before = np.zeros((0, 2))
    same_as_robots = True
    for k in range(steps):
        truth = world.targets.positions_m.copy()
        results = run.router.run_step({i: world.reading(i) for i in run.router.cores})
        if k >= skip:
            inputs = {halo: [c.estimate_input(halo) for _, c in sorted(run.router.cores.items())]
                      for halo in sorted({rr + 1.0 for _, rr, _ in ESTIMATOR_VARIANTS})}
            for v, (pk, rr, mn) in enumerate(ESTIMATOR_VARIANTS):
                est = [phdlib.extract_estimates(g, cells, w, min_mass=mn, peak_density_m2=pk, region_radius_m=rr,
                                                owned_cells=own)[0].reshape(-1, 2) for cells, w, own in inputs[rr + 1.0]]
                if v == 0:  # the robots' own setting must give the robots' own estimates
                    own_est = [r.estimates.positions_m.reshape(-1, 2) for _, r in sorted(results.items())]
                    same_as_robots &= all(np.array_equal(a, b) for a, b in zip(est, own_est))
                est_all = np.concatenate(est)
                score[k - skip, v] = (ospa(truth, est_all, 10.0, 1.0), len(est_all))
                if v == 0:
                    pk_h, mn_h = HOLD_SETTING
                    low = np.concatenate([phdlib.extract_estimates(g, cells, w, min_mass=mn_h, peak_density_m2=pk_h,
                                                                   region_radius_m=rr, owned_cells=own)[0].reshape(-1, 2)
                                          for cells, w, own in inputs[rr + 1.0]])
                    held_before = _hold(est_all, low, held_before)
                    score[k - skip, -1] = (ospa(truth, held_before, 10.0, 1.0), len(held_before))
        world.advance({i: r.command.waypoint_m for i, r in results.items()})
    half = score[len(score) // 2:]
    print(f"estimate extraction settings, paper mission, seed {seed}, steps {skip}-{steps - 1} and the second half "
          f"{skip + len(score) // 2}-{steps - 1} (OSPA c = 10 m, p = 1; the robots' setting first; it reproduces "
          f"the robots' own estimates: {same_as_robots}):")
    print("  peak [1/m^2]  region [m]  min mass    OSPA   estimates   OSPA (2nd half)  estimates")
    for v, (pk, rr, mn) in enumerate(ESTIMATOR_VARIANTS):
        print(f"  {pk:11.4f}  {rr:10.1f}  {mn:8.2f}  {score[:, v, 0].mean():6.3f}  {score[:, v, 1].mean():10.2f}"
              f"  {half[:, v, 0].mean():15.3f}  {half[:, v, 1].mean():9.2f}")
    print(f"  hold ({HOLD_SETTING[0]:g}, {HOLD_SETTING[1]:g} within {HOLD_RADIUS_M:g} m)    "
          f"{score[:, -1, 0].mean():6.3f}  {score[:, -1, 1].mean():10.2f}  {half[:, -1, 0].mean():15.3f}"
          f"  {half[:, -1, 1].mean():9.2f}")


def bench_phd_floor(seed: int, steps: int, skip: int) -> None:
    """The paper's filter seeing every target in every step: the floor of the PHD itself (c = 10 m, p = 1).

    The targets move as in the paper mission (seed ``seed``). A centralised
    grid PHD with the robots' model (their motion kernel, survival, birth,
    p_d and noise) starts from the prior on the true map, and each step
    takes one scan of a sensor whose field of view is all the free space:
    the robots' p_d and noise, and false alarms at the robots' density (the
    clutter rate per mean free area of a 12 m field of view over the map's
    free cells) or none. No planner is involved: this is what the filter
    can reach once every target is in view. Its estimates use the robots'
    extraction, and the "hold" variant of ``scout bench estimators``.
    Beside it, on the very same scans, the TOMB/P (:mod:`agents.tomb`:
    Bernoulli tracks with a constant-velocity model over the grid PHD of the
    undetected targets), and over the same true tracks: the study's oracle
    (a constant-velocity Kalman filter on the true associations, every
    target measured in every step) and the same oracle with the sensor's
    misses (it coasts through them), the limit of a filter that never loses
    a missed target.
    """
    import dataclasses

    from agents import phd as phdlib
    from protocol.grid import FREE
    from world.metrics import ospa_components
    from world.sensing import detect

    c_m = 10.0
    sc, world, run = _paper_mission(seed)
    g, cells = world.geometry, world.grid.cells
    cfg = sc.robot_config()
    model = cfg.phd_model(g)
    free = cells == FREE
    free_flat = np.flatnonzero(free.ravel())
    sensor = sc.world_config().sensor
    rng = np.random.default_rng([seed, 7])
    lam, fov_area_m2 = _clutter_per_scan(world, sensor, free_flat, rng)
    kernel = phdlib.motion_kernel(model, free)
    variants = {"clutter as the robots' density": lam, "no clutter": 0.0}
    filters = {name: (dataclasses.replace(model, clutter_rate=rate), phdlib.prior_grid(model, free))
               for name, rate in variants.items()}
    sensors = {name: dataclasses.replace(sensor, clutter_rate=rate) for name, rate in variants.items()}
    scores = {name: {"robots' extraction": [], "hold": []} for name in variants}
    counts = {name: {"robots' extraction": [], "hold": []} for name in variants}
    held = {name: np.zeros((0, 2)) for name in variants}
    tombs = _FloorTombs(model, free, kernel, {name: w for name, (_, w) in filters.items()})
    phd_cpu_s = 0.0  # predict and update, over every step and variant
    tracks_by_id: dict[int, list] = {}
    for k in range(steps):
        truth = _record_truth(world, tracks_by_id)
        for name, (m, w) in filters.items():
            z = detect(rng, sensors[name], g, cells, free_flat, truth)
            t0 = time.process_time()
            w = phdlib.update_grid(m, free, phdlib.predict_grid(m, free, w, kernel=kernel), free_flat, z)
            filters[name] = (m, w)
            phd_cpu_s += time.process_time() - t0
            tombs.step(name, m, z, k, truth if k >= skip else None, c_m)
            if k < skip:
                continue
            est, held[name] = _floor_estimates(g, free_flat, w.ravel()[free_flat], cfg.estimate_min_mass, held[name])
            for label, e in (("robots' extraction", est), ("hold", held[name])):
                scores[name][label].append(ospa_components(truth, e, c_m, 1.0))
                counts[name][label].append(len(e))
        world.advance({})
    tracks, truth_at = _true_tracks(tracks_by_id)
    print(f"the PHD's own floor, paper mission's targets, seed {seed}, steps {skip}-{steps - 1} (c = {c_m:g} m, "
          f"p = 1), every free cell in view, p_d {sensor.p_d:g}, noise {sensor.noise_var_m2:g} m^2:")
    print(f"  clutter at the robots' density: {lam:.2f} false alarms per scan of the whole map "
          f"({sensor.clutter_rate:g} per {fov_area_m2:.0f} m^2 of mean free field of view)")
    targets = np.mean([len(truth_at[t]) for t in sorted(truth_at)[skip:]])
    _print_parts("PHD, ", {(name, label): (scores[name][label], counts[name][label])
                           for name in variants for label in ("robots' extraction", "hold")}, 19, targets)
    tombs.report(targets)
    print(f"  CPU per filter step (predict and update of the whole map; the TOMB/P's with 3 rounds): PHD "
          f"{1e3 * phd_cpu_s / (steps * len(variants)):.1f} ms, TOMB/P {1e3 * tombs.cpu_s / (steps * len(variants)):.1f} ms")
    for p_d in (1.0, sensor.p_d):
        floor = _oracle_floor(tracks, truth_at, sensor.noise_var_m2, sc.world.dt_s, seed, skip, c_m, p_d)
        print(f"  oracle Kalman filter, p_d {p_d:g}{' (the study floor)' if p_d == 1.0 else ' (coasts through misses)'}"
              f": OSPA {floor:.3f} m")


class _FloorTombs:
    """The TOMB/P beside the PHD's floor, on each variant's very scans: with 3 rounds of belief propagation (its
    default, as a team runs it, :mod:`agents.tomb_filter`) and with 1 (what the further rounds are worth)."""

    def __init__(self, model, free: np.ndarray, kernel, priors: dict) -> None:
        from agents import tomb as tomblib

        self.lib, self.free, self.kernel = tomblib, free, kernel
        self.models = {"3 rounds": tomblib.TombModel(), "1 round": tomblib.TombModel(lbp_rounds=1)}
        self.F, self.Q = tomblib.cv_matrices(model.dt_s, self.models["3 rounds"].accel_psd_m2_s3)
        self.runs = [(name, r) for name in priors for r in self.models]
        self.state = {(name, r): (tomblib.Tracks.empty(), priors[name].ravel()) for name, r in self.runs}
        self.scores: dict[tuple, list] = {key: [] for key in self.runs}
        self.counts: dict[tuple, list] = {key: [] for key in self.runs}
        self.cpu_s = 0.0  # the 3-round filter's predict and update

    def step(self, name: str, model, z: np.ndarray, k: int, truth: np.ndarray | None, c_m: float) -> None:
        """Step ``k`` of variant ``name`` with its scan ``z``; scored against ``truth`` unless it is None."""
        from world.metrics import ospa_components

        tb, free = self.lib, self.free
        for rounds, tm in self.models.items():
            t0 = time.process_time()
            tracks, undetected = self.state[(name, rounds)]
            tracks, undetected = tb.predict(model, tm, tracks, undetected, free, self.kernel, self.F, self.Q)
            tracks, undetected = tb.scan_update(model, tm, tracks, undetected, free.ravel(),
                                                   np.flatnonzero(free.ravel()), z, k)
            self.state[(name, rounds)] = (tracks, undetected)
            if rounds == "3 rounds":
                self.cpu_s += time.process_time() - t0
            if truth is not None:
                est = tb.estimates(tracks, tm)
                self.scores[(name, rounds)].append(ospa_components(truth, est, c_m, 1.0))
                self.counts[(name, rounds)].append(len(est))

    def report(self, targets: float) -> None:
        _print_parts("TOMB/P, ", {key: (self.scores[key], self.counts[key]) for key in self.runs}, 16, targets)


def _print_parts(prefix: str, rows: dict, width: int, targets: float) -> None:
    """One line per ``(variant, label) -> (OSPA parts by step, estimates by step)``: the means."""
    for (name, label), (parts, counts) in rows.items():
        P = np.array(parts, dtype=OSPA_PARTS)
        print(f"  {prefix}{name:31s} {label:{width}s} OSPA {P['ospa_m'].mean():.3f} m = localisation "
              f"{P['localisation_m'].mean():.3f} + cardinality {P['cardinality_m'].mean():.3f}; estimates "
              f"{np.mean(counts):.2f} for {targets:.2f} targets")


def _clutter_per_scan(world, sensor, free_flat: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """The false alarms per scan of all the free space at the robots' density, and the mean free area of a
    field of view [m^2] that density is taken over (200 poses drawn from ``rng``)."""
    from protocol.grid import FREE
    from world.sensing import field_of_view

    g, cells = world.geometry, world.grid.cells
    poses = g.cell_to_world(g.unflat(rng.choice(free_flat, size=200, replace=False)))
    fov_area_m2 = np.mean([np.count_nonzero(cells.ravel()[field_of_view(world.occupied, g, q, sensor.range_m)] == FREE)
                           for q in poses]) * g.resolution_m**2
    return sensor.clutter_rate * free_flat.size * g.resolution_m**2 / fov_area_m2, fov_area_m2


def _floor_estimates(g, cells: np.ndarray, weights: np.ndarray, min_mass: float,
                     held_before: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A centralised PHD's estimates by the robots' extraction (``min_mass``), and its "hold" estimates
    (:func:`_hold`, after ``held_before``)."""
    from agents import phd as phdlib

    est = phdlib.extract_estimates(g, cells, weights, min_mass=min_mass)[0].reshape(-1, 2)
    pk_h, mn_h = HOLD_SETTING
    low = phdlib.extract_estimates(g, cells, weights, min_mass=mn_h, peak_density_m2=pk_h)[0].reshape(-1, 2)
    return est, _hold(est, low, held_before)


def _hold(est: np.ndarray, low: np.ndarray, held_before: np.ndarray) -> np.ndarray:
    """The "hold" estimates: ``est``, plus the weak peaks ``low`` within :data:`HOLD_RADIUS_M` of one of
    ``held_before`` (the hold estimates of the step before) and beyond the 1 m merge radius of ``est``."""
    keep = np.zeros(len(low), bool)
    if len(low) and len(held_before):
        keep = _min_distance(low, held_before) < HOLD_RADIUS_M
    if len(low) and len(est):
        keep &= _min_distance(low, est) > 1.0
    return np.concatenate([est, low[keep]])


def _min_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each point of ``a``, the distance to the nearest point of ``b`` [m]."""
    return np.min(np.linalg.norm(a[:, None] - b[None], axis=-1), axis=1)


def main(args) -> int:
    if args.which in ("tracking", "estimators", "phd-floor", "shadow") and not 0 <= args.skip < args.steps:
        from protocol.errors import ConfigError

        raise ConfigError(f"the figures are taken over steps --skip..--steps-1: need 0 <= skip < steps, "
                          f"got skip {args.skip} and steps {args.steps}", "bench.skip")
    if args.which == "visibility":
        bench_visibility(args.repeats)
    elif args.which == "robot":
        bench_robot(args.robots, args.steps, args.warmup)
    elif args.which == "phd-gap":
        bench_phd_gap(args.robots, args.steps, args.plot)
    elif args.which == "tracking":
        bench_tracking(args.seed, args.steps, args.skip)
    elif args.which == "estimators":
        bench_estimators(args.seed, args.steps, args.skip)
    elif args.which == "phd-floor":
        bench_phd_floor(args.seed, args.steps, args.skip)
    elif args.which == "shadow":
        bench_shadow(args.seed, args.steps, args.skip)
    elif args.which == "scale":
        from pathlib import Path

        from deploy import scale
        from protocol.errors import ConfigError

        sizes = [int(v) for v in args.sizes.split(",") if v.strip()]
        engines = [v.strip() for v in args.engines.split(",") if v.strip()]
        if not sizes or min(sizes) < 1 or not engines or set(engines) - {"inmemory", "processes"}:
            raise ConfigError(f"need sizes >= 1 and engines among inmemory, processes; got {args.sizes!r} "
                              f"and {args.engines!r}", "bench.scale")
        if not (0 < args.explored <= 1 and args.window >= 1 and args.max_steps >= 1 and args.agents_per_process >= 1):
            raise ConfigError("need 0 < --explored <= 1, --window >= 1, --max-steps >= 1, --agents-per-process >= 1",
                              "bench.scale")
        if not args.horizon > 0:
            raise ConfigError(f"must be > 0, got {args.horizon!r}", "bench.scale --horizon")
        if args.processes is not None and args.processes < 1:
            raise ConfigError(f"must be >= 1, got {args.processes!r}", "bench.scale --processes")
        return scale.main(sizes, engines, args.seed, args.explored, args.window, args.max_steps, Path(args.out),
                          args.agents_per_process, args.map, args.fleet, args.horizon, args.processes)
    else:
        bench_world(args.robots, args.steps)
    return 0
