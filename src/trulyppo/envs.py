"""Gymnasium environment creation and the facts the networks need about an env."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from trulyppo.errors import UserError
from trulyppo.policy import BOX, DISCRETE


class EnvError(UserError, ValueError):
    """The environment id is unknown or its spaces are not supported."""


@dataclass(frozen=True)
class EnvInfo:
    """Observation and action space facts of an env id."""

    env_id: str
    obs_dim: int
    action_kind: str
    #: action dimensions (box) or number of actions (discrete)
    act_dim: int
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    max_episode_steps: int | None = None


def make_env(env_id: str):  # type: ignore[no-untyped-def]  # gymnasium.Env is untyped here
    """gymnasium.make with a one-line EnvError for unknown ids or missing dependencies."""
    import gymnasium as gym

    try:
        return gym.make(env_id)
    except gym.error.Error as e:
        raise EnvError(f"unknown or unavailable environment {env_id!r}: {e}") from None
    except ImportError as e:
        raise EnvError(f"environment {env_id!r} needs a missing dependency: {e}") from None


@lru_cache(maxsize=64)
def probe_env(env_id: str) -> EnvInfo:
    """Create the env once and read its spaces."""
    import gymnasium as gym

    env = make_env(env_id)
    try:
        obs_space, act_space = env.observation_space, env.action_space
        if not isinstance(obs_space, gym.spaces.Box):
            raise EnvError(
                f"{env_id}: observation space {obs_space} is not supported (a Box is required)"
            )
        obs_dim = int(np.prod(obs_space.shape))
        steps = env.spec.max_episode_steps if env.spec is not None else None
        if isinstance(act_space, gym.spaces.Box):
            if len(act_space.shape) != 1:
                raise EnvError(f"{env_id}: only 1-D Box action spaces are supported")
            return EnvInfo(
                env_id,
                obs_dim,
                BOX,
                int(act_space.shape[0]),
                tuple(float(x) for x in act_space.low),
                tuple(float(x) for x in act_space.high),
                steps,
            )
        if isinstance(act_space, gym.spaces.Discrete):
            return EnvInfo(env_id, obs_dim, DISCRETE, int(act_space.n), max_episode_steps=steps)
        raise EnvError(
            f"{env_id}: action space {act_space} is not supported (Box or Discrete required)"
        )
    finally:
        env.close()
