"""Integration fixtures: one local Ray runtime per test session (it costs ~5 s and ~1 GB), and
real ``ray start`` clusters (a head; a head and a second node) for the tests that need them."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from tests.conftest import free_port


@pytest.fixture(scope="session")
def ray_runtime() -> Iterator[None]:
    """A local Ray runtime for the whole session; DistributedRuntime reuses it."""
    import ray

    if not ray.is_initialized():
        ray.init(
            address="local",  # its own, never a cluster another test (or the user) runs
            num_cpus=4,
            include_dashboard=False,
            logging_level="WARNING",
            runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}},
        )
    yield
    ray.shutdown()


@dataclass
class RayNode:
    """One ``ray start --block`` process (a node of a real cluster) with ports of its own."""

    proc: subprocess.Popen[bytes]
    temp: Path
    log_path: Path
    #: flag name (without --) -> port, e.g. "node-manager-port"
    ports: dict[str, int]
    env: dict[str, str]

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def terminate(self) -> None:
        """SIGTERM the node's process group (its raylet, agents and workers): what the
        ``ray start --block`` process we started owns, nothing else on the machine."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)

    def stop(self) -> None:
        """:meth:`terminate`, wait (SIGKILL after 10 s), remove the temp dir."""
        self.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        shutil.rmtree(self.temp, ignore_errors=True)


#: the ports every node opens; each gets one of its own: a second Ray on this host (the
#: session's ray_runtime, another node of the same cluster) holds the defaults, and a clash
#: leaves a node without a job agent or a raylet
NODE_PORTS = (
    "dashboard-agent-listen-port",
    "dashboard-agent-grpc-port",
    "runtime-env-agent-port",
    "metrics-export-port",
    "node-manager-port",
    "object-manager-port",
)


def start_ray_node(log_dir: Path, name: str, *args: str) -> RayNode:
    """``ray start --block ARGS`` on this machine with its own ports and temp dir (a short path:
    Ray's sockets live there, and a socket path has at most 107 bytes); the token comes
    from where Ray finds it (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token), the
    same for every node started here."""
    ray_bin = Path(sys.executable).parent / "ray"
    ports = {p: free_port() for p in NODE_PORTS}
    temp = Path(f"/tmp/rn-{os.getpid()}-{ports['node-manager-port']}")
    cmd = [
        str(ray_bin),
        "start",
        "--block",
        *args,
        "--disable-usage-stats",
        *(f"--{p}={port}" for p, port in ports.items()),
        "--node-ip-address=127.0.0.1",
        f"--temp-dir={temp}",
    ]
    env = {**os.environ, "RAY_AUTH_MODE": "token"}
    # a throwaway node: on SIGTERM it shuts down at once instead of draining (up to 30 s)
    node_env = {**env, "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}
    log_path = log_dir / f"{name}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=node_env, start_new_session=True
        )
    return RayNode(proc, temp, log_path, ports, env)


def _wait_for_job_server(node: RayNode, address: str, timeout: float = 90) -> None:
    import urllib.error
    import urllib.request

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(f"{address}/api/version", timeout=2)
            return
        except urllib.error.HTTPError:
            return  # it answers (401 without the token): the job server is up
        except OSError:
            if node.proc.poll() is not None:
                break
            time.sleep(1)
    node.stop()
    pytest.fail(f"ray head did not come up:\n{node.log_text()[-3000:]}")


def start_ray_head(log_dir: Path, num_cpus: int, *args: str) -> tuple[RayNode, dict[str, Any]]:
    """A head node (``ARGS`` added, e.g. ``--resources``) once its job server answers, and what
    the ``ray_head`` fixture yields about it."""
    gcs, dash = free_port(), free_port()
    node = start_ray_node(
        log_dir,
        "head",
        "--head",
        f"--port={gcs}",
        f"--dashboard-port={dash}",
        "--dashboard-host=127.0.0.1",
        f"--num-cpus={num_cpus}",
        f"--ray-client-server-port={free_port()}",
        *args,
    )
    addr = f"http://127.0.0.1:{dash}"
    _wait_for_job_server(node, addr)
    return node, {"address": addr, "gcs": f"127.0.0.1:{gcs}", "env": node.env, "head": node}


@pytest.fixture
def ray_head(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A real ``ray start --head`` cluster (token authentication on, as Ray 2.6x defaults):
    ``address`` (the dashboard / job API), ``gcs`` (for ``--ray-address``), ``env``."""
    node, info = start_ray_head(tmp_path_factory.mktemp("rayhead"), num_cpus=3)
    yield info
    node.stop()


#: the custom resource the second node of ``ray_two_nodes`` offers (and nobody else)
SECOND_NODE_RESOURCE = "actor_node"


@pytest.fixture
def ray_two_nodes(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A head (1 CPU) and a second node joined to it with ``ray start --address`` (2 CPUs and
    2 of the custom resource ``actor_node``), each with ports and a temp dir of its own: what
    ``ray_head`` gives, plus ``worker`` (its :class:`RayNode`) once the head lists it alive."""
    log_dir = tmp_path_factory.mktemp("raycluster")
    head, info = start_ray_head(log_dir, num_cpus=1)
    worker = start_ray_node(
        log_dir,
        "worker",
        f"--address={info['gcs']}",
        "--num-cpus=2",
        f"--resources={json.dumps({SECOND_NODE_RESOURCE: 2})}",
    )
    try:
        wait_for_node(head, worker, info["gcs"])
        yield {**info, "worker": worker}
    finally:
        worker.terminate()  # both shut down at once
        head.terminate()
        worker.stop()
        head.stop()


def wait_for_node(
    head: RayNode,
    worker: RayNode,
    gcs: str,
    resource: str = SECOND_NODE_RESOURCE,
    timeout: float = 60,
) -> None:
    """Until ``ray status`` lists ``resource``, which only ``worker`` offers (it has joined)."""
    ray_bin = Path(sys.executable).parent / "ray"
    deadline = time.monotonic() + timeout
    out = ""
    while time.monotonic() < deadline and worker.proc.poll() is None:
        res = subprocess.run(
            [str(ray_bin), "status", f"--address={gcs}"],
            capture_output=True,
            text=True,
            timeout=30,
            env=head.env,
        )
        out = res.stdout + res.stderr
        if resource in out:
            return
        time.sleep(1)
    pytest.fail(f"the second Ray node did not join:\n{out[-2000:]}\n{worker.log_text()[-3000:]}")
