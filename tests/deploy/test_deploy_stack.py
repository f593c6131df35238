"""The compose stack's own commands, run as local processes on 127.0.0.1.

Read from docker-compose.yml (interpolated with .env.example plus the overrides below) and
translated only where one host must stand in for a network of containers:

- ``service:port`` references and in-container ports (``--port=6379``, ``--dashboard-port``,
  ``--metrics-port``, ``tcp/0.0.0.0:7447``) become 127.0.0.1 and a free port per (service, port);
  ``0.0.0.0`` binds become 127.0.0.1;
- every Ray node gets what separate containers get for free: its own temp dir and its own
  internal ports (``--node-manager-port`` ...) and ``--node-ip-address=127.0.0.1``;
- container paths (``/data/runs``, the router's config and credentials) become temp files;
- the router service runs the official image's ``zenohd``; there is no zenohd binary here, so
  its flags are applied to its config exactly as zenohd does (``_compose.zenohd_config``) and the
  result runs under ``python -m trulyppo.transport router`` (zenoh-python, the same Rust core);
- the environment is the image's (Dockerfile ENV) plus the service's ``environment:``.

Then: the head, the learner node and a worker join one Ray cluster with token auth on; the
learner is submitted exactly as the learner-job service submits it (``ray job submit``), trains
a few updates of Hopper-v5 through the usrpwd-protected router, the job succeeds, and its
/metrics (and, if installed, a real Prometheus started with the compose command) are scraped
while it runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from tests.conftest import find_tool, free_port
from tests.deploy._compose import (
    command_of,
    dockerfile_instructions,
    flag_value,
    host_path_of,
    load_compose,
    mounts_of,
    zenohd_config,
)

# generous: three Ray nodes, a job submission and Prometheus start on 2 cores that other work
# may share (measured ~60 s when the machine is free)
pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]

VENV_BIN = Path(sys.executable).parent
RUN_ID = "compose-stack-test"
UPDATES = 3
OVERRIDES = {
    "RAY_AUTH_TOKEN": secrets.token_hex(32),
    # distinct passwords: the actors must get theirs from the learner, not reuse its own
    "TRULYPPO_ZENOH_PASSWORD": secrets.token_hex(12),
    "TRULYPPO_ZENOH_ACTOR_PASSWORD": secrets.token_hex(12),
    "TRULYPPO_RUN_ID": RUN_ID,
    "TRULYPPO_TOTAL_STEPS": str(UPDATES * 2048),
    "TRULYPPO_ACTORS": "2",
    "TRULYPPO_WORKER_CPUS": "2",
}
#: ports a Ray node opens besides the ones compose names; containers keep their defaults apart
RAY_NODE_PORT_FLAGS = (
    "--node-manager-port",
    "--object-manager-port",
    "--dashboard-agent-listen-port",
    "--dashboard-agent-grpc-port",
    "--runtime-env-agent-port",
    "--metrics-export-port",
)
SERVICE_REF = re.compile(r"\b(?P<svc>[a-z][a-z0-9-]*):(?P<port>\d{2,5})\b")


class Stack:
    """The local stand-in for the compose project: ports, dirs, processes, teardown."""

    def __init__(self, compose: dict[str, Any], workdir: Path):
        self.compose = compose
        self.services: dict[str, Any] = compose["services"]
        self.work = workdir
        self.logs = workdir / "logs"
        self.logs.mkdir(parents=True)
        self.runs = workdir / "data" / "runs"
        self.checkpoints = workdir / "data" / "checkpoints"
        self.ports: dict[tuple[str, int], int] = {}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.old_procs: list[subprocess.Popen[bytes]] = []
        self.ray_nodes: set[str] = set()
        self.restarts: dict[str, int] = {}
        # unix socket paths must stay short: Ray's temp dirs go under /tmp
        self.ray_tmp = Path(f"/tmp/tpc-{os.getpid()}-{secrets.token_hex(2)}")
        self.image_env = self._image_env()

    # --- translation ---------------------------------------------------------------------
    def port(self, svc: str, container_port: int) -> int:
        key = (svc, container_port)
        if key not in self.ports:
            self.ports[key] = free_port()
        return self.ports[key]

    def local(self, tok: str, svc: str) -> str:
        """One token of ``svc``'s command (or of a process that runs on ``svc``)."""

        def ref(m: re.Match[str]) -> str:
            if m["svc"] in self.services:
                return f"127.0.0.1:{self.port(m['svc'], int(m['port']))}"
            return m[0]

        # its own ports first (0.0.0.0:N to listen on, 127.0.0.1:N in its healthcheck), then
        # references to other services
        tok = re.sub(
            r"\b(?:0\.0\.0\.0|127\.0\.0\.1):(\d+)",
            lambda m: f"127.0.0.1:{self.port(svc, int(m[1]))}",
            tok,
        )
        tok = SERVICE_REF.sub(ref, tok)
        flag, eq, val = tok.partition("=")
        if eq and re.fullmatch(r"--([a-z-]+-)?port", flag) and val.isdigit():
            tok = f"{flag}={self.port(svc, int(val))}"
        tok = tok.replace("0.0.0.0", "127.0.0.1")
        return tok.replace("/data/runs", str(self.runs)).replace(
            "/data/checkpoints", str(self.checkpoints)
        )

    def command(self, name: str, run_on: str | None = None) -> list[str]:
        return [self.local(t, run_on or name) for t in command_of(self.services[name])]

    def ray_node_extras(self, name: str, head: bool) -> list[str]:
        flags = [*RAY_NODE_PORT_FLAGS, *(("--ray-client-server-port",) if head else ())]
        cmd = command_of(self.services[name])
        for f in flags:
            assert not any(t.startswith(f + "=") for t in cmd), f"{name} pins {f}"
        return [
            "--node-ip-address=127.0.0.1",
            f"--temp-dir={self.ray_tmp / name}",
            *(f"{f}={free_port()}" for f in flags),
        ]

    def _image_env(self) -> dict[str, str]:
        """The final stage's ENV of the Dockerfile (PATH aside)."""
        instrs = dockerfile_instructions()
        final = max(i.stage for i in instrs)
        env: dict[str, str] = {}
        for ins in instrs:
            if ins.op == "ENV" and ins.stage == final:
                for k, v in re.findall(r"(\w+)=(\S+)", ins.args):
                    if k != "PATH":
                        env[k] = v
        return env

    def env(self, name: str) -> dict[str, str]:
        base = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith(("RAY_", "TRULYPPO_", "PYTEST_"))
        }
        svc_env = {k: str(v) for k, v in (self.services[name].get("environment") or {}).items()}
        return {
            **base,
            **self.image_env,
            **svc_env,
            "PATH": f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        }

    # --- processes -----------------------------------------------------------------------
    def start_ray_node(self, name: str) -> subprocess.Popen[bytes]:
        cmd = self.command(name)
        assert cmd[:2] == ["ray", "start"], cmd
        head = "--head" in cmd
        return self.start(name, [*cmd, *self.ray_node_extras(name, head)], self.env(name))

    def restart(self, name: str) -> bool:
        """Restart a Ray node that exited (at most twice per node); False when used up."""
        self.restarts[name] = self.restarts.get(name, 0) + 1
        if self.restarts[name] > 2 or name not in self.ray_nodes:
            return False
        with _suppress():
            os.killpg(self.procs[name].pid, signal.SIGKILL)
        self.start_ray_node(name)
        return True

    def start(self, name: str, argv: list[str], env: Mapping[str, str]) -> subprocess.Popen[bytes]:
        if argv[:2] == ["ray", "start"]:
            self.ray_nodes.add(name)
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115
        proc = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(env),
            cwd=self.work,
            start_new_session=True,
        )
        log.close()
        if name in self.procs:
            self.old_procs.append(self.procs[name])
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def driver_logs(self) -> str:
        """The tail of the Ray job driver's log (Ray keeps it in the node's session dir)."""
        logs = sorted(self.ray_tmp.glob("*/session_*/logs/job-driver-*.log"))
        return "".join(f"--- {p.name}\n{p.read_text(errors='replace')[-4000:]}" for p in logs)

    def stop(self) -> None:
        procs = [*self.procs.values(), *self.old_procs]
        for proc in procs:
            if proc.poll() is None:
                with _suppress():
                    os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 8
        for proc in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        for proc in procs:
            with _suppress():
                os.killpg(proc.pid, signal.SIGKILL)
            with _suppress():
                proc.wait(timeout=10)
        # Ray workers and drivers that left our process groups: found by our unique temp dir
        for pid in _pids_mentioning(str(self.ray_tmp)):
            with _suppress():
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(self.ray_tmp, ignore_errors=True)


