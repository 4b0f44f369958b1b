"""``scout bench scale``: what a robot costs as the team and its building grow together.

The paper claims "constant per-robot requirements independent of
environment size or robot count". This benchmark runs fleets of N robots
(default 10, 20, 50, 100, 200) in procedural buildings grown with the
fleet: a square building whose side keeps about the paper mission's free
area per robot (427 m^2: 8532 m^2 of free space for 20 robots), with N
targets, everything else as in the paper mission. The fleet (``--fleet``)
is by default spread over the building at that density from the start
(:data:`FLEETS`): a fleet that enters in one clump has N - 1 links a robot
until it has spread out (every robot within ``link_range_m``, whose field
of view can reach the others' cells), and exploring a building grown for
200 robots from one door takes hours here. A spread fleet finds its links
by radio and bounds each robot's power cell by a horizon (``--horizon``,
``robot.cell_horizon_m``), without which every robot works out the
diagram over the whole explored map, a cost that grows with the building.
``--fleet entrance`` runs the paper mission's fleet. For each size and engine
it takes the figures over a window of steps after the exploration phase
(from the first step at which the explored fraction reaches ``--explored``,
99 % by default, or stops growing, by :func:`exploration_over`, for
``--window`` steps; before that the team is still exploring, and each new
free cell in a robot's graph window makes it rebuild its graph), and
reports medians over the window:

- CPU per robot-step [ms] (the in-memory engine: this process's CPU for
  each step; processes: the CPU of every process of the run, world and
  supervisor included, over the window, divided by its robot-steps), and
  wall time per step [ms];
- neighbour messages and bytes per robot-step, by message kind (the
  in-memory engine's count, the same messages as the processes send; the
  processes' own counters add 4 bytes of CRC per frame);
- links per robot;
- memory: PSS per robot process [MB] (processes, sampled mid-window from
  ``/proc/PID/smaps_rollup``, median over the processes, each holding
  ``--agents-per-process`` robots), and for the in-memory engine the
  process's PSS divided by the robots.

It writes ``scale.csv`` and ``scale.png`` (matplotlib) to ``--out`` and
prints a table. ``--map`` runs every size on that map instead (e.g. the
paper mission in both engines: ``--sizes 20 --map paper --fleet entrance
--agents-per-process 1``). Figures only: nothing is asserted.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import statistics
import subprocess
import time
from pathlib import Path

from deploy.launch import process_name

#: Free area per robot of the paper mission [m^2] (8532 m^2 of free space, 20 robots).
FREE_AREA_PER_ROBOT_M2 = 8532.0 / 20.0
#: About the share of a procedural building's area that is free (its walls take the rest).
PROCEDURAL_FREE_SHARE = 0.75


def building_for(robots: int, seed: int) -> str:
    """The procedural building of a fleet of ``robots``: its map spec (``procedural:SEED:WxH``)."""
    side_m = round(math.sqrt(robots * FREE_AREA_PER_ROBOT_M2 / PROCEDURAL_FREE_SHARE))
    return f"procedural:{seed}:{side_m}x{side_m}"


#: How a fleet is deployed and sized (``--fleet``): "spread" starts every robot at the steady density
#: (``mission.deployment = "spread"``, linked at step 0 up to ``SPREAD_START_RADIO_M``), finds links by radio
#: (``robot.link_discovery = "radio"``, the radio range the link range, so no radio link lies past it) and
#: bounds each cell by ``--horizon``; "entrance"
#: is the paper mission's fleet (one clump at the map's start, exact whole-map cells).
FLEETS = ("spread", "entrance")
#: The default cell horizon of a spread fleet [m]: twice the link range, past any steady-state cell.
SPREAD_HORIZON_M = 48.0
#: A spread fleet's step-0 radio range [m]: about twice its spacing (sqrt(427 m^2 / 0.75) ~ 24 m apart),
#: so that the robots whose first cells can border are linked when they share out the prior PHD.
SPREAD_START_RADIO_M = 48.0


def _scenario(robots: int, seed: int, max_steps: int, map_spec: str | None = None, fleet: str = "spread",
              horizon_m: float = SPREAD_HORIZON_M, agents_per_process: int = 1):
    from agents.config import RobotConfig
    from deploy import scenario as scen

    mission = dict(map=map_spec or building_for(robots, seed), robots=robots, targets=robots, seed=seed,
                   duration_s=float(max_steps), agents_per_process=agents_per_process)
    if fleet == "entrance":
        return scen.with_overrides(scen.Scenario(), mission=mission)
    return scen.with_overrides(scen.Scenario(), mission=dict(mission, deployment="spread"),
                               world=dict(radio_range_m=RobotConfig.link_range_m,
                                          start_radio_range_m=SPREAD_START_RADIO_M),
                               robot=dict(link_discovery="radio", cell_horizon_m=float(horizon_m)))


#: The exploration phase is over when the explored fraction reaches the threshold, or when it grew by
#: less than PLATEAU_GAIN over the last PLATEAU_STEPS steps (Algorithm 1 does not always explore a
#: building completely: a room whose frontiers are in no robot's cell can stay unseen).
PLATEAU_STEPS = 50
PLATEAU_GAIN = 0.002


def exploration_over(explored_by_step: list[float], threshold: float) -> bool:
    """Is the exploration phase over after these steps' explored fractions?"""
    if explored_by_step and explored_by_step[-1] >= threshold:
        return True
    return len(explored_by_step) > PLATEAU_STEPS and \
        explored_by_step[-1] - explored_by_step[-1 - PLATEAU_STEPS] < PLATEAU_GAIN


