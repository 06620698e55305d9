"""``odvs-agent status``'s table (every column a user needs, hints that say what to do) and ``odvs-agent hub``."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from agent.site_tools import format_status
from runtime.session import free_port

ROOT = Path(__file__).resolve().parent.parent


def _agent(**kw):
    s = {"agent": "va1", "robot": "r1", "t_wall": 1000.0, "mode": "practice", "sees_robot": True, "holder": True,
         "epoch": 3, "policy_id": "sha256:0123456789abcdef0123", "policy_version": 4, "policy_origin": "file:x.npz",
         "episodes": 25, "success_window": 0.8, "mission": -1, "frames": 1200, "frames_dropped": 7, "detect_ms": 0.31,
         "peers": 2, "gates": 1, "rejected": 0, "adopted_after_s": None, "goal_id": None, "goal_age_s": None}
    s.update(kw)
    return s


def test_status_table_has_one_row_per_agent_and_the_lease():
    data = {"alive": ["odvs/alive/va/va1", "odvs/alive/bridge/r1"],
            "agents": {"va1": _agent(), "va2": _agent(agent="va2", holder=False, episodes=0, frames_dropped=0)},
            "leases": {"r1": {"holder": "va1", "epoch": 3, "estop": False, "fenced": 2, "accepted": 900, "stale": 1}}}
    text = format_status(data, now=1000.5)
    lines = text.splitlines()
    assert lines[0] == "robot r1: driven by va1 (epoch 3); commands accepted 900, fenced 2, stale 1"
    assert lines[1].split() == ["agent", "mode", "sees", "drives", "policy", "ver", "episodes", "live%", "peers",
                                "gates", "detect", "frames", "dropped", "rejected"]
    assert lines[2].split() == ["va1", "practice", "yes", "yes", "sha256:0123456789ab", "4", "25", "80.0%", "2", "1",
                                "0.31ms", "1200", "7", "0"]
    assert lines[3].split()[:8] == ["va2", "practice", "yes", "no", "sha256:0123456789ab", "4", "0", "-"]
    assert lines[-1] == "also alive: odvs/alive/bridge/r1"
    assert lines[-2].startswith("live%: success of the agent's recent episodes")  # the column says what it is


def test_status_json_has_no_placeholder_that_looks_like_a_measurement():
    from agent.site_tools import _status_dict
    from protocol import messages as m
    fields = {k: v for k, v in _agent().items() if k in m.AgentStatus.FIELDS}
    assert _status_dict(m.AgentStatus(**fields))["adopted_after_s"] is None  # not adopted: null, not -1.0
    with pytest.raises(m.MessageError, match="adopted_after_s"):  # and the wire has no -1 for it either
        m.AgentStatus(**{**fields, "adopted_after_s": -1.0})
    assert _status_dict(m.AgentStatus(**{**fields, "adopted_after_s": 0.25}))["adopted_after_s"] == 0.25


def test_status_hints_say_what_to_look_at():
    data = {"alive": [], "agents": {"va1": _agent(rejected=12, t_wall=900.0), "va2": _agent(agent="va2", mode="starting")},
            "leases": {}}
    text = format_status(data, now=1000.0)
    assert "va1 refused 12 messages or records: its log names each kind" in text
    assert "va1's last report is 100 s old" in text
    assert "va2 is still starting" in text
    empty = format_status({"alive": [], "agents": {}, "leases": {}})
    assert "no agent reported; is anything running at the --connect endpoint?" in empty


@pytest.mark.timeout(60)
def test_the_hub_command_prints_where_to_connect_and_stops_on_ctrl_c():
    port, web = free_port(), free_port()
    p = subprocess.Popen([sys.executable, "-m", "agent.cli", "hub", "--port", str(port), "--web-port", str(web),
                          "--bind", "127.0.0.1", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=str(ROOT))
    try:
        urls = json.loads(p.stdout.readline())
        assert urls["grpc"] == f"rerun+http://127.0.0.1:{port}/proxy"
        assert urls["native"] == f"rerun --connect {urls['grpc']}"
        assert urls["web"].startswith(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp")
        with socket.create_connection(("127.0.0.1", port), timeout=2):
            pass
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=15) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    with pytest.raises(OSError):  # the rerun binary went with it
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_the_agent_caps_its_malloc_arenas_unless_told_otherwise(tmp_path, monkeypatch):
    """AgentConfig.malloc_arena_max (docs/load.md, the 2-hour soak): set from [agent], validated,
    applied with mallopt on glibc; 0 leaves the C library alone, and MALLOC_ARENA_MAX wins."""
    import platform

    from agent.live_cli import limit_malloc_arenas
    from agent.settings import AgentConfig, load_agent_config

    assert AgentConfig().malloc_arena_max == 2
    f = tmp_path / "a.toml"
    f.write_text("[agent]\nmalloc_arena_max = 4\n")
    assert load_agent_config(f).malloc_arena_max == 4
    for bad in (-1, 2000, True, 1.5):
        with pytest.raises(ValueError, match=r"agent\.malloc_arena_max"):
            AgentConfig(malloc_arena_max=bad)
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    assert limit_malloc_arenas(0) == "malloc arenas: the C library's default"
    if platform.libc_ver()[0] == "glibc":
        assert limit_malloc_arenas(2) == "malloc arenas: at most 2"
    monkeypatch.setenv("MALLOC_ARENA_MAX", "3")
    assert limit_malloc_arenas(2) == "malloc arenas: MALLOC_ARENA_MAX=3 from the environment"