def _suppress() -> contextlib.suppress:
    return contextlib.suppress(ProcessLookupError, PermissionError)


def _pids_mentioning(text: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if text.encode() in (d / "cmdline").read_bytes():
                out.append(int(d.name))
        except OSError:
            continue
    return out


def _wait(what: str, check: Any, timeout: float, stack: Stack, names: tuple[str, ...]) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for n in names:
            proc = stack.procs.get(n)
            if proc is not None and proc.poll() is not None:
                # compose's `restart: unless-stopped`, bounded (a loaded machine can make a
                # Ray node miss its 30 s registration window)
                if stack.services[n].get("restart") == "unless-stopped" and stack.restart(n):
                    continue
                pytest.fail(
                    f"{n} exited ({proc.returncode}) while waiting for {what}:\n{stack.log(n)}"
                )
        result = check()
        if result:
            return result
        time.sleep(1.0)
    logs = "\n".join(f"--- {n}\n{stack.log(n)}" for n in names)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}\n{logs}")


def _healthcheck(stack: Stack, name: str) -> list[str]:
    test = stack.services[name]["healthcheck"]["test"]
    assert test[0] == "CMD"
    return [stack.local(t, name) for t in test[1:]]


def _healthy(stack: Stack, name: str) -> bool:
    res = subprocess.run(
        _healthcheck(stack, name), env=stack.env(name), capture_output=True, timeout=60
    )
    return res.returncode == 0


