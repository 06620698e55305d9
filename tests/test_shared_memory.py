"""``SessionConfig.shared_memory`` takes effect between two real processes (docs/load.md, "Shared memory").

With Zenoh's shared memory on, a receiver maps (and locks) the 16 MiB pool of every local process
that sends it large messages, and keeps it after that process exits (eclipse-zenoh/zenoh#2787).
odvs turns it off by default; these tests show that the default maps nothing, and (as root, whose
locked-memory limit a 16 MiB pool does not exceed) that the switch really turns it on.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("zenoh")
ROOT = Path(__file__).resolve().parent.parent

# A receiver that listens, then a sender (another process) that puts 20 messages of 40 KB (a JPEG
# frame's size); the receiver prints how many arrived and its mapped shared and locked memory in kB.
_RECEIVER = textwrap.dedent("""
    import os, sys
    from runtime.wait import WaitTimeout, wait_until
    from runtime.session import SessionConfig, open_session
    port, mode = sys.argv[1], sys.argv[2]
    kw = {} if mode == "default" else {"shared_memory": mode == "on"}
    got = []
    with open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",), **kw)) as s:
        sub = s.declare_subscriber("odvs/test/shm", lambda smp: got.append(len(smp.payload.to_bytes())))
        print("ready", flush=True)
        try:
            wait_until(lambda: len(got) >= 20, 60, "20 messages")
        except WaitTimeout:
            pass  # the count printed below says how many came
        status = {l.split(":")[0]: int(l.split()[1]) for l in open("/proc/self/status")
                  if l.startswith(("RssShmem:", "VmLck:"))}
        print(len(got), status["RssShmem"], status["VmLck"], flush=True)
        sub.undeclare()
""")
_SENDER = textwrap.dedent("""
    import sys, time
    from runtime.wait import wait_until
    from runtime.session import SessionConfig, open_session
    port, mode = sys.argv[1], sys.argv[2]
    kw = {} if mode == "default" else {"shared_memory": mode == "on"}
    with open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",), **kw)) as s:
        pub = s.declare_publisher("odvs/test/shm")
        wait_until(lambda: pub.matching_status.matching, 30, "the receiver's subscriber")
        for i in range(20):
            pub.put(bytes(40_000))
            time.sleep(0.05)  # pacing, as frames come
        time.sleep(0.5)  # the last messages get this long to leave before the session closes
        pub.undeclare()
""")


def _exchange(mode: str) -> tuple[int, int, int]:
    from runtime.session import free_port

    port = str(free_port())
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rx = subprocess.Popen([sys.executable, "-c", _RECEIVER, port, mode], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert rx.stdout.readline().strip() == "ready"
        tx = subprocess.run([sys.executable, "-c", _SENDER, port, mode], env=env, timeout=90)
        assert tx.returncode == 0
        out, _ = rx.communicate(timeout=90)
    finally:
        if rx.poll() is None:
            rx.kill()
            rx.wait(10)
    got, shmem_kb, locked_kb = (int(x) for x in out.split())
    return got, shmem_kb, locked_kb


def test_default_maps_no_peer_memory():
    got, shmem_kb, locked_kb = _exchange("default")
    assert got == 20
    assert shmem_kb < 1024 and locked_kb < 1024, (shmem_kb, locked_kb)


@pytest.mark.skipif(os.geteuid() != 0, reason="a 16 MiB pool exceeds an unprivileged locked-memory limit")
def test_shared_memory_on_maps_the_senders_pool():
    """The control: the same exchange with the switch on maps the sender's pool (>= 16 MiB)."""
    got, shmem_kb, locked_kb = _exchange("on")
    assert got == 20
    assert shmem_kb >= 16 * 1024 and locked_kb >= 16 * 1024, (shmem_kb, locked_kb)
