"""Issue 6: an agent killed at random moments while saving its Q-table.

A child process (``tests/crash_saver.py``) restores the agent's own record with ``load_own``
and saves new versions with ``save_own`` as fast as it can; it is SIGKILLed (by PID) at a random
moment, over and over. After every kill the stored record must load with ``load_own`` (the
agent's restart path), be the last completed version or the one in flight, and hold exactly that
version's table; the next child resumes from it. Leftover temporary files must not disturb it.

Speed: two spare children are kept warm (imported, waiting on stdin), so a round costs the kill
delay plus the verification, not a Python start. Every third child writes a large table
(~0.7 MB, ~80 ms per save on a quiet machine) and is killed within 0-1.5 save times, the others a
2 kB table (~6 ms per save) killed within 0-5 save times, so kills land in every phase of the
write. A save time is measured first, here and now (``_save_s``): on a busy machine saves are
slower, and delays in quiet-machine milliseconds would kill nearly every child in its first save.
"""
from __future__ import annotations

import os
import random
import signal
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from agent.config import preset
from agent.policy_store import load_own

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from crash_saver import PRESET, expected_table  # noqa: E402

ROUNDS = 100
SPARES = 2
DEADLINE_S = 240.0  # a hard bound; the test normally takes well under a minute
AGENT = "va1"


