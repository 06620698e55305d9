"""Docs that run: the commands of docs/tutorial.md and what README.md shows, checked against the tools.

docs/tutorial.md, steps 1 to 8, runs as written (``harness.docrun``, which also describes the
page's format and its hints): on a fresh site in a temporary directory that holds what the page's
relative paths need (``simworld`` -> this checkout's ``simworld``), with this venv's ``bin`` first
on ``PATH`` (odvs-agent, odvs-sim, odvs-bridge, rerun). The hub, the world, the bridge and the three
agents start in the background, and the next command runs once each has printed the lines the page
shows (their ``ready`` lines among them); status, policy list, push, list and the goal run to their
end; then every process is stopped by its PID (SIGINT, Ctrl-C, to the agents and the hub, SIGTERM
to the bridge and the world) and must exit 0 with the stop lines shown. The page's fixed ports
(its ``ports`` hint) become free ports in the commands and in the outputs; the implicit ones are
made explicit first (the hub's ``--port``/``--web-port``, the URL of a bare ``connect``), so this
run cannot meet another's. Times, rates, ms, digests, goal ids, the log prefix and the figures the
page's ``vary``/``columns`` hints name are masked; the rest, the trained policy's figures too
(``--seed 1``: deterministic, checked by two runs on this machine), is compared as printed.

README.md shows two runnable commands, both marked ``skip`` there: ``make test`` (the suite itself)
and ``odvs-sim demo``. Even ``odvs-sim demo --goals 1 --view off`` took 73 s here, and most of that
is the agents' practice until they find their gates, whose length is chance (bounded only by
``--discover-timeout``, 1500 simulated s, 375 s of wall time); beside the tutorial's minute that is
too long to run as the excerpt shows it (six goals, 7.5 minutes). So its excerpt is checked
against the functions that print it (``simworld.demo``): the live-view lines and the last line
exactly (the demo's default hub and the excerpt's ``--out``), each status line and goal line is what
``status_line``/``goal_line`` print for the values it shows, and the summary lines are
``format_summary``'s, figures aside, in order; and the command runs for real, shortened (one goal,
4x, no viewer), and must print every summary line the excerpt shows, figures aside.
"""
from __future__ import annotations

import os
import re
import shlex
import signal
import sys
import time
from pathlib import Path

import pytest

from harness import docrun
from harness.docrun import Doc, DocError, DocRun, Mismatch, parse

pytestmark = pytest.mark.timeout(600)  # bounded by its waits; about 60 s on an idle 2-core machine

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "tutorial.md"
README = ROOT / "README.md"
BIN = Path(sys.executable).parent  # this venv's bin: the console scripts the page runs


def command_env() -> dict[str, str]:
    """The environment of a user who just ran ``. .venv/bin/activate``: none of this shell's odvs
    settings (``ODVS_*``), malloc or log switches, and the output unbuffered so that stdout and
    stderr keep the order they were written in."""
    drop = ("MALLOC_ARENA_MAX", "RUST_LOG")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ODVS_") and k not in drop}
    env.update(PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}", PYTHONUNBUFFERED="1",
               PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
    return env


def explicit_defaults(argv: list[str]) -> list[str]:
    """The page's command with the defaults it relies on spelled out, so that their ports move too:
    ``odvs-agent hub`` gets ``--port 9876 --web-port 9090`` (its defaults), and a bare ``connect`` in
    ``--rerun`` the default hub URL (``viewer.recording.default_url()``)."""
    from viewer.recording import DEFAULT_PORT, DEFAULT_WEB_PORT, default_url

    out = list(argv)
    for i, a in enumerate(out[:-1]):
        if a == "--rerun":
            out[i + 1] = ",".join(f"connect:{default_url()}" if part == "connect" else part
                                  for part in out[i + 1].split(","))
    if out[:2] == ["odvs-agent", "hub"] and "--port" not in out:
        out += ["--port", str(DEFAULT_PORT), "--web-port", str(DEFAULT_WEB_PORT)]
    return out


