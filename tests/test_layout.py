"""The layout is the architecture: outside the ``io/`` folders (and ``deploy/``) every module is pure.

Each pure module must import in a fresh interpreter in which Zenoh,
asyncio and Rerun cannot be imported at all. Rerun is imported only where
something is recorded: not by importing the CLI or the process shells, and
never by an in-memory run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCKED = ("zenoh", "rerun", "asyncio")

_CHECK = """
import importlib, importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {blocked!r}:
            raise ImportError(name + " may not be imported by a pure module")
sys.meta_path.insert(0, Block())
for m in {mods!r}:
    importlib.import_module(m)
print("ok")
"""


def _pure_modules() -> list[str]:
    mods = []
    for folder in ("protocol", "world", "agents"):
        for p in sorted((ROOT / folder).glob("*.py")):
            if p.name != "__init__.py":
                mods.append(f"{folder}.{p.stem}")
    return mods


def test_every_module_outside_the_io_folders_imports_without_zenoh_asyncio_or_rerun():
    mods = _pure_modules()
    assert {"protocol.codec", "world.sim", "agents.core", "agents.router", "world.lockstep"} <= set(mods)
    res = subprocess.run([sys.executable, "-c", _CHECK.format(blocked=BLOCKED, mods=mods)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-2000:]


def test_the_io_folders_hold_the_process_shells():
    for shell in ("protocol/io/transport.py", "protocol/io/lockstep.py", "protocol/io/recording.py",
                  "world/io/process.py", "world/io/scripted_fleet.py", "agents/io/process.py"):
        assert (ROOT / shell).exists(), shell
    res = subprocess.run([sys.executable, "-c", _CHECK.format(blocked=BLOCKED, mods=["protocol.io.transport"])],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "may not be imported" in res.stderr  # the check does block a shell


# Rerun is loaded only where something is recorded. The driver watches every attempt to import it (a finder
# that looks, and lets the import go on), runs ``scout`` in this interpreter, then opens a recording: the
# watcher must have seen nothing before that, and rerun then.
_RECORDS_NOTHING = """
import importlib, importlib.abc, json, runpy, sys
seen = []
class Watch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] == "rerun":
            seen.append(name)
sys.meta_path.insert(0, Watch())
for m in {mods!r}:
    importlib.import_module(m)
after_import = list(seen)
code = None
if {argv!r}:
    sys.argv = ["scout", *{argv!r}]
    try:
        runpy.run_module("deploy.cli", run_name="__main__")
    except SystemExit as e:
        code = e.code
after_run = list(seen)
from protocol.io import recording
recording.close_recording(recording.open_recording("probe", {probe!r}))
print(json.dumps(dict(after_import=after_import, after_run=after_run, code=code, after_probe=seen[:1],
                      loaded="rerun" in sys.modules)))
"""


def _watch_rerun(tmp_path, mods, argv=()) -> dict:
    src = _RECORDS_NOTHING.format(mods=list(mods), argv=list(argv), probe=str(tmp_path / "probe.rrd"))
    res = subprocess.run([sys.executable, "-c", src], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_importing_the_cli_and_the_process_shells_does_not_import_rerun(tmp_path):
    got = _watch_rerun(tmp_path, ["deploy.cli", "deploy.inmemory", "deploy.run", "deploy.study",
                                  "deploy.study_runner", "deploy.study_series", "deploy.study_report",
                                  "agents.io.process", "world.io.process", "protocol.io.recording"])
    assert got["after_import"] == [], got
    # The watcher does see an import: opening a recording loads rerun (and writes the file).
    assert got["after_probe"] == ["rerun"] and got["loaded"] and (tmp_path / "probe.rrd").stat().st_size > 0


def test_an_inmemory_run_never_imports_rerun(tmp_path):
    out = tmp_path / "out"
    got = _watch_rerun(tmp_path, ["deploy.cli"], ["run", "--engine", "inmemory", "--map", "procedural:3",
                                                  "--robots", "3", "--targets", "3", "--duration", "5",
                                                  "--out", str(out)])
    assert got["code"] in (0, None) and (out / "summary.json").exists() and (out / "metrics.csv").exists(), got
    assert got["after_run"] == [], got
    assert got["after_probe"] == ["rerun"] and got["loaded"]  # the watcher does see an import


def test_no_function_of_agents_or_deploy_is_longer_than_a_page():
    # A function reads on one screen: at most 60 lines, its docstring not counted (a table or a long
    # docstring may make a function longer on the page, never its code).
    import ast

    long = []
    for folder in ("agents", "deploy"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if ast.get_docstring(node, clean=False) is not None:
                        doc = node.body[0]
                        n -= doc.end_lineno - doc.lineno + 1
                    if n > 60:
                        long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
