#!/usr/bin/env python3
"""Set up a local virtual environment and run scout in it (stdlib only).

Usage::

    python3 deploy/dev.py run [scout arguments]   # set up, then run the main job
    python3 deploy/dev.py test [pytest arguments] # set up, then run the test suite
    python3 deploy/dev.py scout ARGS...           # set up, then any scout command
    python3 deploy/dev.py setup                   # set up only

The environment lives in ``.venv`` beside ``pyproject.toml``. It is (re)installed
with the pinned dependencies of ``pyproject.toml`` whenever that file changes, so
a fresh clone needs nothing but Python >= 3.11 and access to the package index.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv"
STAMP = VENV / ".scout-installed"


def _python() -> Path:
    return VENV / "bin" / "python"


def _wanted_stamp() -> str:
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    return f"{digest} {sys.version_info[:2]}"


def ensure_env() -> Path:
    """Create ``.venv`` and install the project with its pinned extras if needed."""
    if sys.version_info < (3, 11):
        sys.exit(f"scout needs Python >= 3.11, this is {sys.version.split()[0]}")
    if not _python().exists():
        print(f"[dev] creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True, clear=True).create(VENV)
    wanted = _wanted_stamp()
    if not STAMP.exists() or STAMP.read_text() != wanted:
        print("[dev] installing pinned dependencies (first run takes a minute)", flush=True)
        pip = [str(_python()), "-m", "pip", "--disable-pip-version-check", "-q"]
        subprocess.run(pip + ["install", "-e", f"{ROOT}[test]"], check=True)
        STAMP.write_text(wanted)
    return _python()


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"run", "test", "scout", "setup"}:
        print(__doc__)
        return 2
    cmd, rest = argv[0], argv[1:]
    py = ensure_env()
    env = dict(os.environ)
    # Rerun's CLI writes config and enables analytics on first use: keep it local.
    env.setdefault("XDG_CONFIG_HOME", str(VENV / "xdg-config"))
    env.setdefault("XDG_DATA_HOME", str(VENV / "xdg-data"))
    if cmd == "setup":
        return 0
    if cmd == "test":
        # The tests run in parallel, one worker per core (pytest-xdist): each test's processes talk on
        # sockets and folders of its own. `-n 0` (or any -n) given here wins.
        # Work stealing: a worker that runs out takes queued tests from the other.
        parallel = ([] if any(a == "-n" or a.startswith(("-n", "--numprocesses")) for a in rest)
                    else ["-n", "auto", "--dist", "worksteal"])
        args = [str(py), "-m", "pytest", *parallel, *rest]
    elif cmd == "run":
        args = [str(py), "-m", "deploy.cli", "run", *rest]
    else:
        args = [str(py), "-m", "deploy.cli", *rest]
    return subprocess.call(args, cwd=ROOT, env=env)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