def ctrl_c_or_term(argv: list[str]) -> int:
    """How the page's processes are stopped: Ctrl-C (SIGINT) in the agents' and the hub's terminals,
    SIGTERM to the bridge and the world: the page offers both."""
    return signal.SIGINT if Path(argv[0]).name == "odvs-agent" else signal.SIGTERM


def site_dir(tmp: Path) -> Path:
    """A fresh directory with what the page's relative paths need."""
    (tmp / "simworld").symlink_to(ROOT / "simworld", target_is_directory=True)
    return tmp


def report(mismatches: list[Mismatch]) -> str:
    return f"{len(mismatches)} difference(s) between the page and what its commands print:\n\n" + \
        "\n\n".join(str(m) for m in mismatches)


# --- the tutorial, run -------------------------------------------------------------------------------
def test_the_tutorial_runs_as_written(tmp_path):
    for tool in ("odvs-agent", "odvs-sim", "odvs-bridge", "rerun"):
        assert (BIN / tool).exists(), f"{BIN / tool} is missing: run `make venv` (the page runs it from PATH)"
    doc = parse(TUTORIAL, "docs/tutorial.md")
    commands = [c.text.split()[:2] for b in doc.blocks for c in b.commands]
    assert len(commands) >= 12 and any(b.hints.get("stop") is not None for b in doc.blocks), commands
    work = site_dir(tmp_path)
    # the page's output is a warm run: a first run also prints "compiled the learning kernel in ..."
    # (the page says so); compile here so that this test does not depend on which ran before it
    from agent.config import preset
    from agent.train import warm_up
    warm_up(preset("paper"))
    t0 = time.monotonic()
    with DocRun(doc, work, command_env(), rewrite=explicit_defaults, stop_signal=ctrl_c_or_term) as run:
        mismatches = run.run()
    took = time.monotonic() - t0
    print(f"\ntutorial: {len(commands)} commands in {took:.1f} s; blocks: " +
          ", ".join(f"{w.rsplit(':', 1)[1]} {s:.1f}s" for w, s in run.timings))
    hub = [p for p, _ in run.done if p.argv[:2] == ["odvs-agent", "hub"]]
    assert hub, "the page has no hub command any more"
    assert not mismatches, report(mismatches)
    # the recording the page's last step opens: every process's file, written
    replay = re.search(r"^rerun (rec/\S+\.rrd(?: rec/\S+\.rrd)*)$", TUTORIAL.read_text(), re.M)
    assert replay, "the page's replay command (rerun rec/...) is gone"
    empty = [f for f in replay.group(1).split() if not (work / f).is_file() or (work / f).stat().st_size == 0]
    assert not empty, f"the recording files the page replays were not written: {empty}"


# --- the comparison can fail, and says where ------------------------------------------------------------
PY = "python3 -c"


def page(tmp_path: Path, text: str) -> Doc:
    f = tmp_path / "page.md"
    f.write_text(text)
    return parse(f, "page.md")


def run_page(tmp_path: Path, text: str, **kw) -> list[Mismatch]:
    doc = page(tmp_path, text)
    with DocRun(doc, tmp_path, command_env(), ready_timeout_s=30.0, stop_timeout_s=20.0, **kw) as run:
        return run.run()


SCRIPT = "import sys; print('trained 200 episodes in 1.23 s (4,567 steps/s)'); print('wrote p.npz (sha256:0123456789ab...)'); " \
         "print('greedy success: 93.5%', file=sys.stderr)"


def test_a_changed_word_and_a_missing_line_are_reported_with_page_line_and_command(tmp_path):
    ok = f"# A page\n\n```\n$ {PY} \"{SCRIPT}\"\ntrained 200 episodes in 9.87 s (1,234 steps/s)\n" \
         "wrote p.npz (sha256:fedcba987654...)\ngreedy success: 93.5%\n```\n"
    assert run_page(tmp_path, ok) == []  # times, rates and digests are masked; stderr is in order
    drifted = ok.replace("\ntrained 200", "\nlearned 200").replace("greedy success: 93.5%\n", "")
    found = run_page(tmp_path, drifted)
    assert len(found) == 1, found
    text = str(found[0])
    assert text.startswith(f"page.md:4: `{PY} \"{SCRIPT}\"`: printed what the page does not show"), text
    assert "- page.md:5: learned 200 episodes in 9.87 s (1,234 steps/s)" in text
    assert "+ printed: trained 200 episodes in 1.23 s (4,567 steps/s)" in text
    assert "+ printed: greedy success: 93.5%" in text  # the line the page lacks
    # a stable figure is compared: 93.4% is not 93.5%
    found = run_page(tmp_path, ok.replace("success: 93.5%\n", "success: 93.4%\n"))
    assert len(found) == 1 and "- page.md:7: greedy success: 93.4%" in str(found[0]), found


