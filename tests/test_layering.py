"""The architecture's dependency rules, enforced (README.md, "Layout").

- The live Vision Agent (``odvs-agent run``) never loads the simulator (simworld), gymnasium, the
  offline kernel and trainer (agent.kernel, agent.gym_env, agent.train, ...), bench or tests: checked
  on the static import graph (every ``import`` statement, also inside functions) and on the modules
  a real ``odvs-agent run`` process loads (``python -X importtime``).
- protocol imports nothing of the project but itself; robot_bridge never imports agent or
  simworld; simworld never imports agent; production code and bench never import tests; only
  simworld's demo, the tests and bench use the harness, which imports no process's package.
"""
from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agent", "protocol", "robot_bridge", "simworld", "worldmodel", "runtime", "viewer", "security",
            "harness", "bench", "tests")
OFFLINE = ("agent.kernel", "agent.gym_env", "agent.train", "agent.experiments", "agent.transfer", "agent.figures",
           "agent.reference", "agent.offline_view", "agent.probe")
FORBIDDEN_LIVE = ("simworld", "gymnasium", "bench", "tests", *OFFLINE)


def _module_file(name: str) -> Path | None:
    base = ROOT / Path(*name.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def imports_of(name: str) -> set[str]:
    """Every module ``name``'s source imports, at module level or inside functions, resolved to
    absolute names (``from pkg import mod`` counts as pkg.mod when that is a module)."""
    path = _module_file(name)
    if path is None:
        return set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            for a in node.names:
                if _module_file(f"{mod}.{a.name}") is not None:
                    out.add(f"{mod}.{a.name}")
    return out


def closure(roots: list[str], extra: dict[str, set[str]] | None = None) -> dict[str, str]:
    """Every module reachable from ``roots`` by imports (ours followed, others recorded as leaves),
    each with the module that first imports it. ``extra``: added import edges (to test the test)."""
    seen = {r: "" for r in roots}
    todo = list(roots)
    while todo:
        mod = todo.pop()
        deps = imports_of(mod) | (extra or {}).get(mod, set())
        parents = [".".join(mod.split(".")[:i]) for i in range(1, len(mod.split(".")))]
        for dep in sorted(deps | set(parents)):
            if dep and dep not in seen:
                seen[dep] = mod
                if dep.split(".")[0] in PACKAGES:
                    todo.append(dep)
    return seen


def violations(found: dict[str, str], forbidden: tuple[str, ...]) -> list[str]:
    def chain(m: str) -> str:
        path = [m]
        while found.get(path[-1]):
            path.append(found[path[-1]])
        return " <- ".join(path)

    return sorted(chain(m) for m in found if any(m == f or m.startswith(f + ".") for f in forbidden))


# What ``odvs-agent run`` can load: the command line's module level, the live commands, the node.
LIVE_ROOTS = ["agent.live_cli", "agent.node"]


def _cli_module_level() -> set[str]:
    tree = ast.parse((ROOT / "agent" / "cli.py").read_text())
    out = set()
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level:
            out.add("agent." + node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_the_live_agent_imports_no_simulator_gym_offline_kernel_bench_or_tests():
    found = closure(LIVE_ROOTS + sorted(_cli_module_level()))
    assert "agent.controller" in found and "agent.sarsa" in found and "worldmodel.camera" in found
    assert not violations(found, FORBIDDEN_LIVE), "\n".join(violations(found, FORBIDDEN_LIVE))


def test_the_check_fails_when_a_simworld_import_is_added_to_the_live_path():
    for at in ("agent.node", "agent.controller", "agent.config"):
        found = closure(LIVE_ROOTS, extra={at: {"simworld.world"}})
        bad = violations(found, FORBIDDEN_LIVE)
        assert any(b.startswith("simworld.world <- " + at) for b in bad), bad
    found = closure(LIVE_ROOTS, extra={"agent.learner": {"agent.kernel"}})
    assert any(b.startswith("agent.kernel <- agent.learner") for b in violations(found, FORBIDDEN_LIVE))


def test_the_shared_update_is_the_offline_kernel_s_own():
    """The live learner's SARSA(lambda) update and the offline kernel's are one module."""
    assert "agent.sarsa" in imports_of("agent.learner") and "agent.sarsa" in imports_of("agent.kernel")
    import agent.kernel as K
    import agent.sarsa as S
    assert K.trace_update is S.trace_update and K.eps_greedy is S.eps_greedy and K.new_rng is S.new_rng


def test_a_running_agent_process_loads_none_of_them(tmp_path):
    """``odvs-agent run`` for real (no world: it waits for frames), under ``-X importtime``, which
    names every module the process imports; stopped by SIGTERM once it is ready."""
    from runtime.session import free_port

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "agent.cli", "run", "--id", "va1",
                             "--state-dir", str(tmp_path), "--listen", f"tcp/127.0.0.1:{free_port()}"],
                            cwd=str(tmp_path), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90.0
        ready = False
        while time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            if "ready" in line:
                ready = True
                break
        assert ready, f"the agent never became ready (exit {proc.poll()})"
        time.sleep(0.5)  # a few turns of the frame loop (no frames: the camera-silence path)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    loaded = {ln.split("|")[-1].strip() for ln in err.splitlines() if ln.startswith("import time:")}
    assert "agent.controller" in loaded and "zenoh" in loaded, "importtime output not understood"
    bad = sorted(m for m in loaded if any(m == f or m.startswith(f + ".") for f in FORBIDDEN_LIVE))
    assert not bad, f"the live agent process loaded {bad}"


def _modules(package: str) -> list[str]:
    out = []
    for p in sorted((ROOT / package).rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append(".".join(parts))
    return out


@pytest.mark.parametrize(("package", "forbidden"), [
    ("protocol", ("agent", "robot_bridge", "simworld", "worldmodel", "runtime", "viewer", "security", "harness",
                  "bench", "tests", "zenoh", "cryptography", "rerun", "cv2")),
    ("robot_bridge", ("agent", "simworld", "harness", "bench", "tests")),
    ("simworld", ("agent", "bench", "tests")),  # its demo starts a site with the harness
    ("worldmodel", ("agent", "simworld", "protocol", "harness", "bench", "tests")),
    ("runtime", ("agent", "simworld", "robot_bridge", "harness", "bench", "tests")),
    ("viewer", ("agent", "simworld", "robot_bridge", "harness", "bench", "tests")),
    ("security", ("simworld", "robot_bridge", "harness", "bench", "tests")),
    ("agent", ("bench", "tests", "robot_bridge", "harness")),
    # the harness starts processes as programs: it imports none of their packages
    ("harness", ("agent", "robot_bridge", "simworld", "viewer", "worldmodel", "bench", "tests")),
    ("bench", ("tests",)),
])
def test_dependency_direction(package, forbidden):
    found = closure(_modules(package))
    bad = violations(found, forbidden)
    assert not bad, f"{package} reaches what it must not:\n" + "\n".join(bad)


def test_every_process_s_session_helpers_load_no_zenoh_until_used():
    """``runtime.session`` (imported by every process and tool) and its bounded waits import zenoh
    only inside the functions that need it."""
    code = ("import json, sys, runtime.wait, runtime.session; "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'harness'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
