"""What pyproject.toml says about the distribution, checked against the code: every third-party
package a module imports is declared (a runtime import in ``dependencies``, a test, bench, doc or
docker tool's in the ``dev`` extra), the licence is an SPDX expression, and every package folder is
installed."""
from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
INSTALLED = [p for p in PYPROJECT["tool"]["setuptools"]["packages"] if "." not in p]
TOOLS = ("bench", "tests", "docs", "docker")  # not installed: their imports need only the dev extra


def _name(req: str) -> str:
    return re.sub(r"[-_.]+", "-", re.split(r"[=<>!~\[; ]", req, 1)[0]).lower()


def _imports(folder: Path) -> dict[str, set[str]]:
    """top-level module name -> the files importing it (every import statement, lazy ones too)."""
    out: dict[str, set[str]] = {}
    for f in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                out.setdefault(n.split(".")[0], set()).add(str(f.relative_to(ROOT)))
    return out


def _local(name: str) -> bool:
    """A module of this repository (a package, or a helper beside the file that imports it)."""
    return any((ROOT / d / f"{name}.py").exists() or (ROOT / d / name).is_dir() for d in ("", *TOOLS, "tests/data"))


def _undeclared(folders, declared: set[str]) -> list[str]:
    dists = md.packages_distributions()
    bad = []
    for folder in folders:
        for mod, files in sorted(_imports(ROOT / folder).items()):
            if mod in sys.stdlib_module_names or mod == "__future__" or _local(mod):
                continue
            names = {_name(d) for d in dists.get(mod, [mod])}
            if not names & declared:
                bad.append(f"{mod} ({', '.join(sorted(names))}) imported by {', '.join(sorted(files)[:3])}")
    return bad


def test_every_runtime_import_is_a_declared_dependency():
    runtime = {_name(d) for d in PYPROJECT["project"]["dependencies"]}
    assert not _undeclared(INSTALLED, runtime), "\n".join(_undeclared(INSTALLED, runtime))


def test_every_tool_import_is_declared_too():
    every = {_name(d) for d in PYPROJECT["project"]["dependencies"]}
    every |= {_name(d) for deps in PYPROJECT["project"]["optional-dependencies"].values() for d in deps}
    assert not _undeclared(TOOLS, every), "\n".join(_undeclared(TOOLS, every))


def test_the_check_sees_an_undeclared_import(tmp_path, monkeypatch):
    """The checks above can fail: a module importing a package nobody declared is reported."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "mod.py").write_text("def f():\n    import yaml\n    import numpy\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    bad = _undeclared(["pkg"], {"numpy"})
    assert len(bad) == 1 and bad[0].startswith("yaml (pyyaml)")


def test_the_licence_is_an_spdx_expression_and_the_backend_supports_it():
    assert PYPROJECT["project"]["license"] == "Apache-2.0"
    requires = PYPROJECT["build-system"]["requires"]
    setuptools = next(r for r in requires if _name(r) == "setuptools")
    assert re.search(r">=\s*(\d+)", setuptools) and int(re.search(r">=\s*(\d+)", setuptools).group(1)) >= 77


def test_every_package_folder_is_installed():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    for pkg in INSTALLED:
        for sub in (ROOT / pkg).rglob("*"):
            if sub.is_dir() and sub.name != "__pycache__" and any(sub.glob("*.py")) | any(sub.glob("*.toml")):
                dotted = ".".join(sub.relative_to(ROOT).parts)
                assert dotted in listed, f"{dotted} is a package folder not listed in pyproject.toml"


def test_nothing_in_the_repository_points_outside_the_clone_and_spec_sections_exist():
    """The problem definition is docs/spec.md; no tracked file refers to ../shared or to a path of
    the machine it was written on, and every "SPEC section N" names a section docs/spec.md has."""
    import re
    import subprocess
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, timeout=60).stdout.split()
    if not files:
        pytest.skip("not a git checkout")
    spec = (ROOT / "docs" / "spec.md").read_text()
    sections = set(re.findall(r"^## (\d+)\. ", spec, re.M))
    assert sections == {str(i) for i in range(1, 8)}, sections
    outside, missing = [], []
    for name in files:
        path = ROOT / name
        if path.suffix not in (".py", ".md", ".toml", ".yaml", ".json5", ".txt", "") or \
                name.startswith(("tests/data/", "docs/bench/")):  # recorded outputs: data, not references
            continue
        if name == "CHANGELOG.md" or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        if name != "tests/test_packaging.py" and re.search(r"\.\./shared/|/work/(main|shared)\b", text):
            outside.append(name)
        for n in re.findall(r"SPEC,? sections? (\d+)", text):
            if n not in sections:
                missing.append(f"{name}: SPEC section {n}")
    assert not outside, f"refer to files outside the clone: {outside}"
    assert not missing, missing


def test_what_the_docs_commands_write_into_the_checkout_is_ignored_by_git():
    """The tutorial and the README write into the checkout (policies, state, recordings, the demo's
    output); none of it may show up as something to commit."""
    import shutil
    import subprocess
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    written = ["my_policy.npz", "va2.npz", "tuned.npz", "state/va1/policy.npz", "state/bridge-r1/epoch.json",
               "rec/train.rrd", "rec/va1.rrd", "out/demo/summary.json", "out/demo/rerun/world.rrd", "x.rrd"]
    kept = ["docs/first_agent_best.npz", "tests/data/controller_policy.npz", "docs/tutorial.md"]
    p = subprocess.run(["git", "check-ignore", "--no-index", *written, *kept], cwd=ROOT, capture_output=True, text=True)
    assert sorted(p.stdout.split()) == sorted(written), p.stdout