def test_a_line_the_page_shows_but_the_command_does_not_print_is_reported(tmp_path):
    extra = f"```\n$ {PY} \"print('one')\"\none\ntwo\n```\n"
    found = run_page(tmp_path, extra)
    assert len(found) == 1 and "- page.md:4: two" in str(found[0]) and "+ printed" not in str(found[0]), found
    found = run_page(tmp_path, "<!-- docrun: exit 3 -->\n" + extra.replace("two\n", ""))
    assert len(found) == 1 and str(found[0]).startswith("page.md:3: ") and "exited 0, not 3" in str(found[0]), found


SERVER = ("import signal, sys, time; print('server: listening on tcp/127.0.0.1:7447'); print('server: ready'); "
          "signal.signal(signal.SIGINT, lambda *a: (print('server: stopped; episodes 7, rejected 0'), sys.exit(0))); "
          "time.sleep(60)")


def test_background_ports_and_stop_lines(tmp_path):
    base = ("<!-- docrun: ports 7447 -->\n\n<!-- docrun: background -->\n```\n"
            f"$ {PY} \"{SERVER}\"\nserver: listening on tcp/127.0.0.1:7447\nserver: ready\n```\n\n"
            "```\n$ python3 -c \"print('seed 7447 here')\"\nseed 7447 here\n```\n\n"
            "<!-- docrun: stop; vary episodes -->\n```\nserver: stopped; episodes 2, rejected 0\n```\n")
    doc = page(tmp_path, base)
    assert doc.ports == [7447] and [b.line for b in doc.blocks] == [4, 10, 16]
    with DocRun(doc, tmp_path, command_env(), ready_timeout_s=30.0, stop_timeout_s=20.0) as run:
        assert run.run() == []
    # the page's port became a free one, in the command that ran and in the output compared
    port = run.ports[7447]
    ran = [p for p, _ in run.done if "seed" in p.command.text][0]
    assert port != 7447 and ran.argv[-1] == f"print('seed {port} here')" and ran.lines() == [f"seed {port} here"]
    assert [code for _, code in run.done] == [0, 0]  # the command, then the server after its SIGINT
    found = run_page(tmp_path, base.replace("rejected 0\n```\n", "rejected 1\n```\n"))
    assert len(found) == 1 and "page.md:17" in str(found[0]) and "rejected 1" in str(found[0]), found
    found = run_page(tmp_path, base.replace("server: ready\n", "server: up\n"))
    assert len(found) == 1 and "began with what the page does not show" in str(found[0]), found
    assert "+ printed: server: listening on tcp/127.0.0.1:7447" not in str(found[0])  # that line agreed


def test_a_server_that_ends_too_early_or_will_not_stop_is_reported(tmp_path):
    early = f"<!-- docrun: background -->\n```\n$ {PY} \"print('server: ready')\"\nserver: ready\nserver: listening\n```\n"
    with pytest.raises(RuntimeError, match=r"page.md:3: .* exited with 0 before it printed the 2 lines the page shows"):
        run_page(tmp_path, early)
    stubborn = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('server: ready'); "
                "time.sleep(60)")
    text = (f"<!-- docrun: background -->\n```\n$ {PY} \"{stubborn}\"\nserver: ready\n```\n\n"
            "<!-- docrun: stop -->\n```\nserver: ready\n```\n")
    doc = page(tmp_path, text)
    t0 = time.monotonic()
    with DocRun(doc, tmp_path, command_env(), ready_timeout_s=30.0, stop_timeout_s=1.0) as run:
        found = run.run()
    assert time.monotonic() - t0 < 20.0 and run.done[-1][1] == -signal.SIGTERM  # SIGINT ignored: SIGTERM
    assert len(found) == 1 and "exited -15 after SIGINT, not 0" in str(found[0]), found


