"""A seeded mission's fingerprint: one digest per step of everything a speed-up must leave unchanged.

Each step's digest covers the step's OSPA, explored fraction, true and
estimated counts and strategies, and for every robot (in id order) the PHD
weights and the cells it holds, its waypoint, goal, beta, U, links, cell
neighbours and estimates, all as exact bytes. Traffic (what travels and how
many bytes) is not in it: a change of the wire may change that, never the
results.

``python tests/fingerprint.py --write [NAME]`` records the fingerprints of
:data:`MISSIONS` in ``tests/data/fingerprints.json`` (do so only for a change
that is meant to change results, a named bug fix, and say so in its commit);
``tests/test_fingerprint.py`` checks them.
"""

from __future__ import annotations

import protocol  # noqa: F401  (first: it holds numpy's SIMD dispatch below AVX-512, as every scout process does)

import hashlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from agents.core import RobotCore
from agents.geodesic import GraphCache
from agents.router import InMemoryRouter
from deploy import scenario as scen
from deploy.inmemory import InMemoryKills, InMemoryRun
from deploy.maps import fleet_starts, load_map
from world.sim import World

FILE = Path(__file__).parent / "data" / "fingerprints.json"

#: name -> (mission overrides, robot overrides[, kills[, world overrides]]). The paper mission while it
#: explores, a small building explored early, whose late steps share distance fields (the steady state),
#: one whose robots die inside their steps (kills as ``--fault kill:ROBOT@STEP`` does them in memory:
#: steps tried again, mirrors taken over), and a spread fleet with a cell horizon whose graphs cover
#: their robots' neighbourhoods (``scout bench scale``'s fleet, small).
MISSIONS = {
    "paper-20-robots": (dict(map="paper", robots=20, targets=20, duration_s=30.0, seed=0), {}),
    "procedural-6-robots": (dict(map="procedural:3", robots=6, targets=6, duration_s=130.0, seed=2), {}),
    "procedural-6-robots-two-killed": (dict(map="procedural:3", robots=6, targets=6, duration_s=60.0, seed=5), {},
                                       [(2, 17), (4, 31)]),
    "spread-20-robots-horizon": (dict(map="procedural:1:120x120", robots=20, targets=20, duration_s=40.0, seed=4,
                                      deployment="spread"),
                                 dict(link_discovery="radio", cell_horizon_m=12.0, link_range_m=16.0), [],
                                 dict(radio_range_m=16.0, start_radio_range_m=32.0)),
}


def _update(h, *arrays) -> None:
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())


def mission_fingerprint(mission: dict, robot: dict | None = None, kills: list = (), world: dict | None = None,
                        shared: bool = False) -> list[str]:
    """The per-step digests (hex) of the in-memory mission with these scenario overrides.

    ``kills``: ``(robot, step)`` pairs, each killed at a moment inside its step
    (:class:`~deploy.inmemory.InMemoryKills`). ``shared``: the cores share one
    :class:`~agents.geodesic.GraphCache` (as the in-memory engine's do); else
    each has its own, as a robot alone in its process.
    """
    sc = scen.with_overrides(scen.Scenario(), mission=mission, robot=robot or {}, world=world or {})
    sc, _ = scen.resolve_map(sc)
    m = sc.mission
    grid = load_map(m.map, m.resolution_m, m.start_m)
    world = World(grid, fleet_starts(grid, m.robots, m.deployment), sc.world_config(), seed=m.seed)
    graphs = GraphCache() if shared else None
    cores = {i: RobotCore(i, grid.geometry, sc.robot_config(), graphs) for i in world.robots}
    deaths = InMemoryKills([("kill", r, k, 0.0) for r, k in kills], seed=m.seed)
    run = InMemoryRun(world, InMemoryRouter(dict(cores), on_delivery=deaths.on_delivery))
    out = []
    for step in range(sc.steps):
        deaths.begin_step(step, run.router)
        met = run.step(m.ospa_c_m, m.ospa_p)
        deaths.end_step(run.router)
        h = hashlib.blake2b(digest_size=16)
        _update(h, np.array([met.time_s, met.explored, met.ospa_m]), np.array([met.true_count, met.est_count]),
                np.array(sorted(met.strategies.items()), dtype=np.int64).reshape(-1, 2))
        for i in sorted(run.router.cores):  # (the live ones)
            c, r = cores[i], cores[i].result
            _update(h, c.weights, c.held, r.command.waypoint_m, r.goal_m, np.array([r.beta_m, r.nusc_U]),
                    np.array(r.links, dtype=np.int64), np.array(r.neighbours, dtype=np.int64),
                    r.estimates.positions_m, r.estimates.weights, np.array([r.strategy]))
        out.append(h.hexdigest())
    return out


def main(argv: list[str]) -> int:
    if argv[:1] != ["--write"]:
        print(__doc__)
        return 2
    data = {name: mission_fingerprint(*spec) for name, spec in MISSIONS.items()
            if argv[1:] in ([], [name])}
    if FILE.exists():
        data = {**json.loads(FILE.read_text()), **data}
    FILE.write_text(json.dumps(data, indent=1) + "\n")
    print(f"wrote {FILE}: " + ", ".join(f"{k} ({len(v)} steps)" for k, v in data.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
