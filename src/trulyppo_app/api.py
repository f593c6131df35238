"""The Python API: train, resume, load and use policies from a notebook or a script.

``trulyppo train`` is a thin layer over :func:`train`; everything the command does (presets,
the run directory, the run key, metrics, a clean stop on SIGTERM/Ctrl-C) happens here::

    from trulyppo_app import config, train, load

    run = train(config("Hopper-v5", "truly-ppo", total_steps=4096, runtime="inprocess"))
    run.updates[-1]["kl_max"]           # the records of updates.jsonl, episodes, evals
    policy = run.policy()               # the latest checkpoint, with its observation normaliser
    action = policy.predict(obs)        # deterministic (the mean action), like `trulyppo eval`
    same = load(run.run_dir)            # any run directory, later or elsewhere
"""

from __future__ import annotations

import logging
import secrets
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from trulyppo import runkey
from trulyppo.config import TrainConfig, build_config
from trulyppo.errors import ConfigError, UserError
from trulyppo.normalize import normalize_obs
from trulyppo.policy import NumpyPolicy, TorchPolicy
from trulyppo.wire import ID_RULE, id_part, is_valid_id
from trulyppo_learner import checkpoint
from trulyppo_learner.evaluate import EvalResult, evaluate, load_policy
from trulyppo_learner.jsonl import read_records
from trulyppo_learner.run import (
    EPISODES_FILE,
    EVALS_FILE,
    UPDATES_FILE,
    InProcessRuntime,
    read_run_uuid,
)
from trulyppo_learner.run import train as _train_loop
from trulyppo_learner.runtime_options import RuntimeOptions

log = logging.getLogger("trulyppo")

#: called after every update with (update record, learner); the same hook the run loop offers
UpdateHook = Callable[[Any, Mapping[str, Any]], None]


def config(env_id: str = "Hopper-v5", surrogate: str = "truly-ppo", **settings: Any) -> TrainConfig:
    """A validated TrainConfig with the paper's preset for this env and surrogate, then
    ``settings`` on top (field names of TrainConfig; surrogate parameters as
    ``surrogate_params={"alpha": 20}``). ``TrainConfig(...)`` directly skips the presets."""
    return build_config({"env_id": env_id, "surrogate": surrogate, **settings})