def test_the_masks_keep_words_and_stable_figures():
    m = docrun.mask_lines
    assert m(["2026-12-20 02:54:18,417 odvs.agent INFO va1: granted control of r1, epoch 1"]) == \
        m(["... odvs.agent INFO va1: granted control of r1, epoch 1"])
    assert m(["goal g731653101: va1: reached, 55 ms after, 0.77ms, t=51.3 s"]) == \
        m(["goal g12345678: va1: reached, 3 ms after, 1.13ms, t=9.0 s"]) != m(["goal g12345678: va1: reached"])
    assert m(["waiting up to 60 s"]) != m(["waiting up to 30 s"])  # a whole number of seconds is a setting
    assert m(["stopped; episodes 2, policy v3"], vary=["episodes", "policy"]) == \
        m(["stopped; episodes 14, policy v2"], vary=["episodes", "policy"])
    assert m(["21456 episodes"], vary=["episodes"]) != m(["21455 episodes"], vary=["episodes"])
    twice = ["goal g12345678: va1: routing", "goal g12345678: va1: routing", "goal g12345678: va1: reached"]
    assert docrun.diff([docrun.Shown(1, twice[0]), docrun.Shown(2, twice[2])], twice, "p.md") == []  # a step again
    assert docrun.diff([docrun.Shown(1, twice[0])], twice, "p.md") == ["+ printed: goal g12345678: va1: reached"]
    table = ["agent mode sees drives ver", "va1   practice yes  yes  1", "va2   idle     yes  no   1"]
    other = ["agent mode sees drives ver", "va1   lost     no   yes  1", "va2   practice no   no   1"]
    cols = ["mode", "sees"]
    assert m(table, columns=cols) == m(other, columns=cols)
    assert m(table, columns=cols) != m([*other[:2], "va2 idle yes yes 1"], columns=cols)  # drives is compared


def test_a_page_that_breaks_the_format_is_refused(tmp_path):
    with pytest.raises(DocError, match=r"page.md:1: unknown docrun directive 'backgruond'"):
        page(tmp_path, "<!-- docrun: backgruond -->\n```\n$ true\n```\n")
    with pytest.raises(DocError, match="right before its block"):
        page(tmp_path, "<!-- docrun: background -->\ntext\n```\n$ true\n```\n")
    with pytest.raises(DocError, match="without `\\$ ` commands"):
        page(tmp_path, "<!-- docrun: background -->\n```\nno command\n```\n")
    assert page(tmp_path, "```sh\nmake venv\n```\n").blocks == []  # a setup block is not run


# --- README --------------------------------------------------------------------------------------------
def test_readme_runs_nothing_it_could_and_its_demo_excerpt_is_what_the_demo_prints():
    doc = parse(README, "README.md")
    unrun = [c.text for b in doc.blocks for c in b.commands if "skip" not in b.hints]
    assert not unrun, f"README.md commands that the tests neither run nor skip: {unrun}"
    ran = {shlex.split(c.text, comments=True)[0].rsplit("/", 1)[-1] for b in doc.blocks for c in b.commands}
    assert ran == {"odvs-sim", "make"}, ran  # a new README command: run it here, or say why not
    cmd = next(c for b in doc.blocks for c in b.commands if "odvs-sim demo" in c.text)
    argv = shlex.split(cmd.text, comments=True)
    problems = demo_excerpt_problems(cmd.shown, argv[argv.index("--out") + 1])
    assert not problems, "README.md's demo excerpt differs from what the demo prints:\n" + "\n".join(problems)