def _ray_list(stack: Stack, what: str, must: bool = True) -> list[dict[str, Any]] | None:
    dash = stack.port("ray-head", 8265)
    res = subprocess.run(
        [str(VENV_BIN / "ray"), "list", what, "--address", f"http://127.0.0.1:{dash}",
         "--format", "json", "--detail", "--limit", "1000"],
        env=stack.env("learner-job"),
        capture_output=True,
        text=True,
        timeout=60,
    )  # fmt: skip
    if res.returncode != 0 and not must:
        return None  # the dashboard is still starting
    assert res.returncode == 0, res.stderr[-2000:]
    if res.stdout.startswith("No resource"):
        return []
    data: list[dict[str, Any]] = json.loads(res.stdout)
    return data


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    s = Stack(load_compose(OVERRIDES), tmp_path)
    try:
        yield s
    finally:
        s.stop()


def test_compose_stack_trains_hopper_as_a_ray_job(stack: Stack) -> None:
    t0 = time.monotonic()
    svcs = stack.services

    # --- volumes-init: creates the run directory the checkpoints volume is mounted in
    init = [t for t in stack.command("volumes-init") if t not in ("-o", "-g", "trulyppo")]
    assert init[:2] == ["install", "-d"]
    subprocess.run(init, check=True, timeout=30)
    run_dir = stack.runs / RUN_ID
    assert run_dir.is_dir()

    # --- zenoh: zenohd's flags applied to the mounted router.json5; credentials from configs
    zsvc = dict(svcs["zenoh"])
    zsvc["command"] = stack.command("zenoh")
    path_map = {}
    for c in zsvc.get("configs", []):
        f = stack.work / f"config-{c['source']}"
        f.write_text(stack.compose["configs"][c["source"]]["content"])
        path_map[c["target"]] = str(f)
    router_cfg = stack.work / "router.json"
    router_cfg.write_text(str(zenohd_config(zsvc, path_map)))
    stack.start(
        "zenoh",
        [sys.executable, "-m", "trulyppo.transport", "router", "--config", str(router_cfg)],
        {**stack.env("learner"), "PYTHONUNBUFFERED": "1"},
    )

    # --- ray-head, then the learner node and a worker (compose: depends_on healthy head)
    assert stack.command("ray-head")[:3] == ["ray", "start", "--head"]
    stack.start_ray_node("ray-head")
    _wait("the ray-head healthcheck", lambda: _healthy(stack, "ray-head"), 120, stack,
          ("ray-head",))  # fmt: skip
    for name in ("learner", "ray-worker"):
        stack.start_ray_node(name)
    _wait("the router", lambda: "READY" in stack.log("zenoh"), 30, stack, ("zenoh",))
    # usrpwd is on: a client without the .env credentials is refused
    from trulyppo import transport

    endpoint = f"tcp/127.0.0.1:{stack.port('zenoh', 7447)}"
    with pytest.raises(transport.TransportError):
        transport.open_session(
            transport.ZenohSettings(mode="client", connect=(endpoint,), connect_timeout_s=1.0)
        ).close()

    def three_nodes() -> list[dict[str, Any]] | None:
        nodes = [n for n in _ray_list(stack, "nodes", must=False) or [] if n["state"] == "ALIVE"]
        return nodes if len(nodes) == 3 else None

    nodes = _wait(
        "3 alive Ray nodes", three_nodes, 120, stack, ("ray-head", "learner", "ray-worker")
    )
    for name in ("learner", "ray-worker"):
        assert _healthy(stack, name), f"{name} healthcheck failed"
    by_id = {n["node_id"]: n for n in nodes}
    learner_nodes = [n for n in nodes if "learner" in n["resources_total"]]
    assert len(learner_nodes) == 1
    # token authentication is on: the job API refuses a request without the token
    dash = stack.port("ray-head", 8265)
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(f"http://127.0.0.1:{dash}/api/jobs/", timeout=10)
    assert err.value.code in (401, 403)

    # --- prometheus (if installed): the compose command, its config's target made local
    prom_port = _start_prometheus(stack)

    # --- the learner, exactly as learner-job submits it
    job = stack.command("learner-job", run_on="learner")
    assert job[:3] == ["ray", "job", "submit"]
    metrics_url = f"http://127.0.0.1:{stack.port('learner', 9464)}/metrics"
    scrapes: list[dict[str, Any]] = []
    prom_up = False
    job_proc = stack.start("learner-job", job, stack.env("learner-job"))
    # the whole test (three Ray nodes, Prometheus and the job) took 50 s with two training runs
    # sharing the 2 cores: 120 s for the job alone is over 2x that, in a 900 s module timeout
    deadline = time.monotonic() + 120
    while job_proc.poll() is None and time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(metrics_url, timeout=2) as resp:
                text = resp.read().decode()
            fams = {f.name: f for f in text_string_to_metric_families(text)}
            scrapes.append(fams)
        except (OSError, ValueError):
            pass
        if prom_port is not None and not prom_up:
            prom_up = _prom_sees_learner(prom_port)
        time.sleep(0.3)
    if job_proc.poll() is None:
        pytest.fail(f"the job did not finish in time:\n{stack.driver_logs()}")
    out = stack.log("learner-job")
    assert job_proc.returncode == 0, out + stack.driver_logs()
    assert "succeeded" in out, out

    # --- what the job produced, where compose mounts it
    recs = [json.loads(line) for line in (run_dir / "updates.jsonl").read_text().splitlines()]
    assert [r["update"] for r in recs] == list(range(1, UPDATES + 1))
    assert all(r["chunks"] == 2 for r in recs)
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert (cfg["env_id"], cfg["surrogate"], cfg["total_steps"], cfg["actors"]) == (
        "Hopper-v5",
        "truly-ppo",
        int(OVERRIDES["TRULYPPO_TOTAL_STEPS"]),
        int(OVERRIDES["TRULYPPO_ACTORS"]),
    )
    ckpt_mount = {m.source: m.target for m in mounts_of(svcs["learner"])}["checkpoints"]
    assert list(Path(stack.local(ckpt_mount, "learner")).glob("ckpt-*.pt")), "no checkpoint"

    # --- /metrics was served in Prometheus text format while the job ran
    assert scrapes, f"never scraped {metrics_url}:\n{out}"
    samples = [{(x.name, tuple(sorted(x.labels.items()))): x.value for f in sc.values()
                for x in f.samples} for sc in scrapes]  # fmt: skip
    (info,) = [k for k in samples[-1] if k[0] == "trulyppo_info"]
    labels = dict(info[1])
    assert (labels["run_id"], labels["surrogate"], labels["env_id"]) == (
        RUN_ID,
        "truly-ppo",
        "Hopper-v5",
    )
    updates = max(v for sc in samples for k, v in sc.items() if k[0] == "trulyppo_updates_total")
    assert updates >= 1, "no scrape after the first update"
    # the paper's diagnostic, from a real update (NaN until the first one)
    ratio_max = [
        v for sc in samples for k, v in sc.items() if k[0] == "trulyppo_ratio_max" and v == v
    ]
    assert ratio_max, "no ratio diagnostics scraped"
    assert max(ratio_max) >= 1.0
    if prom_port is not None:
        assert prom_up, f"prometheus never scraped the learner:\n{stack.log('prometheus')}"

    # --- placement: actors on the worker node, the driver on the learner node
    actors = _ray_list(stack, "actors") or []
    rollout = [a for a in actors if a["class_name"] == "RolloutActor"]
    supervisor = [a for a in actors if a["class_name"] == "JobSupervisor"]
    assert len(rollout) == 2, [a["class_name"] for a in actors]
    for a in rollout:
        node = by_id[a["node_id"]]
        assert "learner" not in node["resources_total"], node
        assert not node["is_head_node"], node
    assert supervisor, [a["class_name"] for a in actors]
    assert all(by_id[a["node_id"]] is learner_nodes[0] for a in supervisor)
    print(f"compose stack test: {time.monotonic() - t0:.1f} s")


