"""Gymnasium environment creation and the facts the networks need about an env."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from trulyppo.errors import UserError
from trulyppo.policy import BOX, DISCRETE, PolicySpec


class EnvError(UserError, ValueError):
    """The environment id is unknown or its spaces are not supported."""


@dataclass(frozen=True)
class EnvInfo:
    """Observation and action space facts of an env id."""

    env_id: str
    #: flattened observation size (prod of obs_shape)
    obs_dim: int
    action_kind: str
    #: action dimensions (box) or number of actions (discrete)
    act_dim: int
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    max_episode_steps: int | None = None
    #: the observation's shape as the env returns it ((obs_dim,) for vector observations)
    obs_shape: tuple[int, ...] = ()
    #: "uint8" for image observations (Atari frames), "float64" otherwise
    obs_dtype: str = "float64"

    @property
    def is_image(self) -> bool:
        """uint8 frames [C, H, W]: the CNN policy, uint8 on the wire, no obs normalisation."""
        return self.obs_dtype == "uint8" and len(self.obs_shape) == 3

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """``PolicySpec.obs_shape`` / ``ChunkSpec.obs_shape``: [C, H, W] of image frames, ()
        for vector observations."""
        return self.obs_shape if self.is_image else ()


def make_env(env_id: str, training: bool = True):  # type: ignore[no-untyped-def]  # untyped
    """gymnasium.make with a one-line EnvError for unknown ids or missing dependencies.

    ALE ids (``ALE/<Game>-v5``, ``<Game>NoFrameskip-v4``) get the standard Atari preprocessing
    (:mod:`trulyppo.atari`); ``training=False`` gives evaluation's version of it (full games,
    raw rewards)."""
    import gymnasium as gym

    from trulyppo.atari import is_atari_id

    try:
        if is_atari_id(env_id):
            from trulyppo.atari import make_atari

            return make_atari(env_id, training=training)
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
        obs_shape = tuple(int(n) for n in obs_space.shape)
        image = obs_space.dtype == np.uint8 and len(obs_shape) == 3
        if not image:
            obs_shape = (obs_dim,)  # vector observations are flattened
        obs_dtype = "uint8" if image else "float64"
        steps = env.spec.max_episode_steps if env.spec is not None else None
        if isinstance(act_space, gym.spaces.Box):
            if image:
                raise EnvError(f"{env_id}: image observations need a Discrete action space")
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
                obs_shape,
                obs_dtype,
            )
        if isinstance(act_space, gym.spaces.Discrete):
            return EnvInfo(
                env_id,
                obs_dim,
                DISCRETE,
                int(act_space.n),
                max_episode_steps=steps,
                obs_shape=obs_shape,
                obs_dtype=obs_dtype,
            )
        raise EnvError(
            f"{env_id}: action space {act_space} is not supported (Box or Discrete required)"
        )
    finally:
        env.close()


def policy_spec_for(info: EnvInfo, hidden: tuple[int, ...], init_log_std: float) -> PolicySpec:
    """The networks' shapes for this env: an MLP on vectors, the Nature CNN on image frames."""
    return PolicySpec(
        info.obs_dim,
        info.action_kind,
        info.act_dim,
        tuple(hidden),
        init_log_std,
        obs_shape=info.frame_shape,
    )