def test_a_drifted_demo_excerpt_line_is_reported():
    from harness.docrun import Shown

    doc = parse(README, "README.md")
    cmd = next(c for b in doc.blocks for c in b.commands if "odvs-sim demo" in c.text)
    edits = {"goals reached:": "goals done:", "| gates:": "| gate:", "simulated s (driven by": "sim s (driven by",
             "native viewer:": "viewer:", "process logs in": "logs in"}
    drifted, hit = [], []
    for s in cmd.shown:
        t = s.text
        for a, b in edits.items():
            if a in t:
                t = t.replace(a, b, 1)
                hit.append(s.line)
                break
        drifted.append(Shown(s.line, t))
    problems = demo_excerpt_problems(drifted, "/tmp/demo-check")
    assert len(hit) >= len(edits) and sorted({int(p.split(":")[1]) for p in problems}) == sorted(set(hit)), problems
    assert any("- shown: goals done: 6/6" in p and "+ would print: goals reached: #/#" in p for p in problems), problems


def demo_excerpt_problems(shown_lines, out: str) -> list[str]:
    """What in the shown lines of ``odvs-sim demo --out OUT`` the demo would not print: one entry
    per line, naming README.md's line, the line shown and what the demo prints instead."""
    from protocol import keys
    from simworld import demo
    from simworld.world import load_world
    from viewer.hub import Hub

    ids = [c.id for c in load_world(demo.DEFAULT_WORLD).cameras]
    problems: list[str] = []

    def bad(s, why, want=None):
        problems.append(f"README.md:{s.line}: {why}\n    - shown: {s.text}" + (f"\n    + would print: {want}"
                                                                                 if want is not None else ""))

    shown = [s for s in shown_lines if s.text.strip() and s.text.strip() != "..."]
    # the live view: what the demo prints for its default hub (--rerun-bind 127.0.0.1, --rerun-port 9876)
    view = [line for line in demo.viewing_text(Hub(port=9876, bind="127.0.0.1").urls()).splitlines() if line.strip()]
    for want, s in zip(view, shown):
        if s.text != want:
            bad(s, "not the demo's live-view line", want)
    # the summary's lines with every figure masked, in the order format_summary prints them
    template = [_figures(t) for t in demo.format_summary(_summary(ids)).splitlines()]
    at = 0
    status_re = re.compile(r"^\[(?P<phase>[^]]+)\] alive: (?P<alive>.*?) \| drives: (?P<holder>\S+) \(epoch "
                           r"(?P<epoch>\d+)\) \| goal: (?P<goal>\S+) \| policies: (?P<pol>.*?) \| gates: (?P<gates>\d+)$")
    goal_re = re.compile(r"^(?P<gid>goal\S*): (?P<r>reached|NOT reached) in (?P<cam>\S+)'s view after "
                         r"(?P<t>[\d.]+) simulated s \(driven by (?P<by>.*)\)$")
    for s in shown[len(view):]:
        t = s.text
        if t.startswith("["):
            g = status_re.match(t)
            if not g:
                bad(s, "not the shape of the demo's status line (simworld.demo.status_line)")
                continue
            alive = set()
            for name in g["alive"].split(", ") if g["alive"] != "-" else []:
                if name == "world":
                    alive.add(keys.ALIVE_SIM)
                elif name.startswith("bridge "):
                    alive.add(keys.alive_bridge(name.split()[1]))
                else:
                    alive |= {keys.alive_agent(a) for a in name.split(",")}

            class Lease:
                holder = None if g["holder"] == "nobody" else g["holder"]
                epoch = int(g["epoch"])
            lease = None if g["holder"] == "-" else Lease
            pols = dict(p.split(":") for p in g["pol"].split()) if g["pol"] != "-" else {}
            want = demo.status_line(g["phase"], alive, lease, pols, g["goal"], int(g["gates"]))
            if want != t:
                bad(s, "not what status_line prints for what it shows", want)
        elif re.match(r"^goal\S*: ", t) and not t.startswith("goals reached"):
            g = goal_re.match(t)
            if not g:
                bad(s, "not the shape of the demo's goal line (simworld.demo.goal_line)")
                continue
            by = g["by"].split(", ") if g["by"] != "-" else []
            want = demo.goal_line(g["gid"], g["r"] == "reached", g["cam"], float(g["t"]), by)
            if want != t:
                bad(s, "not what goal_line prints for what it shows", want)
        elif t.startswith("summary written to"):
            if t != demo.written_line(out):
                bad(s, f"not the demo's last line for --out {out}", demo.written_line(out))
        elif _figures(t) in template[at:]:
            at = template.index(_figures(t), at) + 1
        else:
            near = max(template, key=lambda x: _common(x, _figures(t)))
            bad(s, "not a line of the demo's summary (simworld.demo.format_summary), or out of its order", near)
    return problems


