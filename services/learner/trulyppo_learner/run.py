"""The training loop: collect -> update -> publish weights -> log, with run-dir outputs.

Where the chunks come from is a ``Runtime``: in-process collectors, or Ray actors over Zenoh.
Run-dir layout (``RUN_DIR``): ``config.yaml``, ``updates.jsonl`` (one JSON object per update),
``episodes.jsonl`` (``env_steps, return, length``), ``checkpoints/ckpt-XXXXXXXX.pt``.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any, Protocol

from trulyppo import checkpoint
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.metrics import LearnerMetrics
from trulyppo.rollout import Collector
from trulyppo_learner.core import Learner, policy_spec

log = logging.getLogger("trulyppo.learner")

UPDATES_FILE = "updates.jsonl"
EPISODES_FILE = "episodes.jsonl"
CONFIG_FILE = "config.yaml"


class Runtime(Protocol):
    """A source of chunks and a sink of weights."""

    def start(self, weights: WeightsMessage) -> None: ...
    def collect(self, version: int) -> list[Chunk]: ...
    def publish(self, weights: WeightsMessage) -> None: ...
    def close(self) -> None: ...


class InProcessRuntime:
    """Collectors in the learner's process, stepped one after the other (sync only).

    Each collector plays the part of one actor (same env indices and seeds), so an in-process run
    and a distributed sync run of one config produce the same chunks.
    """

    def __init__(self, cfg: TrainConfig, run_id: str):
        spec = policy_spec(cfg)
        V = cfg.envs_per_actor
        self.collectors = [
            Collector(
                cfg.env_id,
                range(a * V, (a + 1) * V),
                cfg.seed,
                spec,
                cfg.steps_per_env,
                run_id,
                f"inproc-{a}",
                normalize=cfg.normalize_obs,
            )
            for a in range(cfg.actors)
        ]

    def start(self, weights: WeightsMessage) -> None:
        self.publish(weights)

    def publish(self, weights: WeightsMessage) -> None:
        for c in self.collectors:
            c.set_weights(weights.policy_version, weights.state, weights.obs_norm)

    def collect(self, version: int) -> list[Chunk]:
        return [c.collect() for c in self.collectors]

    def close(self) -> None:
        for c in self.collectors:
            c.close()


def _clean(v: Any) -> Any:
    """JSON has no NaN/Inf: write null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class RunLog:
    """Appends to updates.jsonl and episodes.jsonl, flushed per update (a crash loses nothing)."""

    def __init__(self, run_dir: Path, append: bool = False):
        mode = "a" if append else "w"
        self.updates: IO[str] = open(run_dir / UPDATES_FILE, mode)  # noqa: SIM115
        self.episodes: IO[str] = open(run_dir / EPISODES_FILE, mode)  # noqa: SIM115

    def write(self, rec: dict[str, Any], episodes: Sequence[tuple[int, float, int]]) -> None:
        for steps, ret, length in episodes:
            self.episodes.write(
                json.dumps({"env_steps": steps, "return": ret, "length": length}) + "\n"
            )
        self.episodes.flush()
        self.updates.write(json.dumps({k: _clean(v) for k, v in rec.items()}) + "\n")
        self.updates.flush()

    def close(self) -> None:
        self.updates.close()
        self.episodes.close()


