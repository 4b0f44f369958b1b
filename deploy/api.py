"""scout from Python: build a scenario, run it on either engine, get its results back as arrays.

    from deploy import api

    sc = api.scenario(mission={"robots": 10, "targets": 10, "duration_s": 300, "seed": 1})
    res = api.run(sc, "runs/ten", engine="inmemory")      # or engine="processes"
    res.metrics["ospa_m"]                                  # one value per step (metrics.csv)
    res.truth(step=100), res.estimates(step=100)           # (n, 2) positions [m]
    res.summary["mean_ospa_last_1000s_m"]                  # summary.json
    api.load("runs/ten")                                   # the same results, read back from the folder

A run writes the same folder as ``scout run`` (``metrics.csv``, ``targets.csv``,
``summary.json``, ``scenario.toml``; the processes engine also the recording),
and :class:`Results` is read from those files, so a run made by the command
line loads the same way.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy import scenario as scen
from protocol.errors import ConfigError

ENGINES = ("inmemory", "processes")


def scenario(base: str | Path | None = None, *, mission: dict | None = None, world: dict | None = None,
             robot: dict | None = None, faults: list[str] | None = None) -> scen.Scenario:
    """A validated scenario: the defaults (the paper's mission) or the TOML file ``base``, with these settings
    changed (the names of the scenario file's ``[mission]``, ``[world]`` and ``[robot]`` tables; ``faults``
    as ``--fault`` takes them)."""
    sc = scen.load(base) if base is not None else scen.Scenario()
    return scen.with_overrides(sc, mission=mission, world=world, robot=robot, faults=faults)


@dataclass(frozen=True)
class Results:
    """A run's results, from its folder ``out``.

    ``metrics``: every column of ``metrics.csv`` as an array, one value per
    step evaluated (``step``, ``time_s``, ``ospa_m``, ``explored_fraction``,
    ...). ``targets``: the rows of ``targets.csv`` (``time_s``, ``kind`` of
    ``truth`` or ``estimate``, ``id``, ``x_m``, ``y_m``) as arrays.
    """

    out: Path
    summary: dict
    metrics: dict[str, np.ndarray]
    targets: dict[str, np.ndarray]

    def _at(self, kind: str, step: int) -> np.ndarray:
        steps = self.metrics["step"]
        if step not in steps:
            raise ConfigError(f"step {step} was not evaluated (steps {int(steps.min())}..{int(steps.max())})"
                              if len(steps) else "no step was evaluated", "step")
        t = self.metrics["time_s"][int(np.flatnonzero(steps == step)[0])]
        rows = (self.targets["kind"] == kind) & np.isclose(self.targets["time_s"], t)
        return np.column_stack([self.targets["x_m"][rows], self.targets["y_m"][rows]])

    def truth(self, step: int) -> np.ndarray:
        """The true target positions at ``step``, ``(n, 2)`` [m]."""
        return self._at("truth", step)

    def estimates(self, step: int) -> np.ndarray:
        """The team's target estimates at ``step``, ``(m, 2)`` [m]."""
        return self._at("estimate", step)


def _columns(path: Path, numeric: set[str] | None = None) -> dict[str, np.ndarray]:
    """The columns of a CSV file with a header, by name: numbers as arrays (all columns, or ``numeric``)."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        names = next(reader)
        rows = list(reader)
    out = {}
    for n, name in enumerate(names):
        values = [r[n] for r in rows]
        if numeric is None or name in numeric:
            out[name] = np.array(values, dtype=float) if values else np.zeros(0)
            if name in ("step", "id", "true_targets", "estimated_targets") or name.startswith("robots_"):
                out[name] = out[name].astype(np.int64)
        else:
            out[name] = np.array(values, dtype=str)
    return out


def load(out: str | Path) -> Results:
    """The results of the run in folder ``out`` (made by :func:`run` or ``scout run``)."""
    out = Path(out)
    try:
        summary = json.loads((out / "summary.json").read_text())
        metrics = _columns(out / "metrics.csv")
        targets = _columns(out / "targets.csv", numeric={"time_s", "id", "x_m", "y_m"})
    except (OSError, ValueError, StopIteration) as e:
        raise ConfigError(f"not the folder of a run ({e})", str(out)) from None
    return Results(out, summary, metrics, targets)


def run(sc: scen.Scenario, out: str | Path, engine: str = "inmemory", force: bool = False, **options) -> Results:
    """Run ``sc`` on ``engine`` (``inmemory``: every robot core in this process; ``processes``: a process per
    robot over Zenoh, as ``scout run``) into the folder ``out``; its results.

    ``force`` replaces an earlier run in ``out``; ``options`` go to
    :func:`deploy.run.run_mission` (processes only: ``viewer``,
    ``router_endpoint``, ``credentials``, ...).
    """
    if engine not in ENGINES:
        raise ConfigError(f"must be one of {ENGINES}, got {engine!r}", "engine")
    out = Path(out)
    if engine == "inmemory":
        if options:
            raise ConfigError(f"the in-memory engine takes no {sorted(options)}", "options")
        from deploy.inmemory import run_inmemory

        run_inmemory(sc, out, force=force)
    else:
        from deploy.run import run_mission

        run_mission(sc, out, force=force, **options)
    return load(out)


__all__ = ["ENGINES", "Results", "load", "run", "scenario"]
