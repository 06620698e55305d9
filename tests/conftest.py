import os

import pytest
from hypothesis import settings

# Deterministic, quiet test runs: numba compiles on first use and caches to disk.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

# This machine is shared and numba compiles on first call: time limits per example would make
# property tests flaky without testing anything. Examples stay bounded by max_examples.
settings.register_profile("odvs", deadline=None, max_examples=100)
settings.load_profile("odvs")


@pytest.fixture
def make_site(tmp_path):
    """Opens ``harness.site.ProcessSite`` sites for one test: ``make_site(**options)`` (in
    ``tmp_path`` unless ``workdir=`` is given). At teardown, pass or fail, every site it made is
    closed (every process it started stopped by its PID: SIGTERM, then SIGKILL after a bound; its
    session closed) and none of those PIDs may still run."""
    from harness.site import ProcessSite

    sites = []

    def make(workdir=None, **options):
        site = ProcessSite(workdir if workdir is not None else tmp_path, **options)
        sites.append(site)
        return site.open()

    yield make
    for site in sites:
        site.close()
    left = [name for site in sites for name in site.running()]
    assert not left, f"processes still running after the test: {left}"


@pytest.fixture(scope="session")
def site_authority(tmp_path_factory):
    """A site authority (``odvs-site init``): agents va1-va3, robot r1, every node at 127.0.0.1;
    its directory. Shared by the tests of mutual TLS, the ACL and signed pushes (read only)."""
    from security import cli as site_cli

    d = tmp_path_factory.mktemp("site") / "site"
    assert site_cli.main(["init", "--dir", str(d), "--site", "test", "--agents", "va1,va2,va3", "--robots", "r1",
                          "--ip", "127.0.0.1", "--json"]) == 0
    return d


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
