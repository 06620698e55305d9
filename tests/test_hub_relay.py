"""The hub with rerun 0.47: it runs as a Rerun Relay (``--serve-web``, or ``--serve-relay`` without the
web viewer; 0.47 deprecates ``--serve-grpc``), processes reach it under ``/proxy`` (our URLs) and
``/relay`` (rerun's own since 0.47), and what they send reaches a viewer connected to the hub. The last
test runs a headless viewer, so it needs a Vulkan driver (Mesa's software one is enough)."""
from __future__ import annotations

import glob
import os
import signal
import subprocess
import time

import pytest

from runtime.session import free_port
from viewer import recording as rv
from viewer.hub import Hub, rerun_binary


def test_a_relay_url_is_a_hub_url():
    assert rv.parse_mode("connect:rerun+http://10.0.0.5:9876/relay") == [("connect", "rerun+http://10.0.0.5:9876/relay")]
    with pytest.raises(rv.ViewerModeError, match="/relay"):
        rv.parse_mode("connect:rerun+http://10.0.0.5:9876/relays")


def test_the_hub_runs_a_relay_with_or_without_the_web_viewer():
    web = Hub(port=9000, web_port=9001, bind="127.0.0.1").command()
    relay = Hub(port=9000, bind="127.0.0.1", web=False).command()
    assert web[1] == "--serve-web" and "--web-viewer-port" in web
    assert relay[1] == "--serve-relay" and "--web-viewer-port" not in relay and "--cors-allow-origin" not in relay
    assert "--serve-grpc" not in web + relay


def test_the_relay_only_hub_starts_and_stops(tmp_path):
    port = free_port()
    hub = Hub(port=port, bind="127.0.0.1", web=False, log_path=tmp_path / "hub.log").start()
    try:
        assert "web" not in hub.urls() and hub.urls()["grpc"] == f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        code = hub.stop()
    assert code is not None
    log = (tmp_path / "hub.log").read_text(errors="replace")
    assert f"127.0.0.1:{port}" in log and "deprecated" not in log


def _vulkan() -> bool:
    given = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if given:
        return any(os.path.isfile(f) for f in given.split(os.pathsep))
    return bool(glob.glob("/usr/share/vulkan/icd.d/*.json") + glob.glob("/etc/vulkan/icd.d/*.json"))


@pytest.mark.skipif(not _vulkan(), reason="needs a Vulkan driver for the headless viewer (apt-get install mesa-vulkan-drivers)")
@pytest.mark.parametrize("web", [True, False])
def test_what_processes_send_reaches_a_viewer_on_the_hub(tmp_path, web):
    import rerun as rr

    hub = Hub(port=free_port(), web_port=free_port(), bind="127.0.0.1", web=web, log_path=tmp_path / "hub.log").start()
    viewer = None
    try:
        for path in ("proxy", "relay"):  # one recording sent under each name of the hub's path
            v = rv.Viewer(f"connect:{hub.grpc_url.removesuffix('/proxy')}/{path}", recording_id=f"t-{path}")
            v.time(wall_s=1_800_000_000.0)
            v.point(rv.world("robot/r1"), 1.0, 2.0)
            v.text(rv.events("va1"), f"sent to /{path}")
            v.close()
        port = free_port()
        home = tmp_path / "home"
        home.mkdir()
        with open(tmp_path / "viewer.log", "w") as log:
            viewer = subprocess.Popen([rerun_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
                                       "--hide-welcome-screen", "--connect", hub.grpc_url],
                                      env=dict(os.environ, HOME=str(home), RUST_LOG="warn"), stdin=subprocess.DEVNULL,
                                      stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        seen: dict[str, set[str]] = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(seen) < 2:
            assert viewer.poll() is None, (tmp_path / "viewer.log").read_text(errors="replace")[-2000:]
            try:
                client = rr.Viewer.connect(f"rerun+http://127.0.0.1:{port}/relay")
                for rec in client.get_state().recordings:
                    rid = rec.store_id.rsplit(":", 1)[-1]
                    got = {e.entity_path for e in client.get_recording_schema(rec.store_id, paths_only=True).entities}
                    if {rv.world("robot/r1"), rv.events("va1")} <= got:
                        seen[rid] = got
            except Exception:  # noqa: BLE001 - the viewer is still starting (its API not up yet)
                pass
            time.sleep(0.3)
        assert sorted(seen) == ["t-proxy", "t-relay"], seen
    finally:
        if viewer is not None:
            viewer.send_signal(signal.SIGINT)
            try:
                viewer.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(viewer.pid, signal.SIGKILL)
                viewer.wait(5)
        assert hub.stop() is not None
