"""The layout is the architecture: outside the ``io/`` folders (and ``deploy/``) every module is pure.

Each pure module must import in a fresh interpreter in which Zenoh,
asyncio and Rerun cannot be imported at all.
"""

from __future__ import annotations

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
