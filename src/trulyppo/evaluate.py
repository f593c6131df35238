"""Deterministic (mean-action) evaluation of a saved policy with its saved normaliser."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trulyppo import checkpoint
from trulyppo.envs import make_env, probe_env
from trulyppo.normalize import normalize_obs
from trulyppo.policy import NumpyPolicy, PolicySpec


@dataclass(frozen=True)
class EvalResult:
    env_id: str
    policy_version: int
    returns: list[float]

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))


def load_policy(run_dir: Path) -> tuple[NumpyPolicy, dict[str, np.ndarray] | None, dict, int]:
    """(policy, normaliser state or None, config, policy version) from the latest checkpoint."""
    _, st = checkpoint.load_latest(run_dir)
    cfg = st["config"]
    info = probe_env(cfg["env_id"])
    spec = PolicySpec(
        info.obs_dim,
        info.action_kind,
        info.act_dim,
        tuple(cfg["hidden"]),
        float(cfg["init_log_std"]),
    )
    version = int(st["policy_version"])
    norm = st["norm_history"][str(version)] if cfg["normalize_obs"] else None
    return NumpyPolicy(spec, st["weights"]), norm, cfg, version


def evaluate(run_dir: Path, episodes: int, seed: int) -> EvalResult:
    policy, norm, cfg, version = load_policy(run_dir)
    env = make_env(cfg["env_id"])
    info = probe_env(cfg["env_id"])
    rngs = [np.random.default_rng(seed)]
    returns = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, done = 0.0, False
            while not done:
                x = np.asarray(obs, np.float64).reshape(1, -1)
                if norm is not None:
                    x = normalize_obs(x, norm)
                a = policy.sample(x, rngs, deterministic=True)[0][0]
                if policy.spec.is_box:
                    a = np.clip(a, info.action_low, info.action_high)
                obs, r, term, trunc, _ = env.step(a)
                total += float(r)
                done = bool(term or trunc)
            returns.append(total)
    finally:
        env.close()
    return EvalResult(cfg["env_id"], version, returns)