def default_run_id(env_id: str, surrogate: str) -> str:
    """``<env>-<surrogate>-<yyyymmdd-hhmmss>-<4 hex>``, a valid run id (wire.ID_RULE)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{id_part(f'{env_id}-{surrogate}', 40) or 'run'}-{stamp}-{secrets.token_hex(2)}"


class MetricsServeError(UserError, OSError):
    """/metrics cannot be served where asked (the port is in use, the host is not local)."""


class Policy:
    """A trained policy as the actors and ``trulyppo eval`` run it: the observation normaliser
    it was shipped with (frozen), then the network; Box actions clipped to the action space
    when the run clipped them (TrainConfig.clip_actions)."""

    def __init__(
        self,
        net: NumpyPolicy | TorchPolicy,
        obs_norm: Mapping[str, np.ndarray] | None,
        version: int,
        action_low: np.ndarray | None = None,
        action_high: np.ndarray | None = None,
    ) -> None:
        self.net = net
        self.spec = net.spec
        self.version = version
        self._low, self._high = action_low, action_high
        self._obs_norm = (
            {k: np.asarray(obs_norm[k], np.float64) for k in ("mean", "var")} if obs_norm else None
        )

    @classmethod
    def from_run_dir(cls, run_dir: str | Path) -> Policy:
        """The latest checkpoint of a run directory."""
        from trulyppo.envs import probe_env

        net, norm, cfg, version = load_policy(Path(run_dir))
        low = high = None
        if net.spec.is_box and cfg.get("clip_actions", True):
            info = probe_env(cfg["env_id"])
            low, high = np.asarray(info.action_low), np.asarray(info.action_high)
        return cls(net, norm, version, low, high)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw observations -> what the network saw in training (``normalize_obs``)."""
        if self._obs_norm is None:
            return np.asarray(obs)
        return normalize_obs(np.asarray(obs, np.float64), self._obs_norm)

    def predict(
        self,
        obs: np.ndarray,
        deterministic: bool = True,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Actions for one observation ``[obs_dim]`` or a batch ``[n, obs_dim]`` (an Atari
        policy: one uint8 frame stack ``[C, H, W]`` as the env returns it, or ``[n, C, H, W]``).

        ``deterministic``: the Gaussian's mean / the most likely category (the paper's
        evaluation); otherwise a sample from the policy with ``rng`` (default: a fresh one).
        """
        item = self.spec.obs_shape or (self.spec.obs_dim,)
        x = np.asarray(obs) if self.spec.is_cnn else np.asarray(obs, np.float64)
        single = x.shape == item
        if not single and x.shape[1:] != item:
            dims = ", ".join(map(str, item))
            raise ConfigError(f"observations must be [{dims}] or [n, {dims}], got {x.shape}")
        if self.spec.is_cnn and x.dtype != np.uint8:
            raise ConfigError(f"frames must be uint8 pixels, got {x.dtype}")
        batch = self.normalize(x[None] if single else x)
        if deterministic:
            # row by row through greedy(): bit-identical to evaluation's actions (the batched
            # float32 matmul rounds differently from the 1-D path by ~1e-7)
            actions = np.asarray([self.net.greedy(row) for row in batch])
        else:
            gen = rng if rng is not None else np.random.default_rng()
            actions, _, _, _ = self.net.sample(batch, [gen] * len(batch))
        if self._low is not None and self._high is not None:
            actions = np.minimum(np.maximum(actions, self._low), self._high)
        return actions[0] if single else actions


@dataclass(frozen=True)
class RunSummary:
    """Where a training call left the run."""

    updates: int
    env_steps: int
    #: mean return of the last finished training episodes (the progress bar's figure)
    recent_return: float


@dataclass(frozen=True)
class Run:
    """A run directory and what it holds; the logs are read when asked for (a run that is
    still being written shows its records so far)."""

    #: absolute path of the run directory
    run_dir: Path
    run_id: str
    config: TrainConfig
    #: set by train()/resume(): the learner's counters when the call returned
    summary: RunSummary | None = None

    @property
    def updates(self) -> list[dict[str, Any]]:
        """updates.jsonl: one record per update (the diagnostics of docs/algorithm.md)."""
        return self._records(UPDATES_FILE)

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """episodes.jsonl: every finished training episode (env_steps, return, length)."""
        return self._records(EPISODES_FILE)

    @property
    def evals(self) -> list[dict[str, Any]]:
        """evals.jsonl: the deterministic evaluations (TrainConfig.eval_every)."""
        return self._records(EVALS_FILE)

    def _records(self, name: str) -> list[dict[str, Any]]:
        return read_records(self.run_dir / name, missing_ok=True)

    def policy(self) -> Policy:
        """The policy of the latest checkpoint."""
        return Policy.from_run_dir(self.run_dir)

    def evaluate(self, episodes: int = 10, seed: int = 10_000) -> EvalResult:
        """Greedy episodes of the latest checkpoint (``trulyppo eval``)."""
        if episodes <= 0:
            raise ConfigError("episodes must be > 0")
        return evaluate(self.run_dir, episodes, seed)


def load(run_dir: str | Path) -> Run:
    """A run directory written by :func:`train` (or ``trulyppo train``)."""
    run_dir = Path(run_dir).resolve()
    _, st = checkpoint.load_latest(run_dir, read_run_uuid(run_dir))
    return Run(run_dir, str(st["run_id"]), _config_of(st))


def _config_of(st: Mapping[str, Any]) -> TrainConfig:
    c = st["config"]
    return TrainConfig.from_mapping({**c, "hidden": tuple(c["hidden"])})


def train(
    cfg: TrainConfig,
    runtime: RuntimeOptions | None = None,
    *,
    run_dir: str | Path | None = None,
    run_id: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
    metrics_port: int = 0,
    metrics_host: str = "127.0.0.1",
    run_key: bytes | None = None,
    on_update: UpdateHook | None = None,
    tensorboard: str | Path | None = None,
) -> Run:
    """Train ``cfg`` to ``cfg.total_steps`` env steps; the finished run.

    ``cfg.runtime`` picks the runtime: ``"ray"`` (Ray actor processes, Zenoh; ``runtime``
    holds its transport and cluster settings, default: a private local Ray runtime and a
    loopback Zenoh peer) or ``"inprocess"`` (collectors in this process; same results as the
    sync distributed mode). ``run_dir`` defaults to ``runs/<run_id>``; a directory that already
    holds a run is refused unless ``overwrite``. ``metrics_port`` > 0 serves Prometheus
    /metrics on ``metrics_host`` while the run lasts; ``tensorboard`` also writes TensorBoard
    event files to that directory (the ``tensorboard`` extra). SIGTERM and Ctrl-C stop the run
    cleanly (``trulyppo_learner.run.StopRequested``, after the final checkpoint); :func:`resume`
    continues it.
    """
    run_id = run_id or default_run_id(cfg.env_id, cfg.surrogate)
    path = Path(run_dir) if run_dir is not None else Path("runs") / run_id
    return _run(cfg, run_id, path, runtime, False, overwrite, progress, metrics_port,
                metrics_host, run_key, on_update, tensorboard)  # fmt: skip


def resume(
    run_dir: str | Path,
    runtime: RuntimeOptions | None = None,
    *,
    progress: bool = False,
    metrics_port: int = 0,
    metrics_host: str = "127.0.0.1",
    run_key: bytes | None = None,
    on_update: UpdateHook | None = None,
    tensorboard: str | Path | None = None,
) -> Run:
    """Continue a stopped or killed run from its latest checkpoint, with its own config (and
    its run key, so standalone actors keep working)."""
    path = Path(run_dir)
    _, st = checkpoint.load_latest(path, read_run_uuid(path))
    return _run(_config_of(st), str(st["run_id"]), path, runtime, True, False, progress,
                metrics_port, metrics_host, run_key, on_update, tensorboard)  # fmt: skip


def _run(
    cfg: TrainConfig,
    run_id: str,
    run_dir: Path,
    options: RuntimeOptions | None,
    resuming: bool,
    overwrite: bool,
    progress: bool,
    metrics_port: int,
    metrics_host: str,
    run_key: bytes | None,
    on_update: UpdateHook | None,
    tensorboard: str | Path | None = None,
) -> Run:
    if not is_valid_id(run_id):
        raise ConfigError(f"run id {run_id!r} must be {ID_RULE}")
    if cfg.runtime == "inprocess" and cfg.mode != "sync":
        raise ConfigError("--mode async needs --runtime ray (in-process collection is sequential)")
    metrics = None
    if metrics_port:
        from trulyppo_learner.metrics import LearnerMetrics

        metrics = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
        try:
            port = metrics.serve(metrics_host, metrics_port)
        except OSError as e:  # the port is taken or the address is not this machine's
            raise MetricsServeError(str(e)) from e
        log.info("metrics on http://%s:%d/metrics", metrics_host, port)
    tb_dir = None if tensorboard is None else Path(tensorboard)
    try:
        rt = _runtime(cfg, run_id, run_dir, options, resuming, run_key, metrics)
        learner = _train_loop(cfg, run_dir, run_id, rt, resume=resuming, overwrite=overwrite,
                              progress=progress, on_update=on_update, metrics=metrics,
                              tensorboard=tb_dir)  # fmt: skip
    finally:
        if metrics is not None:
            metrics.close()
    summary = RunSummary(learner.updates, learner.env_steps, learner.recent_mean())
    # absolute: a notebook that changes directory still finds the run's files
    return Run(run_dir.resolve(), run_id, cfg, summary)


def _runtime(
    cfg: TrainConfig,
    run_id: str,
    run_dir: Path,
    options: RuntimeOptions | None,
    resuming: bool,
    run_key: bytes | None,
    metrics: Any,
) -> Any:
    if cfg.runtime == "inprocess":
        return InProcessRuntime(cfg, run_id, metrics)
    # the distributed runtime is imported only when used: Ray and Zenoh cost seconds to load
    from trulyppo_actor.actor import RolloutActor
    from trulyppo_learner.distributed import DistributedRuntime

    key_file = run_dir / runkey.KEY_FILE
    if run_key is None:
        # a resumed run keeps its key, so standalone actors started for it keep working
        run_key = (
            runkey.read_key_file(key_file) if resuming and key_file.exists() else runkey.new_key()
        )
    opts = replace(options or RuntimeOptions(), run_key=run_key, run_key_file=key_file)
    return DistributedRuntime(cfg, run_id, RolloutActor, opts, metrics)


__all__ = [
    "Policy",
    "Run",
    "RunSummary",
    "RuntimeOptions",
    "TrainConfig",
    "config",
    "load",
    "resume",
    "train",
]
