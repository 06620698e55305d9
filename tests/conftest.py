import os

from hypothesis import settings

# Deterministic, quiet test runs: numba compiles on first use and caches to disk.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

# This machine is shared and numba compiles on first call: time limits per example would make
# property tests flaky without testing anything. Examples stay bounded by max_examples.
settings.register_profile("odvs", deadline=None, max_examples=100)
settings.load_profile("odvs")