def _spawn(state: Path, noise: bool) -> subprocess.Popen:
    env = dict(os.environ, ODVS_CRASH_TRACE="1", ODVS_CRASH_WAIT="1", ODVS_CRASH_NOISE="1" if noise else "0")
    proc = subprocess.Popen([sys.executable, str(HERE / "crash_saver.py"), str(state), AGENT, "1"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, bufsize=1, env=env, cwd=str(HERE.parent))
    proc.noise = noise  # type: ignore[attr-defined]
    return proc


def _line(proc: subprocess.Popen, want: str) -> list[str]:
    line = proc.stdout.readline()
    if not line.startswith(want):
        proc.kill()
        raise AssertionError(f"child {proc.pid}: expected {want!r}, got {line!r}; stderr: {proc.stderr.read()[-2000:]}")
    return line.split()


def _save_s(tmp: Path, noise: bool, saves: int = 5) -> float:
    """The median wall time of one ``save_own`` here and now: a child saves ``saves`` versions
    undisturbed into its own state directory, then is killed."""
    child = _spawn(tmp, noise)
    try:
        _line(child, "ready")
        child.stdin.write("1\n")
        child.stdin.flush()
        _line(child, "loaded")
        began: dict[int, int] = {}
        took: list[float] = []
        for _ in range(10 * saves):  # bounded: the child prints 4 lines per save (trace on)
            event = child.stdout.readline().split()
            if not event:
                break
            if event[0] == "begin":
                began[int(event[1])] = int(event[2])
            elif event[0] == "saved":
                took.append((int(event[2]) - began[int(event[1])]) / 1e9)
                if len(took) == saves:
                    break
        assert took, f"the calibration child saved nothing; stderr: {child.stderr.read()[-2000:]}"
        return statistics.median(took)
    finally:
        child.kill()
        child.wait(10.0)
        for f in (child.stdin, child.stdout, child.stderr):
            f.close()


def _tmp_files(folder: Path) -> set[str]:
    return {p.name for p in folder.glob(".policy.npz.*.tmp")} if folder.exists() else set()


def test_killed_while_saving_keeps_old_or_new_table(tmp_path):
    state = tmp_path / "state"
    folder = state / AGENT
    path = folder / "policy.npz"
    lcfg = preset(PRESET)
    layout, shape = lcfg.layout_id, (lcfg.state.n_states, lcfg.actions.n)
    rng = random.Random(6)
    # the kill delay in units of this machine's save time now (quiet: ~6 ms small, ~80 ms large)
    max_delay_s = {False: 5 * _save_s(tmp_path / "calibrate-small", False),
                   True: 1.5 * _save_s(tmp_path / "calibrate-large", True)}
    t0 = time.monotonic()

    n_spawned = 0

    def spawn() -> subprocess.Popen:
        nonlocal n_spawned
        n_spawned += 1
        return _spawn(state, noise=n_spawned % 3 == 0)

    spares = [spawn() for _ in range(SPARES + 1)]
    stored, stored_noise = 0, False  # version on disk (0: none yet) and how its table was made
    killed_pids: set[int] = set()
    phases: Counter = Counter()
    outcomes: Counter = Counter()  # kept the previous version / the one in flight
    tmp_left = 0
    in_write_offsets_ms: list[float] = []  # kill time - start of the save in flight, kills mid-write
    delays_ms: list[float] = []
    saves_per_child: list[int] = []
    save_ms: list[float] = []  # duration of each completed save_own
    try:
        for rnd in range(ROUNDS):
            assert time.monotonic() - t0 < DEADLINE_S, f"only {rnd} rounds in {DEADLINE_S} s"
            child = spares.pop(0)
            spares.append(spawn())
            _line(child, "ready")
            start = stored + 1
            child.stdin.write(f"{start}\n")
            child.stdin.flush()
            loaded = int(_line(child, "loaded")[1])
            assert loaded == stored, f"round {rnd}: the child restored v{loaded}, the disk held v{stored}"
            first = _line(child, "begin")
            assert int(first[1]) == start
            delay = rng.uniform(0.0, max_delay_s[child.noise])
            time.sleep(delay)  # the random kill moment (under test)
            t_kill = time.monotonic_ns()
            os.kill(child.pid, signal.SIGKILL)
            child.wait(10.0)
            killed_pids.add(child.pid)
            delays_ms.append(1000 * delay)
            rest = child.stdout.read().split("\n")
            child.stdout.close()
            child.stdin.close()
            child.stderr.close()
            events = [first] + [ln.split() for ln in rest if ln.strip()]
            saved = [int(e[1]) for e in events if e[0] == "saved"]
            completed = saved[-1] if saved else start - 1
            assert saved == list(range(start, completed + 1)), f"round {rnd}: odd save sequence {saved}"
            saves_per_child.append(len(saved))
            began = {int(e[1]): int(e[2]) for e in events if e[0] == "begin"}
            save_ms.extend((int(e[2]) - began[int(e[1])]) / 1e6 for e in events if e[0] == "saved")
            last = events[-1]
            phase, n_last = last[0], int(last[1])
            phases[phase] += 1
            if phase in ("begin", "replacing"):
                in_write_offsets_ms.append((t_kill - int(events[-1 if phase == "begin" else -2][2])) / 1e6)

            # The agent's restart path: must load and verify, whatever the kill interrupted.
            rec = load_own(path, layout)
            version = 0 if rec is None else rec.version
            assert version in (completed, completed + 1), (
                f"round {rnd}: disk holds v{version}; last completed v{completed}, in flight v{completed + 1}")
            if phase in ("replaced", "saved"):  # the rename had happened: only the new one is possible
                assert version == n_last, f"round {rnd}: killed after {phase} v{n_last}, disk holds v{version}"
            else:  # killed before or during the rename of v{n_last}
                assert version in (n_last - 1, n_last), f"round {rnd}: killed writing v{n_last}, disk v{version}"
            outcomes["in flight" if version == completed + 1 else "last completed"] += 1
            if rec is None:
                assert completed == 0 and stored == 0, f"round {rnd}: the record vanished"
            else:
                noise = child.noise if version >= start else stored_noise
                want = expected_table(version, shape, noise)
                assert rec.q.shape == shape and np.array_equal(rec.q, want), f"round {rnd}: v{version} table damaged"
                assert np.array_equal(np.floor(rec.q), np.full(shape, float(version)))
                assert rec.agent == AGENT and rec.episodes == version
                stored, stored_noise = version, noise

            # Temporary files a kill leaves behind belong to killed children and are never loaded.
            tmps = _tmp_files(folder)
            for name in tmps:
                assert int(name.split(".")[3]) in killed_pids, f"round {rnd}: stray temp file {name}"
            tmp_left = len(tmps)
        # Both outcomes must be exercised: kills after completed saves, not only during the first.
        assert sum(saves_per_child) >= ROUNDS // 10, f"only {sum(saves_per_child)} saves completed in {ROUNDS} rounds"
    finally:
        for proc in spares:
            try:
                proc.stdin.close()  # a waiting spare exits on EOF
            except OSError:
                pass
        for proc in spares:
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
            for f in (proc.stdout, proc.stderr):
                f.close()

    # The real agent's restart: its policy keeper restores the table the crashes left (``start``
    # returns before touching the session when it finds its own record) and queues a re-save.
    from agent.node import VisionAgent
    from agent.settings import AgentConfig

    agent = VisionAgent(AgentConfig(id=AGENT, state_dir=str(state)))
    keeper = agent.keeper
    assert agent.cfg.own_policy_path == path
    keeper.start(None)
    assert keeper.origin == "restored" and keeper.record.version == stored
    assert np.array_equal(keeper.current.q, expected_table(stored, shape, stored_noise))
    assert keeper._saves.get_nowait() is keeper.record

    elapsed = time.monotonic() - t0
    mid_write = phases["begin"] + phases["replacing"]
    print(f"\n[save-crash] {ROUNDS} kills in {elapsed:.1f} s; final v{stored}; "
          f"saves completed per child: median {statistics.median(saves_per_child)}, max {max(saves_per_child)}")
    print(f"[save-crash] phase at kill: {dict(phases)} -> {mid_write} kills while a write was in progress; "
          f"disk kept: {dict(outcomes)}; temp files left behind (never loaded): {tmp_left}")
    print(f"[save-crash] save time measured first: small {max_delay_s[False] / 5 * 1e3:.1f} ms, large "
          f"{max_delay_s[True] / 1.5 * 1e3:.1f} ms (kill delays drawn in 0-5 and 0-1.5 of them)")
    print(f"[save-crash] kill delay after the first 'begin' ms: min {min(delays_ms):.1f} "
          f"median {statistics.median(delays_ms):.1f} max {max(delays_ms):.1f}")
    print(f"[save-crash] {len(save_ms)} completed saves, ms each: min {min(save_ms):.1f} "
          f"median {statistics.median(save_ms):.1f} max {max(save_ms):.1f}")
    if in_write_offsets_ms:
        print(f"[save-crash] mid-write kills, ms into the save: min {min(in_write_offsets_ms):.1f} median "
              f"{statistics.median(in_write_offsets_ms):.1f} max {max(in_write_offsets_ms):.1f}")
    assert mid_write >= ROUNDS // 4, f"only {mid_write} of {ROUNDS} kills landed while a write was in progress"


def test_a_save_removes_the_temp_files_of_dead_writers_and_only_those(tmp_path):
    """A killed save leaves ``.policy.npz.<pid>.<hex>.tmp`` behind; the next save deletes those whose
    writer is gone (an agent that keeps crashing must not fill its state folder) and leaves a live
    writer's file alone."""
    from agent.config import preset
    from agent.policy_store import save_own
    from protocol.policy_record import make_record

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        folder = tmp_path / AGENT
        folder.mkdir()
        stale = folder / f".policy.npz.{dead.pid}.0badc0de.tmp"
        running = folder / f".policy.npz.{live.pid}.0c0ffee0.tmp"
        other = folder / ".other.npz.1.00000000.tmp"
        for f in (stale, running, other):
            f.write_bytes(b"partial")
        cfg = preset("paper")
        rec = make_record(np.zeros((cfg.state.n_states, cfg.actions.n)), cfg.layout_id, agent=AGENT, version=1,
                          episodes=0, episodes_total=0, preset="paper")
        save_own(folder / "policy.npz", rec)
        assert not stale.exists() and running.exists() and other.exists()
        assert (folder / "policy.npz").exists()
    finally:
        live.kill()
        live.wait()
