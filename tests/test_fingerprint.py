"""Every speed-up leaves results byte-identical: seeded missions against their recorded fingerprints.

The fingerprints (``tests/data/fingerprints.json``) were recorded with
``python tests/fingerprint.py --write``; see ``tests/fingerprint.py`` for what
each step's digest covers. A change meant to change results (a named bug
fix) records them again in the same commit.
"""

from __future__ import annotations

import json

import pytest

from fingerprint import FILE, MISSIONS, mission_fingerprint


@pytest.mark.parametrize("name", sorted(MISSIONS))
def test_a_seeded_mission_matches_its_recorded_fingerprint_step_by_step(name):
    expected = json.loads(FILE.read_text())[name]
    got = mission_fingerprint(*MISSIONS[name])
    assert len(got) == len(expected)
    first = next((k for k, (a, b) in enumerate(zip(got, expected)) if a != b), None)
    assert first is None, f"{name}: step {first} differs from the recorded fingerprint (and maybe later ones)"


def test_robots_sharing_their_graphs_and_fields_give_the_same_mission():
    # The in-memory engine's cores share one GraphCache: after exploration each field is computed once
    # instead of rebuilt by every link. A memo must not change a bit. (The small building's late steps,
    # where every robot knows the whole map; most in-memory tests share caches too.)
    name = "procedural-6-robots"
    expected = json.loads(FILE.read_text())[name]
    assert mission_fingerprint(*MISSIONS[name], shared=True) == expected


@pytest.mark.parametrize("first", ["deploy.cli", "agents.core", "world.sim"])
def test_a_scout_process_keeps_numpy_below_avx512_whatever_it_imports_first(first):
    # numpy's AVX-512 loops round some results differently from its AVX2 ones: a seeded mission differed
    # from step 0 on an AVX-512 machine. Every scout package imports protocol (which disables them) first.
    import subprocess
    import sys

    env = {k: v for k, v in __import__("os").environ.items() if k != "NPY_DISABLE_CPU_FEATURES"}
    code = (f"import {first}, os\nfrom numpy._core._multiarray_umath import __cpu_features__ as f\n"
            "print(os.environ['NPY_DISABLE_CPU_FEATURES'], f['X86_V4'], f['AVX512_ICL'])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-500:]
    disabled, v4, icl = res.stdout.split()[:-2], *res.stdout.split()[-2:]
    assert {"X86_V4", "AVX512_ICL", "AVX512_SPR"} <= set(disabled)
    assert (v4, icl) == ("False", "False")


def test_the_test_process_imported_scout_before_numpy():
    import conftest

    assert not conftest._NUMPY_BEFORE_SCOUT
