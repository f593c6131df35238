"""Shared fixtures. Keep this small: a free-port helper and a Zenoh router subprocess.

(Session-wide fixtures, e.g. a Ray runtime, go in their own section below.)
"""

from __future__ import annotations

import os
import selectors
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from trulyppo.ports import free_port

# --- ports -----------------------------------------------------------------------------------


@pytest.fixture
def free_tcp_port() -> int:
    return free_port()


@pytest.fixture
def free_port_factory() -> Callable[[], int]:
    """For tests that need several ports."""
    return free_port


# --- Zenoh router subprocess -----------------------------------------------------------------


class ZenohRouter:
    """``python -m trulyppo.transport router`` on a loopback port, as a separate process."""

    def __init__(self, port: int, log_dir: Path, auth_dictionary: Path | None = None) -> None:
        self.port = port
        self.auth_dictionary = auth_dictionary
        self.log_path = log_dir / f"zenoh-router-{port}.log"
        self.proc: subprocess.Popen[str] | None = None
        self.starts = 0

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self, timeout: float = 15.0) -> ZenohRouter:
        """Start (or restart on the same port) and wait, bounded, for its READY line."""
        assert self.proc is None or self.proc.poll() is not None, "router already running"
        cmd = [sys.executable, "-m", "trulyppo.transport", "router", "--listen", self.endpoint]
        if self.auth_dictionary is not None:
            cmd += ["--auth-dictionary", str(self.auth_dictionary)]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.starts += 1
        with open(self.log_path, "a") as log:
            self.proc = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env
            )
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    self.kill()
                    raise RuntimeError(
                        f"Zenoh router on {self.endpoint} did not start: "
                        f"{self.log_path.read_text()[-2000:]}"
                    )
                if sel.select(timeout=left):
                    line = self.proc.stdout.readline()
                    if line.startswith("READY"):
                        return self

    def kill(self) -> None:
        """SIGKILL (no goodbye to the clients) and reap."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self._reap()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._reap()

    def _reap(self) -> None:
        if self.proc is not None:
            self.proc.wait(timeout=10)
            if self.proc.stdout is not None:
                self.proc.stdout.close()


@pytest.fixture
def zenoh_router(tmp_path: Path) -> Iterator[Callable[..., ZenohRouter]]:
    """Factory: ``zenoh_router(auth_dictionary=None)`` starts a router on a free port; every
    router it started is stopped at teardown."""
    routers: list[ZenohRouter] = []

    def _start(auth_dictionary: Path | None = None) -> ZenohRouter:
        r = ZenohRouter(free_port(), tmp_path, auth_dictionary)
        routers.append(r)
        return r.start()

    yield _start
    for r in routers:
        r.stop()


# --- external tools --------------------------------------------------------------------------


def find_tool(name: str) -> str | None:
    """A command from the virtualenv's bin (where scripts/setup-dev.sh puts prometheus and
    promtool) or else from PATH."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    return shutil.which(name, path=path)


def in_ci() -> bool:
    """CI=true (set by .ci/run) or any other truthy spelling CI systems use (1, yes)."""
    return os.environ.get("CI", "").strip().lower() in {"true", "1", "yes", "on"}


def needs_tool(name: str, why: str) -> pytest.MarkDecorator:
    """Skip a test when ``name`` is missing, except in CI (``CI=true``, set by .ci/run), where a
    missing tool fails the run instead: a whole capability must never skip silently there."""
    missing = find_tool(name) is None
    if missing and in_ci():
        return pytest.mark.usefixtures("_fail_missing_tool_" + name.replace("-", "_"))
    return pytest.mark.skipif(missing, reason=f"needs {name} ({why})")


def _missing_tool_fixture(name: str) -> Callable[[], None]:
    def fixture() -> None:
        pytest.fail(f"{name} is missing in CI (scripts/setup-dev.sh provides it): not skipping")

    return fixture


for _tool in ("prometheus", "promtool", "openssl"):
    globals()["_fail_missing_tool_" + _tool] = pytest.fixture(
        _missing_tool_fixture(_tool), name="_fail_missing_tool_" + _tool
    )