def pss_mb(pid: int) -> float | None:
    """The proportional set size of process ``pid`` [MB], or None if it cannot be read."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _cpu_s(pid: int) -> float:
    """User + system CPU [s] of ``pid`` so far (0 if it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def run_inmemory(robots: int, seed: int, explored: float, window: int, max_steps: int,
                 map_spec: str | None = None, fleet: str = "spread", horizon_m: float = SPREAD_HORIZON_M) -> dict:
    """One size in the in-memory engine: per-step CPU and wall, traffic by kind, links, PSS."""
    from agents.core import RobotCore
    from agents.router import InMemoryRouter
    from deploy import scenario as scen
    from deploy.inmemory import InMemoryRun
    from deploy.maps import fleet_starts, load_map
    from world.sim import World

    sc, _ = scen.resolve_map(_scenario(robots, seed, max_steps, map_spec, fleet, horizon_m))
    m = sc.mission
    grid = load_map(m.map, m.resolution_m, m.start_m)
    world = World(grid, fleet_starts(grid, m.robots, m.deployment), sc.world_config(), seed=m.seed)
    cores = {i: RobotCore(i, grid.geometry, sc.robot_config()) for i in world.robots}
    run = InMemoryRun(world, InMemoryRouter(dict(cores)))
    cpu, wall, links = [], [], []
    kinds: dict[str, list[int]] = {}
    start = explored_at_start = None
    pss = None
    history: list[float] = []
    for step in range(max_steps):
        by_kind = getattr(run.router, "sent_by_kind", {})  # (absent from routers before the counter)
        before = {k: list(v) for k, v in by_kind.items()}
        c0, w0 = time.process_time(), time.perf_counter()
        met = run.step()
        c1, w1 = time.process_time(), time.perf_counter()
        history.append(met.explored)
        if start is None and exploration_over(history, explored):
            start, explored_at_start = step, met.explored
        if start is None:
            continue
        n = len(run.router.cores)
        cpu.append((c1 - c0) / n)
        wall.append(w1 - w0)
        links.append(statistics.median(len(c.result.links) for c in run.router.cores.values()))
        for k, (msgs, nbytes) in by_kind.items():
            b = before.get(k, [0, 0])
            t = kinds.setdefault(k, [0, 0])
            t[0] += msgs - b[0]
            t[1] += nbytes - b[1]
        if len(cpu) == window // 2:
            pss = pss_mb(os.getpid())
        if len(cpu) >= window:
            break
    fig = _figures("inmemory", robots, m.map, grid, start, cpu, wall, links, kinds,
                   None if pss is None else pss / robots)
    fig.update(robots_per_process=robots, explored_at_window=explored_at_start)
    return fig


def run_processes(robots: int, seed: int, explored: float, window: int, max_steps: int, out: Path,
                  agents_per_process: int, map_spec: str | None = None, fleet: str = "spread",
                  horizon_m: float = SPREAD_HORIZON_M) -> dict:
    """One size as processes (``scout run``): CPU of every process over the window, wall per step, PSS."""
    from deploy import scenario as scen
    from deploy.launch import scout_command

    sc, _ = scen.resolve_map(_scenario(robots, seed, max_steps, map_spec, fleet, horizon_m, agents_per_process))
    out.mkdir(parents=True, exist_ok=True)
    run_out = out / f"processes-{robots}"
    scenario_file = out / f"processes-{robots}.toml"
    scenario_file.write_text(sc.to_toml())
    args = scout_command("run", "--scenario", str(scenario_file), "--out", str(run_out),
                         "--force")  # (an earlier bench's run)
    log = open(out / f"processes-{robots}.log", "wb")
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    log.close()
    try:
        start, explored_at_start, marks, pss = _follow_window(proc, run_out, explored, window)
    finally:
        _stop_run(proc)
    if len(marks) < 2:
        raise RuntimeError(f"processes, {robots} robots: the run ended before its window (see {run_out})")
    (s0, w0, c0), (s1, w1, c1) = marks
    steps = s1 - s0
    robot_steps = steps * robots
    summary = {}
    try:
        summary = json.loads((run_out / "summary.json").read_text())
    except (OSError, ValueError):
        pass
    fig = _figures("processes", robots, sc.mission.map, None, start, [], [], [], {}, statistics.median(pss)
                   if pss else None)
    fig.update(robots_per_process=agents_per_process, explored_at_window=explored_at_start, cpu_ms=1e3 * (c1 - c0) / robot_steps, wall_ms=1e3 * (w1 - w0) / steps,
               processes_total_bytes_per_robot_step=sum(v["bytes"] for v in summary.get("traffic_by_kind", {})
                                                        .values()) / max(1, summary.get("steps_evaluated", 1) * robots))
    return fig


def _follow_window(proc: subprocess.Popen, run_out: Path, explored: float,
                   window: int) -> tuple[int | None, float | None, list, list[float]]:
    """Follow a run's ``metrics.csv`` while its process runs, until the window is over: the window's first
    step and the explored fraction then, (step, wall, CPU of every process) at its start and its end, and the
    PSS [MB] of each robot process mid-window."""
    metrics = run_out / "metrics.csv"

    def rows() -> list[dict[str, str]]:
        try:
            return list(csv.DictReader(metrics.read_text().splitlines()))
        except OSError:
            return []

    marks = []  # (step, wall, cpu) at the window's start and end
    pss: list[float] = []
    start = explored_at_start = None
    while proc.poll() is None:
        time.sleep(0.05)
        r = rows()
        if not r:
            continue
        step, frac = int(r[-1]["step"]), float(r[-1]["explored_fraction"])
        if start is None and exploration_over([float(x["explored_fraction"]) for x in r], explored):
            start, explored_at_start = step, frac
            marks.append((step, time.perf_counter(), _fleet_cpu(run_out)))
        elif start is not None and step >= start + window // 2 and not pss:
            pss = [v for pid, line in _processes_of(run_out).items() if process_name(pid).startswith("scout-robot")
                   if (v := pss_mb(pid)) is not None]
        if start is not None and step >= start + window:
            marks.append((step, time.perf_counter(), _fleet_cpu(run_out)))
            break
    return start, explored_at_start, marks, pss


def _stop_run(proc: subprocess.Popen) -> None:
    """Stop a run still going as Ctrl-C does (SIGINT to its process group); kill it if it has not ended
    after 120 s."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def _processes_of(out: Path) -> dict[int, str]:
    """Live processes whose command line names ``out`` (every process of a run does): pid -> line."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            line = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(out) in line:
            found[int(entry.name)] = line
    return found


def _fleet_cpu(out: Path) -> float:
    return sum(_cpu_s(pid) for pid in _processes_of(out))


def _figures(engine: str, robots: int, map_spec: str, grid, start, cpu, wall, links, kinds, pss) -> dict:
    n = max(1, len(cpu) * robots)
    fig = dict(engine=engine, robots=robots, map=map_spec, window_start_step=start, window_steps=len(cpu),
               cpu_ms=1e3 * statistics.median(cpu) if cpu else float("nan"),
               wall_ms=1e3 * statistics.median(wall) if wall else float("nan"),
               links=statistics.median(links) if links else float("nan"),
               pss_mb=pss if pss is not None else float("nan"))
    if grid is not None:
        fig["free_m2_per_robot"] = float(grid.free.sum()) * grid.geometry.resolution_m ** 2 / robots
    fig["messages"] = sum(v[0] for v in kinds.values()) / n if kinds else float("nan")
    fig["kb"] = sum(v[1] for v in kinds.values()) / n / 1e3 if kinds else float("nan")
    for k, (m, b) in sorted(kinds.items()):
        fig[f"messages:{k}"] = m / n
        fig[f"kb:{k}"] = b / n / 1e3
    return fig


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for engine, style in (("inmemory", "o-"), ("processes", "s--")):
        rs = [r for r in rows if r["engine"] == engine and not math.isnan(r["cpu_ms"])]
        if not rs:
            continue
        n = [r["robots"] for r in rs]
        ax[0].plot(n, [r["cpu_ms"] for r in rs], style, label=engine)
        ax[1].plot(n, [r["kb"] for r in rs if "kb" in r] if engine == "inmemory" else
                   [r.get("processes_total_bytes_per_robot_step", float("nan")) / 1e3 for r in rs], style,
                   label=engine)
        ax[2].plot(n, [r["pss_mb"] for r in rs], style, label=engine)
    for a, title in zip(ax, ("CPU per robot-step [ms]", "bytes per robot-step [KB]", "PSS per process [MB]")):
        a.set_xscale("log")
        a.set_xlabel("robots")
        a.set_title(title)
        a.set_ylim(bottom=0)
        a.grid(True, alpha=0.3)
        a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def robots_per_process(robots: int, agents_per_process: int, processes: int | None) -> int:
    """Robots in each process of a fleet of ``robots``: ``agents_per_process``, or as many as spread the fleet
    over ``processes`` processes (the same number of processes at every size, so that what grows with the team
    is told apart from what grows with the processes sharing the host's cores)."""
    return agents_per_process if processes is None else math.ceil(robots / processes)


def main(sizes: list[int], engines: list[str], seed: int, explored: float, window: int, max_steps: int,
         out: Path, agents_per_process: int, map_spec: str | None = None, fleet: str = "spread",
         horizon_m: float = SPREAD_HORIZON_M, processes: int | None = None) -> int:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in sizes:
        for engine in engines:
            t = time.perf_counter()
            if engine == "inmemory":
                r = run_inmemory(n, seed, explored, window, max_steps, map_spec, fleet, horizon_m)
            else:
                r = run_processes(n, seed, explored, window, max_steps, out,
                                  robots_per_process(n, agents_per_process, processes), map_spec, fleet, horizon_m)
            r["bench_wall_s"] = time.perf_counter() - t
            r["fleet"] = fleet if fleet == "entrance" else f"spread, horizon {horizon_m:g} m"
            rows.append(r)
            print(f"{engine:9s} {n:4d} robots {r['map']:26s} window from step {r['window_start_step']} "
                  f"({r['explored_at_window']:.1%} explored): "
                  f"CPU {r['cpu_ms']:7.2f} ms/robot-step, wall {r['wall_ms']:8.1f} ms/step, "
                  f"{r.get('kb', float('nan')):7.1f} KB/robot-step, links {r['links']}, "
                  f"PSS {r['pss_mb']:6.1f} MB per process of {r['robots_per_process']} ({r['bench_wall_s']:.0f} s)", flush=True)
            _write(rows, out)
    base = {e: next((r["cpu_ms"] for r in rows if r["engine"] == e), None) for e in engines}
    print("\n| engine | robots | map | CPU ms/robot-step | x smallest | wall ms/step | KB/robot-step | links | PSS MB/process (robots in it) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = r["cpu_ms"] / base[r["engine"]] if base[r["engine"]] else float("nan")
        print(f"| {r['engine']} | {r['robots']} | {r['map']} | {r['cpu_ms']:.2f} | {ratio:.2f} | {r['wall_ms']:.1f} | "
              f"{r.get('kb', float('nan')):.1f} | {r['links']} | {r['pss_mb']:.1f} ({r['robots_per_process']}) |")
    print(f"\nwrote {out / 'scale.csv'} and {out / 'scale.png'}")
    return 0


def _write(rows: list[dict], out: Path) -> None:
    names = sorted({k for r in rows for k in r}, key=lambda k: (":" in k, k))
    with open(out / "scale.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        for r in rows:
            w.writerow(r)
    _plot(rows, out / "scale.png")