def _start_prometheus(stack: Stack) -> int | None:
    """The prometheus service's command with its mounted config (learner target made local,
    1 s scrapes); its compose healthcheck must pass. None when Prometheus is not installed."""
    from tests.unit.test_dashboard import rewritten_config

    prom = find_tool("prometheus")
    if prom is None:
        return None
    svc = stack.services["prometheus"]
    container_cfg = flag_value(command_of(svc), "--config.file")
    assert container_cfg is not None
    host_cfg = host_path_of(svc, container_cfg)
    assert host_cfg is not None
    (job,) = yaml.safe_load(host_cfg.read_text())["scrape_configs"]
    (target,) = job["static_configs"][0]["targets"]
    (stack.work / "prom").mkdir()
    local_cfg = rewritten_config(stack.work / "prom", stack.local(target, "prometheus"), "1s")
    cmd = []
    for tok in stack.command("prometheus"):
        if tok.startswith("--config.file="):
            tok = f"--config.file={local_cfg}"
        elif tok.startswith("--storage.tsdb.path="):
            tok = f"--storage.tsdb.path={stack.work / 'tsdb'}"
        cmd.append(tok)
    stack.start("prometheus", [prom, *cmd], stack.env("learner"))
    if shutil.which("wget"):  # the compose healthcheck (busybox wget there, GNU wget here)
        _wait("the prometheus healthcheck", lambda: _healthy(stack, "prometheus"), 60, stack,
              ("prometheus",))  # fmt: skip
    return stack.port("prometheus", 9090)


def _prom_sees_learner(port: int) -> bool:
    url = f"http://127.0.0.1:{port}/api/v1/query?query=up%7Bjob%3D%22trulyppo-learner%22%7D"
    try:
        with urllib.request.urlopen(url, timeout=2) as resp:
            data = json.loads(resp.read())
    except (OSError, ValueError):
        return False
    return any(r["value"][1] == "1" for r in data.get("data", {}).get("result", []))