class Progress:
    """A one-line progress bar on a terminal; plain log lines (every ~10 s) otherwise."""

    def __init__(self, total: int, stream: IO[str] | None = None, enabled: bool = True):
        self.total = total
        self.stream = stream or sys.stderr
        self.tty = enabled and self.stream.isatty()
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.last_log = -math.inf

    def update(self, steps: int, sps: float, ret: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        left = max(self.total - steps, 0)
        eta = left / sps if sps > 0 else math.inf
        ret_s = f"{ret:9.1f}" if math.isfinite(ret) else "      n/a"
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "--:--:--"
        if self.tty:
            frac = min(steps / self.total, 1.0)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(
                f"\r[{bar}] {steps:>9}/{self.total} steps  {sps:7.0f} sps  "
                f"return {ret_s}  eta {eta_s}"
            )
            self.stream.flush()
        elif now - self.last_log >= 10.0 or steps >= self.total:
            self.last_log = now
            log.info(
                "steps %d/%d  sps %.0f  return %s  eta %s",
                steps,
                self.total,
                sps,
                ret_s.strip(),
                eta_s,
            )

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


Hook = Callable[[Learner, dict[str, Any]], None]


def train(
    cfg: TrainConfig,
    run_dir: Path,
    run_id: str,
    runtime: Runtime,
    *,
    resume: bool = False,
    progress: bool = True,
    on_update: Hook | None = None,
    metrics: LearnerMetrics | None = None,
) -> Learner:
    """Run until ``cfg.total_steps`` env steps; returns the learner (final state)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    learner = Learner(cfg, run_id)
    if resume:
        path, st = checkpoint.load_latest(run_dir)
        learner.load_state(st)
        _truncate_logs(run_dir, learner.updates)
        log.info(
            "resumed from %s at update %d (%d env steps)",
            path.name,
            learner.updates,
            learner.env_steps,
        )
    else:
        cfg.to_yaml(run_dir / CONFIG_FILE)
    runlog = RunLog(run_dir, append=resume)
    bar = Progress(cfg.total_steps, enabled=progress)
    t_start = time.perf_counter()
    runtime.start(learner.weights_message())
    t_prev = time.perf_counter()
    log.info(
        "training %s with %s: %d env steps, batch %d (%d envs x %d steps)",
        cfg.env_id,
        cfg.surrogate,
        cfg.total_steps,
        cfg.batch_size,
        cfg.num_envs,
        cfg.steps_per_env,
    )
    try:
        while learner.env_steps < cfg.total_steps:
            t0 = time.perf_counter()
            chunks = runtime.collect(learner.version)
            collect_seconds = time.perf_counter() - t0
            res = learner.train_on(chunks)
            rec, episodes = res.record, res.episodes
            runtime.publish(learner.weights_message())
            now = time.perf_counter()
            steps = sum(c.env_steps for c in chunks)
            rec["wall_time"] = now - t_start
            rec["sps"] = steps / max(now - t_prev, 1e-9)
            rec["collect_seconds"] = collect_seconds
            t_prev = now
            runlog.write(rec, episodes)
            if metrics is not None:
                metrics.add_env_steps(steps)
                metrics.observe_episodes([r for _, r, _ in episodes])
                metrics.observe_update(
                    rec,
                    res.stats.ratio,
                    res.stats.kl,
                    rec["update_seconds"],
                    collect_seconds,
                    res.lags,
                )
            if on_update is not None:
                on_update(learner, {**rec, "_stats": res.stats, "_episodes": episodes})
            if cfg.checkpoint_every and learner.updates % cfg.checkpoint_every == 0:
                checkpoint.save(run_dir, learner.updates, learner.state(), cfg.keep_checkpoints)
            bar.update(learner.env_steps, rec["sps"], rec["episode_return_mean"])
        checkpoint.save(run_dir, learner.updates, learner.state(), cfg.keep_checkpoints)
    finally:
        bar.close()
        runlog.close()
        runtime.close()
    return learner


def _truncate_logs(run_dir: Path, updates: int) -> None:
    """Drop log lines written after the checkpoint we resume from (no duplicate on resume)."""
    upath = run_dir / UPDATES_FILE
    kept: list[str] = []
    last_steps = 0
    if upath.exists():
        for line in upath.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break  # a torn last line from the crash
            if rec.get("update", 0) > updates:
                break
            kept.append(line)
            last_steps = int(rec.get("env_steps", 0))
        upath.write_text("".join(k + "\n" for k in kept))
    epath = run_dir / EPISODES_FILE
    if epath.exists():
        ek: list[str] = []
        for line in epath.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break
            if int(rec.get("env_steps", 0)) > last_steps:
                break
            ek.append(line)
        epath.write_text("".join(k + "\n" for k in ek))
