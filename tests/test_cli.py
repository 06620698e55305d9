"""The odvs-agent commands, run as a user runs them, asserting on what they print."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from agent.policy_file import load_policy

POLICY = Path(__file__).resolve().parents[1] / "docs" / "first_agent_best.npz"


def run(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "agent.cli", *args], capture_output=True, text=True, timeout=300)
    if check and p.returncode != 0:
        raise AssertionError(f"exit {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "policy.npz"
    p = run("train", "--preset", "paper", "--height", "1.8", "--seed", "0", "--max-episodes", "3000",
            "--tests", "300", "--out", str(out), "--json")
    return out, json.loads(p.stdout)


def test_train_json_reports_what_scripts_need(trained):
    out, data = trained
    for key in ("episodes", "steps", "seconds", "success_rate", "policy_id"):
        assert key in data
    assert data["episodes"] == 3000 and data["steps"] > 3000 and data["tests"] == 300
    assert 0.0 <= data["success_rate"] <= 1.0
    rec = load_policy(out)
    assert rec.policy_id == data["policy_id"] and rec.episodes == 3000 and rec.camera_height_m == 1.8
    assert rec.success == data["success_rate"] and rec.success_tests == 300


def test_train_is_repeatable_with_a_seed(trained, tmp_path):
    _, first = trained
    p = run("train", "--seed", "0", "--max-episodes", "3000", "--tests", "300", "--json")
    again = json.loads(p.stdout)
    assert (again["steps"], again["success_rate"]) == (first["steps"], first["success_rate"])


def test_train_text_output(tmp_path):
    p = run("train", "--seed", "1", "--max-episodes", "200", "--tests", "50")
    assert "trained preset=paper camera=1.8 m seed=1: 200 episodes" in p.stdout
    assert "312 empty skipped" in p.stdout
    assert "greedy success:" in p.stdout and "on 50 tests" in p.stdout


def test_evaluate_on_another_camera(trained):
    out, _ = trained
    data = json.loads(run("evaluate", str(out), "--height", "2.4", "--tests", "200", "--json").stdout)
    assert data["height_m"] == 2.4 and data["episodes"] == 200
    assert data["successes"] == round(data["success_rate"] * 200)
    text = run("evaluate", str(out), "--tests", "100").stdout
    assert "greedy success" in text and "/100 test episodes" in text


def test_evaluate_refuses_a_truncated_file(trained, tmp_path):
    out, _ = trained
    bad = tmp_path / "cut.npz"
    bad.write_bytes(out.read_bytes()[:5000])
    p = run("evaluate", str(bad), check=False)
    assert p.returncode == 3 and "truncated or corrupt" in p.stderr and "Traceback" not in p.stderr


def test_evaluate_refuses_another_layout(trained, tmp_path):
    out, _ = trained
    cfg = tmp_path / "phi8.toml"
    cfg.write_text('[state]\nphi_sectors = 8\n')
    p = run("evaluate", str(out), "--config", str(cfg), check=False)
    assert p.returncode == 3 and "layout" in p.stderr


def test_bad_configuration_names_the_key(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[sarsa]\nalpah = 0.3\n')
    p = run("train", "--config", str(cfg), check=False)
    assert p.returncode == 3 and "sarsa.alpah" in p.stderr
    cfg.write_text('[sarsa]\nalpha = 7\n')
    p = run("train", "--config", str(cfg), check=False)
    assert p.returncode == 3 and "sarsa.alpha" in p.stderr


def test_transfer_to_a_mirrored_camera_notices_and_mirrors(trained, tmp_path):
    out, _ = trained
    new = tmp_path / "t6.npz"
    data = json.loads(run("transfer", str(out), "--scenario", "T6", "--seed", "0", "--tests", "300",
                          "--out", str(new), "--json").stdout)
    assert data["jumpstart_success"] < 0.2  # the copy as it is drives the wrong way
    assert data["adopted"] == "mirrored" and data["probe_success"]["mirrored"] > 0.5
    assert data["success_rate"] > data["jumpstart_success"]
    rec = load_policy(new)
    assert rec.parent == data["source"] and rec.lineage[-1] == data["source"]
    assert rec.camera_height_m == 2.0


def test_show_prints_the_header(trained):
    out, data = trained
    p = run("show", str(out))
    assert f"policy_id: {data['policy_id']}" in p.stdout and "schema: odvs-policy/1" in p.stdout


def test_usage_errors():
    p = run("evaluate", "missing.npz", check=False)
    assert p.returncode == 3 and "missing.npz" in p.stderr
    p = run("train", "--tests", "0", check=False)
    assert p.returncode == 2 and "--tests" in p.stderr


def test_every_console_script_has_version_and_says_what_it_runs():
    import subprocess
    import sys
    from importlib.metadata import version
    for module, prog in (("agent.cli", "odvs-agent"), ("robot_bridge.cli", "odvs-bridge"), ("simworld.cli", "odvs-sim"),
                         ("security.cli", "odvs-site")):
        out = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and out.stdout.strip() == f"{prog} (odvs) {version('odvs')}", (module, out)
        helped = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=60)
        assert helped.returncode == 0 and f"{prog}:" in helped.stdout, (module, helped.stdout[:300])


def test_a_policy_of_another_preset_is_evaluated_with_it_or_the_error_says_which_option(tmp_path):
    out = tmp_path / "tuned.npz"
    run("train", "--preset", "tuned", "--seed", "0", "--max-episodes", "100", "--tests", "20", "--out", str(out))
    p = run("evaluate", str(out), "--tests", "20", "--json")  # the file names its preset: no flag needed
    assert json.loads(p.stdout)["episodes"] == 20
    p = run("evaluate", str(out), "--tests", "20", "--preset", "paper", check=False)
    assert p.returncode == 3 and "layout mismatch" in p.stderr
    assert "this file was trained with preset 'tuned': give --preset tuned" in p.stderr, p.stderr


def test_every_argument_of_every_command_has_help_that_names_its_default():
    import argparse

    from agent.cli import build_parser as agent_parser
    from robot_bridge.cli import build_parser as bridge_parser
    from security.cli import build_parser as site_parser
    from simworld.cli import build_parser as sim_parser

    def walk(name, p):
        for act in p._actions:
            if isinstance(act, argparse._SubParsersAction):
                for sub, sp in act.choices.items():
                    yield from walk(f"{name} {sub}", sp)
            elif not isinstance(act, (argparse._HelpAction, argparse._VersionAction)):
                yield name, act

    bad = []
    for prog, parser in (("odvs-agent", agent_parser()), ("odvs-bridge", bridge_parser()), ("odvs-sim", sim_parser()),
                         ("odvs-site", site_parser())):
        for name, act in walk(prog, parser):
            if not act.help:
                bad.append(f"{name} {act.dest}: no help")
            elif act.default not in (None, False, [], argparse.SUPPRESS) and "default" not in act.help:
                bad.append(f"{name} {act.dest}: the help does not say the default {act.default!r}")
    assert not bad, "\n".join(bad)


def test_exit_codes_of_the_tools_follow_the_contract():
    """2: something needed was not given; 3: a bad value (named, no traceback)."""
    p = run("status", check=False)
    assert p.returncode == 2 and "give --connect ENDPOINT" in p.stderr and "Traceback" not in p.stderr
    p = run("status", "--connect", "127.0.0.1:7447", check=False)
    assert p.returncode == 3 and "zenoh.connect[0]: expected an endpoint like tcp/HOST:PORT" in p.stderr
    assert "Traceback" not in p.stderr


def test_train_says_which_keys_differ_from_the_preset(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text('preset = "paper"\n[sarsa]\nlam = 0.1\n')
    p = run("train", "--config", str(f), "--set", "lem.delta_t=5", "--max-episodes", "20", "--tests", "10")
    assert p.stdout.splitlines()[0].startswith("trained preset=paper (+ sarsa.lam=0.1, lem.delta_t=5) camera=1.8 m")
    p = run("train", "--config", str(f), "--max-episodes", "20", "--tests", "10", "--json")
    assert json.loads(p.stdout)["overrides"] == {"sarsa.lam": 0.1}


def test_goal_refuses_a_pixel_outside_the_image_and_an_agent_that_is_not_alive():
    p = run("goal", "--agent", "va1", "9000", "300", "--connect", "tcp/127.0.0.1:1", check=False)
    assert p.returncode == 3 and "(9000, 300) is outside va1's image (640x480" in p.stderr
    from runtime.session import free_port
    p = run("goal", "--agent", "va9", "100", "100", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout-s", "5",
            check=False)
    assert p.returncode == 1 and "no agent va9 is alive (alive agents: none)" in p.stderr, p.stderr


# --- one CLI contract over every command: 2 usage, 3 bad input (named, no traceback) -----------------
def _programs():
    import agent.cli
    import robot_bridge.cli
    import security.cli
    import simworld.cli
    return {"odvs-agent": agent.cli, "odvs-bridge": robot_bridge.cli, "odvs-sim": simworld.cli,
            "odvs-site": security.cli}


def _leaf_commands():
    import argparse

    def walk(path, p):
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield path, {a.dest for a in p._actions}
            return
        for name, sp in subs[0].choices.items():
            yield from walk([*path, name], sp)
    for prog, mod in _programs().items():
        for path, dests in walk([], mod.build_parser()):
            yield prog, path, dests


LEAVES = list(_leaf_commands())
# what a command needs besides the option under test, so that it is the option that is checked
NEEDS = {"evaluate": [str(POLICY)], "transfer": [str(POLICY)], "show": [str(POLICY)], "push": [str(POLICY)],
         "pull": ["va1", "--out", "{tmp}/x.npz"], "goal": ["--agent", "va1", "100", "100"],
         "estop": ["--robot", "r1"], "record-video": ["--seconds", "1", "--out", "{tmp}/v.avi"],
         "init": ["--dir", "{tmp}/site"], "issue": ["x", "--role", "agent", "--dir", "{tmp}/site"],
         "acl": ["--dir", "{tmp}/site"], "sign-policy": [str(POLICY), "--key", "{tmp}/k"],
         "tags": ["--ids", "1", "--size-mm", "30", "--out", "{tmp}/t.png"]}
NEEDS_BY_PROG = {("odvs-bridge", "status"): ["--robot", "r1"], ("odvs-site", "show"): ["--dir", "{tmp}/site"]}


def _needs(prog: str, path: list[str], tmp) -> list[str]:
    got = NEEDS_BY_PROG.get((prog, path[-1]), NEEDS.get(path[-1], []))
    return [a.replace("{tmp}", str(tmp)) for a in got]


def _call(prog: str, argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = _programs()[prog].main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def _id(leaf):
    return f"{leaf[0]} {' '.join(leaf[1])}"


def test_the_contract_covers_every_command_of_the_four_programs():
    names = {_id(leaf) for leaf in LEAVES}
    assert {"odvs-agent goal", "odvs-agent policy push", "odvs-bridge estop", "odvs-sim demo", "odvs-site init"} <= names
    assert len(names) == len(LEAVES) >= 28


@pytest.mark.parametrize("leaf", LEAVES, ids=_id)
def test_every_command_refuses_an_unknown_option_with_exit_2(leaf, capsys, tmp_path):
    prog, path, _ = leaf
    seed = ["--connect", "tcp/127.0.0.1:1"] if prog == "odvs-bridge" and path[-1] in ("estop", "status") else []
    code, err = _call(prog, [*path, *_needs(prog, path, tmp_path), *seed, "--no-such-option"], capsys)
    assert code == 2 and "usage:" in err and "--no-such-option" in err and "Traceback" not in err, err


@pytest.mark.parametrize("leaf", [leaf for leaf in LEAVES if "connect" in leaf[2]], ids=_id)
def test_every_command_that_joins_a_site_refuses_a_bare_host_port_with_exit_3(leaf, capsys, tmp_path):
    prog, path, _ = leaf
    code, err = _call(prog, [*path, *_needs(prog, path, tmp_path), "--connect", "127.0.0.1:7447"], capsys)
    assert code == 3 and "expected an endpoint like tcp/HOST:PORT" in err and "Traceback" not in err, (code, err)


@pytest.mark.parametrize("leaf", [leaf for leaf in LEAVES if "config" in leaf[2]], ids=_id)
def test_every_command_with_a_configuration_refuses_a_missing_file_with_exit_3(leaf, capsys, tmp_path):
    prog, path, _ = leaf
    missing = tmp_path / "no-such.toml"
    code, err = _call(prog, [*path, *_needs(prog, path, tmp_path), "--config", str(missing)], capsys)
    assert code == 3 and str(missing) in err and "Traceback" not in err, (code, err)


@pytest.mark.slow
def test_train_says_when_it_compiled_the_kernel_and_does_not_count_it(tmp_path):
    """A first run (an empty numba cache) compiles for many seconds: train says so on stderr and
    leaves it out of its steps/s; a second run loads the cache and says nothing."""
    import os
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    args = [sys.executable, "-m", "agent.cli", "train", "--max-episodes", "200", "--tests", "10", "--json"]
    cold = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env, check=True)
    note = [ln for ln in cold.stderr.splitlines() if "compiled the learning kernel in" in ln]
    assert len(note) == 1 and "not counted in the training time below" in note[0], cold.stderr
    compile_s = float(note[0].split("kernel in ")[1].split(" s")[0])
    assert compile_s > json.loads(cold.stdout)["seconds"]  # 200 episodes learn in far less than a compile
    warm = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env, check=True)
    assert "compiled the learning kernel" not in warm.stderr, warm.stderr


def test_a_taken_port_is_said_with_the_option_that_moves_it_by_every_process(tmp_path):
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        for cmd in (["agent.cli", "run", "--id", "va1", "--state-dir", str(tmp_path), "--listen", ep],
                    ["robot_bridge.cli", "run", "--robot", "r1", "--state-dir", str(tmp_path), "--listen", ep],
                    ["simworld.cli", "run", "--listen", ep]):
            p = subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=120)
            assert p.returncode == 1, (cmd, p.returncode, p.stderr)
            assert "another process listens on that port" in p.stderr and "(--listen)" in p.stderr, p.stderr
            assert "Traceback" not in p.stderr and ".rs:" not in p.stderr, p.stderr
