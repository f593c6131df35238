"""In CI (CI=true, .ci/run) a missing external tool fails its tests instead of skipping them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import tests.conftest as root


def test_missing_tool_skips_locally_and_fails_in_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(root, "find_tool", lambda name: None)
    monkeypatch.delenv("CI", raising=False)
    local = root.needs_tool("openssl", "x")
    assert local.name == "skipif"
    assert local.args == (True,)
    monkeypatch.setenv("CI", "true")
    ci = root.needs_tool("openssl", "x")
    assert ci.name == "usefixtures"
    assert ci.args == ("_fail_missing_tool_openssl",)


def test_the_ci_fixture_fails_the_test(tmp_path: Path) -> None:
    """A real pytest run of a test marked with a missing tool, under CI=true: it fails."""
    repo = Path(__file__).resolve().parents[2]
    # inside the repository (it imports tests.conftest), under a name no collection matches
    # (given explicitly, pytest runs it anyway) and unique to this process
    probe = repo / "tests" / "unit" / f"_probe_missing_tool_{os.getpid()}.py"
    probe.write_text(
        "import tests.conftest as c\n"
        "c.find_tool = lambda name: None\n"
        "@c.needs_tool('openssl', 'probe')\n"
        "def test_probe():\n    pass\n"
    )
    try:
        res = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(probe)],
            cwd=repo, capture_output=True, text=True, timeout=120,
            env={**os.environ, "CI": "true"},
        )  # fmt: skip
    finally:
        probe.unlink()
    assert res.returncode == 1, res.stdout
    assert "openssl is missing in CI" in res.stdout
