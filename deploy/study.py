"""A study file of ``scout experiment``: the study TOML, checked, and the runs it names.

A study file (``deploy/studies/fig4.toml`` is the paper's Fig. 4) has

- ``[study]``: ``name``, ``description``, ``seeds``;
- ``[base]``: a base scenario, by scenario table (``[base.mission]``,
  ``[base.world]``, ``[base.robot]``); ``--scenario FILE`` replaces it;
- ``[configs.NAME]``: one per configuration, overrides of the base by
  table (``[configs.voronoi.robot] partition = "voronoi"``);
- ``[[figure.panels]]``: ``title``, ``configs`` and their ``labels``, one
  panel per comparison of ``<study>.png`` (``fig4.png``).

Each run (configuration x seed) is a :class:`RunSpec`: its resolved
scenario and its folder ``OUT/<config>/seed<K>/``. A run whose folder holds
a complete result (``summary.json`` of a run that evaluated every step,
without failure or stall) for the same resolved scenario (``scenario.toml``,
byte for byte) is complete (:func:`is_complete`): the study does not run it
again. The runs go out in :mod:`deploy.study_runner`; their results are read
in :mod:`deploy.study_series` and summarised in :mod:`deploy.study_report`.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

from deploy import scenario as scen
from protocol.errors import ConfigError

STUDIES = Path(__file__).resolve().parent / "studies"


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    description: str
    seeds: tuple[int, ...]
    base: dict[str, Any]
    configs: dict[str, dict[str, Any]]
    panels: tuple[dict[str, Any], ...]


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a study: a resolved scenario and its folder."""

    config: str
    seed: int
    scenario_toml: str  # the resolved scenario, as scout run writes it
    out: str
    engine: str
    steps: int


def list_studies() -> dict[str, str]:
    """The built-in studies: name -> description."""
    return {p.stem: load_study(p).description for p in sorted(STUDIES.glob("*.toml"))}


def study_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    builtin = STUDIES / f"{name_or_path}.toml"
    if not builtin.exists():
        raise ConfigError(f"no built-in study {name_or_path!r} (built-in: {', '.join(list_studies())}) "
                          "and no such file", "study")
    return builtin


def load_study(path: str | Path) -> Study:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"cannot read {p}: {e.strerror}", "study") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p} is not valid TOML: {e}", "study") from None
    unknown = set(data) - {"study", "base", "configs", "figure"}
    if unknown:
        raise ConfigError(f"unknown table(s) {sorted(unknown)}; use [study], [base], [configs.NAME], "
                          "[[figure.panels]]", "study")
    st = data.get("study", {})
    configs = data.get("configs", {})
    if not configs or not all(isinstance(v, dict) for v in configs.values()):
        raise ConfigError("needs at least one [configs.NAME] table", "study.configs")
    seeds = st.get("seeds", [0])
    if not isinstance(seeds, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise ConfigError(f"must be a list of integers, got {seeds!r}", "study.seeds")
    panels = tuple(data.get("figure", {}).get("panels", [{"title": st.get("name", p.stem),
                                                            "configs": list(configs)}]))
    for k, panel in enumerate(panels):
        missing = [c for c in panel.get("configs", []) if c not in configs]
        if missing:
            raise ConfigError(f"names configurations {missing} that the study does not have", f"figure.panels[{k}]")
    study = Study(str(st.get("name", p.stem)), str(st.get("description", "")), tuple(seeds),
                  data.get("base", {}), configs, panels)
    for name in configs:  # a bad value fails now, by name, before anything runs
        try:
            scenario_for(study, name, study.seeds[0] if study.seeds else 0)
        except ConfigError as e:
            raise ConfigError(str(e), f"configs.{name}") from None
    return study


def _merge(base: dict, over: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for table, values in over.items():
        if not isinstance(values, dict):
            raise ConfigError("must be a table of a scenario ([mission], [world], [robot])", table)
        out[table] = {**out.get(table, {}), **values}
    return out


def scenario_for(study: Study, config: str, seed: int, base: dict | None = None,
                 mission: dict | None = None) -> scen.Scenario:
    """The scenario of one run: base (or ``base``), then the configuration, then ``mission`` overrides, then the seed."""
    data = _merge(study.base if base is None else base, study.configs[config])
    data = _merge(data, {"mission": {**{k: v for k, v in (mission or {}).items() if v is not None}, "seed": seed}})
    return scen.from_dict(data)


def plan(study: Study, out: Path, *, seeds=None, configs=None, base: dict | None = None,
         mission: dict | None = None, engine: str = "processes") -> list[RunSpec]:
    """Every run of the study, in configuration then seed order, each with its resolved scenario."""
    names = list(study.configs) if configs is None else list(configs)
    unknown = [c for c in names if c not in study.configs]
    if unknown:
        raise ConfigError(f"unknown configuration(s) {unknown} (the study has {', '.join(study.configs)})", "configs")
    specs = []
    for c in names:
        for k in (study.seeds if seeds is None else seeds):
            sc, _ = scen.resolve_map(scenario_for(study, c, int(k), base, mission))
            specs.append(RunSpec(c, int(k), sc.to_toml(), str(out / c / f"seed{int(k)}"), engine, sc.steps))
    return specs


def is_complete(spec: RunSpec) -> bool:
    """Does the run's folder hold a complete result of this very scenario?"""
    d = Path(spec.out)
    try:
        if (d / "scenario.toml").read_text() != spec.scenario_toml:
            return False
        s = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return (s.get("failed") is None and s.get("stalled") is None and not s.get("interrupted")
            and s.get("steps_evaluated") == spec.steps)
