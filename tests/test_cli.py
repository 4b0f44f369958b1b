"""The command line's conventions: --version, and help text with its default for every option."""

from __future__ import annotations

import argparse
import platform

import numpy as np
import pytest

from deploy.cli import main, make_parser
from deploy.scenario import MissionSettings


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_option_of_every_command_says_what_it_is():
    parser = make_parser()
    missing = [(name, a.dest) for name, p in {"scout": parser, **_subparsers(parser)}.items()
               for a in p._actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
               and not a.help]
    assert missing == []


def test_run_help_gives_the_defaults_of_a_scenario(capsys):
    with pytest.raises(SystemExit) as done:
        main(["run", "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    m = MissionSettings()
    for option, default in (("--robots", m.robots), ("--targets", m.targets), ("--seed", m.seed),
                            ("--agents-per-process", m.agents_per_process), ("--map", m.map)):
        assert f"{option.upper()[2:].replace('-', '_')}" in text  # the option is listed...
        assert f"(default {default})" in text, option  # ...with the scenario's default


def test_version_names_scout_its_commit_python_and_the_pinned_packages(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    out = capsys.readouterr().out
    assert done.value.code == 0 and out.startswith("scout 0.")
    assert f"Python {platform.python_version()}" in out and f"numpy {np.__version__}" in out
    assert "eclipse-zenoh 1.10.2" in out


def test_the_license_and_the_citation_say_what_pyproject_and_the_paper_say():
    import tomllib
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[1]
    license_name = tomllib.loads((root / "pyproject.toml").read_text())["project"]["license"]["text"]
    assert (root / "LICENSE").read_text().startswith(f"{license_name} License")
    cff = yaml.safe_load((root / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["license"] == license_name
    paper = cff["preferred-citation"]
    assert "Simultaneous Search and Tracking" in paper["title"]
    assert [a["family-names"] for a in paper["authors"]] == ["Chen", "Ma", "Dames"]


def test_an_in_memory_summary_names_the_versions_too(tmp_path):
    import json

    assert main(["run", "--engine", "inmemory", "--map", "procedural:3", "--robots", "2", "--targets", "2",
                 "--duration", "3", "--out", str(tmp_path / "run")]) == 0
    versions = json.loads((tmp_path / "run" / "summary.json").read_text())["versions"]
    assert versions["python"] == platform.python_version() and versions["packages"]["numpy"] == np.__version__
