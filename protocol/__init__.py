"""scout's wire: messages, codec, keys (and, under ``io``, the transport every process shares).

Every scout package imports this one first, before numpy, so that one thing
holds in every scout process: numpy does not dispatch its loops to AVX-512.
numpy picks, per machine, the widest SIMD version of some loops (``exp``
among them), and its AVX-512 ones round some results differently in the last
bit from the AVX2 ones; a seeded mission then differs from step 0 on an
AVX-512 machine (seen: AMD EPYC, 2026-12-21). With the dispatch held at AVX2
the same seed gives the same run on both kinds of machine
(``tests/test_fingerprint.py``); a machine without AVX2 could still differ.
numpy reads the setting once, when it is first imported; a value already in
the environment is left as it is.
"""

import os

#: numpy's CPU features scout's processes do not use (``NPY_DISABLE_CPU_FEATURES``): its AVX-512 loops.
NUMPY_DISABLED_FEATURES = "X86_V4 AVX512_ICL AVX512_SPR"

os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_DISABLED_FEATURES)
