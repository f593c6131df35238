"""Shared pieces of the reliability tests: small configs, a batch recorder, metric reads."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trulyppo.chunk import Chunk
from trulyppo.config import build_config
from trulyppo_actor.actor import RolloutActor
from trulyppo_learner.distributed import DistributedRuntime
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.runtime_options import RuntimeOptions

#: the update statistics every record must carry as finite numbers
FINITE_KEYS = (
    "ratio_max",
    "ratio_min",
    "ratio_mean",
    "kl_max",
    "kl_mean",
    "entropy",
    "policy_loss",
    "value_loss",
    "grad_norm",
)


def small_cfg(**kw: Any) -> Any:
    """Hopper-v5, 2 actors x 1 env x 256 steps: an update is ~0.3 s of learner work."""
    base: dict[str, Any] = {
        "env_id": "Hopper-v5",
        "surrogate": "truly-ppo",
        "seed": 5,
        "actors": 2,
        "envs_per_actor": 1,
        "steps_per_env": 256,
        "minibatches": 4,
        "epochs": 2,
        "hidden": (32, 32),
        "checkpoint_every": 0,
    }
    base.update(kw)
    return build_config(base, discrete=False)


def records(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run_dir / "updates.jsonl").read_text().splitlines()]


def assert_finite_records(recs: list[dict[str, Any]]) -> None:
    for r in recs:
        if r.get("skipped"):
            continue
        for k in FINITE_KEYS:
            v = r[k]
            assert v is not None, (r["update"], k)
            assert math.isfinite(v), (r["update"], k, v)


@dataclass(frozen=True)
class ChunkInfo:
    """What a test needs to know about a chunk that reached a batch."""

    update: int
    actor_id: str
    seq: int
    policy_version: int
    env_ids: tuple[int, ...]
    first_obs: Any
    episode_lengths: tuple[int, ...]
    episode_end_t: tuple[int, ...]
    num_valid: int
    env_steps: int


class Recorder:
    """Wraps a runtime and remembers every chunk of every batch (in the learner's thread)."""

    def __init__(self, runtime: Any) -> None:
        self.runtime = runtime
        self.batches: list[list[ChunkInfo]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.runtime, name)

    def start(self, weights: Any) -> None:
        self.runtime.start(weights)

    def publish(self, weights: Any) -> None:
        self.runtime.publish(weights)

    def close(self) -> None:
        self.runtime.close()

    def collect(self, version: int) -> list[Chunk]:
        chunks: list[Chunk] = self.runtime.collect(version)
        n = len(self.batches) + 1
        self.batches.append(
            [
                ChunkInfo(
                    n,
                    c.actor_id,
                    c.seq,
                    c.policy_version,
                    tuple(int(e) for e in c.env_ids),
                    c.obs[0].copy(),
                    tuple(int(x) for x in c.episode_lengths),
                    tuple(int(x) for x in c.episode_end_t),
                    c.num_valid,
                    c.env_steps,
                )
                for c in chunks
            ]
        )
        return chunks


def distributed(
    cfg: Any, run_id: str, metrics: LearnerMetrics | None = None, **opts: Any
) -> DistributedRuntime:
    from tests.conftest import free_port

    kw: dict[str, Any] = {
        "zenoh_listen": (f"tcp/127.0.0.1:{free_port()}",),
        "actor_timeout": 30.0,
        "restart_backoff": 0.5,
    }
    kw.update(opts)
    return DistributedRuntime(cfg, run_id, RolloutActor, RuntimeOptions(**kw), metrics)


def metric(m: LearnerMetrics, name: str, **labels: str) -> float:
    base = {"run_id": m.run_id, "surrogate": m.surrogate, "env_id": m.env_id}
    v = m.registry.get_sample_value(name, {**base, **labels})
    return math.nan if v is None else float(v)


def actor_pid(runtime: DistributedRuntime, index: int, timeout: float = 30.0) -> int:
    import ray

    return int(ray.get(runtime.slots[index].handle.ping.remote(), timeout=timeout))


def wait_for(cond: Callable[[], bool], timeout: float, period: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period)
    return cond()


class Sampler:
    """Samples ``fn()`` every ``period`` seconds in a daemon thread (e.g. a metric)."""

    def __init__(self, fn: Callable[[], Any], period: float = 0.1) -> None:
        self.fn = fn
        self.period = period
        self.samples: list[tuple[float, Any]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            with suppress(Exception):  # the runtime may be shutting down
                self.samples.append((time.monotonic(), self.fn()))

    def stop(self) -> list[tuple[float, Any]]:
        self._stop.set()
        self._t.join(timeout=5)
        return self.samples


@contextmanager
def stopped(pid: int) -> Iterator[None]:
    """SIGSTOP ``pid``; SIGCONT it on the way out whatever happens (if it still exists)."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        with suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)
