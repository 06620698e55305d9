import os

# Deterministic, quiet test runs: numba compiles on first use and caches to disk.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
