"""Deterministic evaluation: the paper's protocol (one greedy episode after every update).

The policy acts with its mean action (Gaussian) or its most likely action (categorical), the
observations are normalised with the normaliser state the evaluated policy version was shipped
with, and that state is never updated by an evaluation (so evaluating never changes training).
Every episode is reset with a seed derived from the run's seed and the update it follows, so a
run evaluates the same way however often it is resumed, and evaluation seeds never coincide
with the training envs' seeds (``seed + env index``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trulyppo import wire
from trulyppo.envs import make_env, policy_spec_for, probe_env
from trulyppo.normalize import CLIP, EPS
from trulyppo.policy import NumpyPolicy, PolicySpec, TorchPolicy, inference_policy
from trulyppo_learner import checkpoint

#: evaluation episode seeds start here (training envs use seed + env index, far below)
EVAL_SEED_BASE = 1_000_000_000


@dataclass(frozen=True)
class EvalResult:
    env_id: str
    policy_version: int
    returns: list[float]
    #: the episodes' MP4s (``trulyppo eval --video``), in episode order
    videos: tuple[Path, ...] = ()
    lengths: tuple[int, ...] = ()

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))


@dataclass(frozen=True)
class Episode:
    """One finished evaluation episode (undiscounted raw return)."""

    ret: float
    length: int


class PolicyEvaluator:
    """Runs deterministic episodes of given weights in one env it owns."""

    def __init__(
        self,
        env_id: str,
        spec: PolicySpec,
        clip_actions: bool = True,
        env: Any = None,
    ):
        """``env``: an env of ``env_id`` made by the caller (one that renders, for videos)."""
        self.spec = spec
        # an Atari game is evaluated whole with its raw score (no episodic life, no clipping)
        self.env = env if env is not None else make_env(env_id, training=False)
        info = probe_env(env_id)
        # the same action path as the run's actors (TrainConfig.clip_actions)
        box_clip = spec.is_box and clip_actions
        self.low = np.asarray(info.action_low) if box_clip else None
        self.high = np.asarray(info.action_high) if box_clip else None

    def run(
        self,
        state: Mapping[str, np.ndarray] | NumpyPolicy | TorchPolicy,
        obs_norm: Mapping[str, np.ndarray] | None,
        episodes: int,
        seed: int,
        on_frame: Callable[[int], None] | None = None,
    ) -> list[Episode]:
        """``episodes`` greedy episodes of the weights ``state``; episode k resets with
        ``seed + k``. ``obs_norm`` None or empty: the observations are used raw. ``on_frame(k)``
        is called after the reset and after every step of episode k (to render it)."""
        policy = (
            state
            if isinstance(state, NumpyPolicy | TorchPolicy)
            else inference_policy(self.spec, state)
        )
        if obs_norm:
            # normalize_obs's arithmetic with the sqrt hoisted (as the actors do)
            mean = np.asarray(obs_norm["mean"], np.float64)
            denom = np.sqrt(np.asarray(obs_norm["var"], np.float64) + EPS)
        out = []
        for k in range(episodes):
            obs, _ = self.env.reset(seed=seed + k)
            if on_frame is not None:
                on_frame(k)
            total, length, done = 0.0, 0, False
            while not done:
                x = np.asarray(obs) if self.spec.is_cnn else np.asarray(obs, np.float64).ravel()
                if obs_norm:
                    x = np.clip((x - mean) / denom, -CLIP, CLIP)
                a = policy.greedy(x)
                if self.low is not None and self.high is not None:
                    a = np.minimum(np.maximum(a, self.low), self.high)
                obs, r, term, trunc, _ = self.env.step(a)
                if on_frame is not None:
                    on_frame(k)
                total += float(r)
                length += 1
                done = bool(term or trunc)
            out.append(Episode(total, length))
        return out

    def close(self) -> None:
        self.env.close()


def eval_seed(run_seed: int, update: int, episodes: int) -> int:
    """First reset seed of the evaluation that follows update ``update``."""
    return EVAL_SEED_BASE + run_seed * 1_000_003 + update * episodes


def load_policy(
    run_dir: Path,
) -> tuple[NumpyPolicy | TorchPolicy, dict[str, np.ndarray] | None, dict, int]:
    """(policy, normaliser state or None, config, policy version) from the latest checkpoint."""
    _, st = checkpoint.load_latest(run_dir)
    cfg = st["config"]
    spec = policy_spec_for(
        probe_env(cfg["env_id"]), tuple(cfg["hidden"]), float(cfg["init_log_std"])
    )
    version = int(st["policy_version"])
    norm = st["norm_history"][str(version)] if cfg["normalize_obs"] else None
    return inference_policy(spec, st["weights"]), norm, cfg, version


def evaluate(run_dir: Path, episodes: int, seed: int, video_dir: Path | None = None) -> EvalResult:
    """``trulyppo eval``: greedy episodes of a run's latest checkpoint, seeds ``seed + k``;
    with ``video_dir`` each episode is also recorded there as an MP4 (the same episodes: the
    rendering does not touch the simulation)."""
    policy, norm, cfg, version = load_policy(run_dir)
    env_id = cfg["env_id"]
    clip = bool(cfg.get("clip_actions", True))
    if video_dir is None:
        ev = PolicyEvaluator(env_id, policy.spec, clip)
        try:
            eps = ev.run(policy, norm, episodes, seed)
        finally:
            ev.close()
        return EvalResult(env_id, version, [e.ret for e in eps], (), tuple(e.length for e in eps))
    from trulyppo_learner import video  # loads the renderer only when asked for

    env = video.make_render_env(env_id)
    ev = PolicyEvaluator(env_id, policy.spec, clip, env=env)
    fps = float(env.metadata.get("render_fps") or 30)
    # a file name, not a path: "ALE/Breakout-v5" -> "ALE_Breakout-v5"
    name = wire.id_part(env_id, max_len=200)
    videos = video.EpisodeVideos(video_dir, f"{name}-v{version}-seed{seed}", fps)
    grab = video.render_frame(env)
    try:
        eps = ev.run(policy, norm, episodes, seed, on_frame=lambda k: videos.frame(k, grab()))
    finally:
        paths = videos.close()
        ev.close()
    return EvalResult(
        env_id, version, [e.ret for e in eps], tuple(paths), tuple(e.length for e in eps)
    )
