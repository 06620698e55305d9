import os

import pytest
from hypothesis import settings

# Deterministic, quiet test runs: numba compiles on first use and caches to disk.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

# This machine is shared and numba compiles on first call: time limits per example would make
# property tests flaky without testing anything. Examples stay bounded by max_examples.
settings.register_profile("odvs", deadline=None, max_examples=100)
settings.load_profile("odvs")


@pytest.fixture(scope="session")
def demo():
    """The demo world (simworld/worlds/demo.toml)."""
    from simworld.world import DEMO_WORLD, load_world

    return load_world(DEMO_WORLD)


@pytest.fixture(scope="session")
def renderers(demo):
    """One frame renderer per camera of the demo world."""
    from simworld.render import Renderer

    return {p.id: Renderer(p, demo) for p in demo.cameras}
