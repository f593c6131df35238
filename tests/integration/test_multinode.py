"""Actors on a second Ray node: a head and a ``ray start --address`` node on this machine, each
with its own ports (``ray_two_nodes``), and ``trulyppo train --ray-address`` whose actors ask for
the custom resource only the second node offers."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from tests.cli_runner import run_process
from tests.conftest import free_port
from tests.integration.conftest import SECOND_NODE_RESOURCE

pytestmark = pytest.mark.integration

#: the learner's log line for each incarnation (trulyppo_learner.distributed.Placement)
PLACED = re.compile(
    r"actor-(?P<slot>\d+) \((?P<inc>actor-\d+\.\w+), pid (?P<pid>\d+)\) runs on Ray node "
    r"(?P<node>[0-9a-f]+) at (?P<raylet>\S+) \((?P<kind>head|worker) node\)"
)


def test_actors_run_on_the_second_node(
    ray_two_nodes: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both actors run on the node with ``actor_node`` (not the head); the learner trains on
    their chunks; the run log says where each one ran."""
    monkeypatch.setenv("RAY_AUTH_MODE", "token")  # the learner joins the cluster with its token
    run_dir = tmp_path / "run"
    updates = 3
    res = run_process(
        "train", "--env", "Hopper-v5", "--surrogate", "truly-ppo", "--mode", "sync",
        "--actors", "2", "--steps-per-env", "256", "--total-steps", str(updates * 512),
        "--minibatches", "4", "--epochs", "2", "--hidden", "32,32",
        "--ray-address", ray_two_nodes["gcs"],
        "--actor-resources", json.dumps({SECOND_NODE_RESOURCE: 1}),
        "--actor-placement", "spread",
        "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--metrics-port", "0",
        "--no-progress", "--run-dir", str(run_dir), "--run-id", "multinode",
        cwd=tmp_path, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-4000:]
    placed = [m.groupdict() for m in PLACED.finditer(res.stderr)]
    assert sorted(int(p["slot"]) for p in placed) == [0, 1], res.stderr[-4000:]
    # both nodes share this machine's address: their raylets' ports tell them apart
    second = ray_two_nodes["worker"].ports["node-manager-port"]
    head = ray_two_nodes["head"].ports["node-manager-port"]
    for p in placed:
        port = int(p["raylet"].rpartition(":")[2])
        assert (port, p["kind"]) == (second, "worker"), (p, "head raylet port", head)
        # the incarnation that ran there is the one whose chunks the learner received
        assert f"incarnation {p['inc']} reports" in res.stderr
    assert len({p["node"] for p in placed}) == 1
    recs = [json.loads(x) for x in (run_dir / "updates.jsonl").read_text().splitlines()]
    assert [r["update"] for r in recs] == list(range(1, updates + 1))
    assert [r["chunks"] for r in recs] == [2] * updates  # sync: one chunk of each actor
    assert all(r["actors_left_out"] == 0 and r["actor_restarts"] == 0 for r in recs)
    assert recs[-1]["env_steps"] == updates * 512
