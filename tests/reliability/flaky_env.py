"""A deliberately unstable Hopper for the reliability tests (importable by Ray workers).

``gymnasium.make("tests.reliability.flaky_env:FlakyHopper-v0")`` imports this module, which
registers the env. Now and then (probability ``p`` per step, drawn from the env's own seeded
generator, so a run is reproducible) a step fails in one of the ways a real simulator does:

* ``raise``: ``step`` raises ``RuntimeError``;
* ``nan_obs`` / ``inf_reward`` / ``huge_obs``: the step returns a NaN observation, an infinite
  reward, or a finite observation of 1e30;
* ``unstable``: the velocities are set to 1e30 before a real MuJoCo step, so MuJoCo itself
  reports the instability (``mjWARN_BADQVEL``) and silently resets the simulation.

``reset`` raises with probability ``p_reset``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

ENV_ID = "tests.reliability.flaky_env:FlakyHopper-v0"
FAILURES = ("raise", "nan_obs", "inf_reward", "huge_obs", "unstable")


class FlakyWrapper(gym.Wrapper):  # type: ignore[misc]
    def __init__(self, env: gym.Env, p: float = 0.004, p_reset: float = 0.02) -> None:
        super().__init__(env)
        self.p = p
        self.p_reset = p_reset
        self._rng = np.random.default_rng(0)

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 77])
        elif self._rng.random() < self.p_reset:
            raise RuntimeError("flaky reset")
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> Any:
        if self._rng.random() >= self.p:
            return self.env.step(action)
        kind = FAILURES[int(self._rng.integers(len(FAILURES)))]
        if kind == "raise":
            raise RuntimeError("flaky step")
        if kind == "unstable":
            self.env.unwrapped.data.qvel[:] = 1e30
            return self.env.step(action)
        obs, reward, term, trunc, info = self.env.step(action)
        if kind == "nan_obs":
            obs = np.full_like(obs, np.nan)
        elif kind == "inf_reward":
            reward = float("inf")
        else:
            obs = np.full_like(obs, 1e30)
        return obs, reward, term, trunc, info


def make_flaky(**kwargs: Any) -> gym.Env:
    from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

    return FlakyWrapper(HopperEnv(), **kwargs)


if "FlakyHopper-v0" not in gym.registry:
    gym.register(
        id="FlakyHopper-v0",
        entry_point="tests.reliability.flaky_env:make_flaky",
        max_episode_steps=1000,
    )
