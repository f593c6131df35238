"""The layer rule of docs/architecture.md: every package imports only downward.

    trulyppo_app       the ``trulyppo`` command and the Python API (composition root)
    trulyppo_learner   trulyppo_actor      the two services; neither imports the other
    trulyppo           the shared library: maths, policy, rollout, chunk, wire, transport, config

Checked on the source (every ``import`` statement, at module level or inside a function), so a
lazy import inside a function cannot hide an upward dependency.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = {
    "trulyppo": ROOT / "src" / "trulyppo",
    "trulyppo_app": ROOT / "src" / "trulyppo_app",
    "trulyppo_learner": ROOT / "services" / "learner" / "trulyppo_learner",
    "trulyppo_actor": ROOT / "services" / "actor" / "trulyppo_actor",
}
#: which of our packages each package may import (itself included)
ALLOWED = {
    "trulyppo": {"trulyppo"},
    "trulyppo_learner": {"trulyppo_learner", "trulyppo"},
    "trulyppo_actor": {"trulyppo_actor", "trulyppo"},
    "trulyppo_app": {"trulyppo_app", "trulyppo_learner", "trulyppo_actor", "trulyppo"},
}
#: library modules that must not depend on any other trulyppo module (imported everywhere)
LEAVES = ("errors",)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level module name) of every absolute import in the file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
            if node.module == "trulyppo":  # ``from trulyppo import transport``: a submodule
                out += [(node.lineno, f"trulyppo.{a.name}") for a in node.names]
    return out


def _violations(package: str) -> list[str]:
    bad = []
    for path in sorted(PACKAGES[package].rglob("*.py")):
        for line, name in _imports(path):
            top = name.split(".")[0]
            if top in PACKAGES and top not in ALLOWED[package]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return bad


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_imports_only_downward(package: str) -> None:
    assert PACKAGES[package].is_dir()
    assert _violations(package) == []


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    """The rule is not vacuous: a library module importing a service is caught (also lazily)."""
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from trulyppo_learner.run import train\n    import trulyppo_app\n")
    names = [n.split(".")[0] for _, n in _imports(f)]
    assert names == ["trulyppo_learner", "trulyppo_app"]
    assert all(n not in ALLOWED["trulyppo"] for n in names)


@pytest.mark.parametrize("leaf", LEAVES)
def test_leaf_modules_import_no_trulyppo_module(leaf: str) -> None:
    path = PACKAGES["trulyppo"] / f"{leaf}.py"
    assert [n for _, n in _imports(path) if n.split(".")[0] in PACKAGES] == []


def test_commands_that_need_no_transport_do_not_load_zenoh() -> None:
    """``trulyppo plot`` and ``trulyppo eval`` (and the CLI's parser) load no Zenoh and no Ray."""
    code = (
        "import sys\n"
        "import trulyppo_app.cli as cli, trulyppo_learner.plot, trulyppo_learner.evaluate\n"
        "cli.build_parser()\n"
        "print(sorted(m for m in ('zenoh', 'ray') if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]", out.stderr
