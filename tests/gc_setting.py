"""The cyclic garbage collector's setting for the test processes (pytest's and the 2-device subprocess's).

JAX's tracing allocates millions of short-lived containers, so at CPython's
default thresholds (700, 10, 10) the collector runs every 700 net
allocations, and a full collection rescans every object alive (jax, flax,
brax, scipy and matplotlib loaded: about 430,000 of them) every 70,000.
`tune_collector` collects once, freezes what is alive then out of every
later collection (`gc.freeze`: the imported libraries, the test modules)
and makes the young generation collect every 50,000 allocations. It changes
when garbage is freed, not what any test computes. `MFJAX_TEST_GC=default`
keeps CPython's setting, for a comparison (BUILD_NOTES, "Test suite speed").
"""

import gc
import os

THRESHOLDS = (50_000, 20, 10)


def tune_collector() -> None:
  if os.environ.get("MFJAX_TEST_GC", "tuned") == "tuned":
    gc.collect()
    gc.freeze()
    gc.set_threshold(*THRESHOLDS)