def _figures(text: str) -> str:
    return re.sub(r"\d+(?:\.\d+)?", "#", text)


def _common(a: str, b: str) -> int:
    import difflib
    return difflib.SequenceMatcher(None, a, b).find_longest_match().size


def _summary(ids: list[str]) -> dict:
    """A summary of the demo's shape for the demo world's agents (figures made up: they are masked)."""
    procs = [f"agent-{a}" for a in ids] + ["bridge", "world"]
    return {
        "goals": {"reached": 5, "total": 6}, "handovers": 11, "longest_command_gap_same_holder_s": 0.3,
        "command_gap_at_handover_s": {"max": 0.2},
        "adoption": {a: {"after_session_open_ms": 40.1, "origin": ids[0]} for a in ids[1:]},
        "accepted_commands": 600, "fenced_commands": 1, "stale_commands": 0, "two_controller_moments": 0,
        "latency_ms": {"p50": 2.1, "p99": 8.3, "n": 600},
        "detector": {"px_median": 0.2, "px_p95": 0.4, "heading_deg_median": 1.5, "heading_deg_p95": 6.0, "n": 500},
        "rescues": 2, "world_frames": {"sent": 2000, "late": 50, "late_fraction": 0.025}, "watchdog_trips": 0,
        "rerun": {"recording_id": "odvs-demo-x", "files": ["out/demo/rerun/world.rrd"]},
        "cpu": {p: {"core_fraction": 0.5, "core_fraction_per_real_time": 0.125} for p in procs},
        "exit_codes": {p: 0 for p in procs},
    }


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_readme_demo_command_runs_and_prints_the_lines_its_excerpt_shows(tmp_path):
    """README's `odvs-sim demo`, run for real but short (one goal, 4x, no viewer, a free seed port):
    it exits 0 and prints every summary line the excerpt shows, figures aside, and a status line of
    each phase the excerpt shows. The agents' search for their gates is chance: this takes about
    1.5 minutes, at most about 8 (the demo's own time-outs: discovery 1500 and the goal 300
    simulated s)."""
    import subprocess

    from runtime.session import free_port
    doc = parse(README, "README.md")
    cmd = next(c for b in doc.blocks for c in b.commands if "odvs-sim demo" in c.text)
    p = subprocess.run([str(BIN / "odvs-sim"), "demo", "--goals", "1", "--time-scale", "4", "--view", "off",
                        "--out", str(tmp_path / "demo"), "--listen-port", str(free_port())],
                       capture_output=True, text=True, timeout=840, env=command_env(), cwd=ROOT)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    printed = [ln.strip() for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    masked = {_figures(ln) for ln in printed}
    phases = {ln.split("]")[0] for ln in printed if ln.startswith("[")}
    missing = []
    for s in cmd.shown:
        t = s.text.strip()
        if not t or t == "..." or t.startswith(("native viewer", "browser", "live view", "recording ",
                                                 "summary written", "goal6", "goals reached")):
            continue  # the viewer's lines (--view off), the paths, the goals this short run does not send
        if t.startswith("["):
            phase = t.split("]")[0].replace("/6", "/1")
            if phase not in phases:
                missing.append(f"README.md:{s.line}: no status line of phase {phase}]")
        elif _figures(t) not in masked and not re.match(r"^goal\d+: reached in ", t):
            missing.append(f"README.md:{s.line}: not printed (figures aside): {t}")
    assert any(re.match(r"^goal1: (reached|NOT reached) in va3's view after ", ln) for ln in printed), printed[-20:]
    assert "goals reached: #/#" in masked
    assert not missing, "\n".join(missing) + "\n--- printed:\n" + "\n".join(printed[-40:])
