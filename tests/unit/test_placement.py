"""Actor placement without Ray: which nodes of a ``ray.nodes()`` listing fit the actors'
--actor-resources, how many actors they hold, and the Ray options every actor is created with."""

from __future__ import annotations

import json
import logging
from typing import Any

import pytest

from trulyppo.config import build_config
from trulyppo_actor.actor import RolloutActor
from trulyppo_learner.distributed import (
    DistributedRuntime,
    Placement,
    actors_that_fit,
    fitting_nodes,
)
from trulyppo_learner.runtime_options import RuntimeOptions


def _node(node_id: str, alive: bool = True, **resources: float) -> dict[str, Any]:
    return {"NodeID": node_id, "Alive": alive, "Resources": resources}


NODES = [
    _node("head", CPU=1.0, **{"node:__internal_head__": 1.0}),
    _node("a", CPU=2.0, actor_node=2.0),
    _node("b", CPU=8.0, actor_node=1.0),
    _node("gone", alive=False, CPU=8.0, actor_node=8.0),
]


def test_only_alive_nodes_with_every_resource_fit() -> None:
    assert [n["NodeID"] for n in fitting_nodes(NODES, {"actor_node": 1})] == ["a", "b"]
    assert [n["NodeID"] for n in fitting_nodes(NODES, {"actor_node": 2})] == ["a"]
    assert fitting_nodes(NODES, {"actor_node": 1, "gpu_box": 1}) == []
    assert len(fitting_nodes(NODES, {})) == 3


def test_actors_that_fit_count_the_resource_and_the_cpus() -> None:
    # a: min(2 / 1, 2 CPUs / 1) = 2; b: min(1 / 1, 8 / 1) = 1
    assert actors_that_fit(NODES, {"actor_node": 1}, cpus=1.0) == 3
    # a: min(2 / 0.5, 2 / 1) = 2 (CPUs bound); b: min(1 / 0.5, 8) = 2
    assert actors_that_fit(NODES, {"actor_node": 0.5}, cpus=1.0) == 4
    assert actors_that_fit(NODES, {"actor_node": 0.5}, cpus=0.5) == 6
    assert actors_that_fit(NODES, {"elsewhere": 1}, cpus=1.0) == 0


def _runtime(actors: int = 2, **opts: Any) -> DistributedRuntime:
    cfg = build_config({"env_id": "Hopper-v5", "actors": actors}, discrete=False)
    return DistributedRuntime(cfg, "placement", RolloutActor, RuntimeOptions(**opts))


def test_the_default_options_are_unchanged() -> None:
    assert _runtime(actor_max_restarts=2)._actor_options(0.5) == {
        "num_cpus": 0.5,
        "max_restarts": 2,
        "max_concurrency": 2,
    }


def test_spread_asks_ray_for_its_spread_strategy() -> None:
    opts = _runtime(actor_placement="spread")._actor_options(1.0)
    assert opts["scheduling_strategy"] == "SPREAD"
    assert "resources" not in opts


def test_resources_reach_ray_and_a_shortfall_is_told_at_once(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import ray

    monkeypatch.setattr(ray, "nodes", lambda: NODES)
    rt = _runtime(actors=4, actor_resources=json.dumps({"actor_node": 1, "node:10.0.0.5": 0.01}))
    assert rt.opts.actor_resource_amounts == {"actor_node": 1, "node:10.0.0.5": 0.01}
    with caplog.at_level(logging.INFO, "trulyppo.learner"):
        opts = rt._actor_options(1.0)
    assert opts["resources"] == {"actor_node": 1, "node:10.0.0.5": 0.01}
    assert "only 0 of 4 actors fit on the 0 Ray node(s)" in caplog.text  # no node 10.0.0.5
    caplog.clear()
    with caplog.at_level(logging.INFO, "trulyppo.learner"):
        _runtime(actors=4, actor_resources='{"actor_node": 1}')._actor_options(1.0)
    assert "only 3 of 4 actors fit on the 2 Ray node(s)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, "trulyppo.learner"):
        _runtime(actors=3, actor_resources='{"actor_node": 1}')._actor_options(1.0)
    assert "2 Ray node(s) of 3 offer it" in caplog.text


def test_a_placement_reads_as_the_log_line_says() -> None:
    p = Placement("actor-0.ab12", 7, "f00d", "10.0.0.5", "10.0.0.5:4000", head=False)
    assert p.describe() == "Ray node f00d at 10.0.0.5:4000 (worker node)"
    assert Placement("actor-1.x", 8, "beef", "10.0.0.1", head=True).describe() == (
        "Ray node beef at 10.0.0.1 (head node)"
    )
