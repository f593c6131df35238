"""The data that crosses from actors to the learner: one fixed-length trajectory chunk.

A chunk is T steps of V environments stepped in lock-step by one actor under one policy
version. Arrays are time-major ``[T, V, ...]``. Everything the learner needs to compute GAE
(with bootstrapping on truncation, not on termination) and the ratio against the behaviour
policy travels in the chunk, so the learner never needs the actor's state.

This module is pure data: no Ray, no Zenoh, no msgpack (``trulyppo.wire`` owns the encoding).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class WeightsMessage:
    """A policy snapshot the learner broadcasts to actors."""

    run_id: str
    policy_version: int
    #: parameter name -> array (the policy's ``state_dict`` as numpy, float32 or float64)
    state: dict[str, np.ndarray]
    #: observation normaliser state (``trulyppo.normalize.RunningMeanStd.state()``)
    obs_norm: dict[str, np.ndarray]
    surrogate: str
    surrogate_params: dict[str, float]
    #: sync mode: actors collect exactly one chunk per version; async: they never wait
    mode: str = "sync"


@dataclass(frozen=True)
class Chunk:
    """T steps x V envs of experience produced under one policy version."""

    run_id: str
    actor_id: str
    #: per-actor sequence number, 0, 1, 2, ... (a restarted actor starts a new ``actor_id`` epoch)
    seq: int
    #: version of the weights that produced every action of this chunk
    policy_version: int
    #: global env index of each of the V envs (env i is seeded ``seed + i``)
    env_ids: np.ndarray  # [V] int64
    #: raw (unnormalised) observation before each step
    obs: np.ndarray  # [T, V, obs_dim] float64 (float32 allowed)
    #: sampled actions, before any clipping to the action space
    actions: np.ndarray  # [T, V, act_dim] float32/float64, or [T, V] int64 for Discrete
    #: behaviour log-probability of each action
    logp: np.ndarray  # [T, V] float
    #: behaviour distribution parameters: Gaussian [mean, log_std] (2*act_dim), categorical logits
    dist_params: np.ndarray  # [T, V, P] float
    #: behaviour value estimate V(s_t)
    values: np.ndarray  # [T, V] float
    #: raw environment rewards
    rewards: np.ndarray  # [T, V] float64
    terminated: np.ndarray  # [T, V] bool
    truncated: np.ndarray  # [T, V] bool
    #: flat index t*V + v of each truncated step, its raw final observation, and V(final obs)
    final_index: np.ndarray  # [K] int64
    final_obs: np.ndarray  # [K, obs_dim]
    final_values: np.ndarray  # [K] float
    #: raw observation after the last step and its value, to bootstrap the chunk's tail
    bootstrap_obs: np.ndarray  # [V, obs_dim]
    bootstrap_values: np.ndarray  # [V] float
    #: episodes that finished inside this chunk: return, length, and the step t at which it ended
    episode_returns: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [E] float64
    episode_lengths: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [E]
    episode_end_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [E]
    #: per-sample validity: False for the samples of an episode the env broke inside this chunk
    #: (an exception, NaN/Inf, a MuJoCo instability); they never reach a batch. The default
    #: (a 0-d True) means every sample is valid and becomes a ``[T, V]`` array.
    valid: np.ndarray = field(default_factory=lambda: np.array(True))  # [T, V] bool
    #: env errors met while collecting this chunk, by reason (``trulyppo.wire.ENV_ERROR_REASONS``)
    env_errors: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if np.ndim(self.valid) == 0:
            object.__setattr__(
                self, "valid", np.full(np.shape(self.rewards)[:2], bool(self.valid), bool)
            )

    @property
    def num_steps(self) -> int:
        """T, the chunk length in steps per env."""
        return int(self.rewards.shape[0])

    @property
    def num_envs(self) -> int:
        """V, the number of envs the actor stepped in lock-step."""
        return int(self.rewards.shape[1])

    @property
    def env_steps(self) -> int:
        """T * V, the env steps this chunk accounts for (valid or not)."""
        return self.num_steps * self.num_envs

    @property
    def num_valid(self) -> int:
        """Samples that may be trained on."""
        return int(np.count_nonzero(self.valid))
