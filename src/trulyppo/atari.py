"""The standard Atari preprocessing: OpenAI baselines' ``wrap_deepmind`` plus a 4-frame stack.

The wrappers, innermost first (the order of baselines' PPO, ``make_atari`` + ``Monitor`` +
``wrap_deepmind(frame_stack=True)``):

1. gymnasium's ``AtariPreprocessing``: up to 30 random no-ops at reset, the action repeated for 4
   frames with the observation the pixel-wise max of the last two (sprites that flicker), 84x84
   grayscale, uint8; a life loss is not terminal here.
2. :class:`GameEpisode`: the raw game score, ``info[GAME_EPISODE]`` at each real game end (the
   role of baselines' ``Monitor``, at the same place in the stack).
3. :class:`EpisodicLife` (training only): a life loss ends the episode for the learner.
4. :class:`FireReset`: games that wait for FIRE get it (then action 2) after every reset.
5. Reward clipped to its sign (training only).
6. ``FrameStackObservation(4)``: observations ``(4, 84, 84)`` uint8, channel-first, oldest
   frame first; a reset fills the stack with the reset frame.

Choices and deviations from the paper's setting:

- ``ALE/<Game>-v5`` ids are made with ``frameskip=1`` (the skipping is ours) and keep v5's
  other defaults: sticky actions (``repeat_action_probability=0.25``), the minimal action set and
  the 108000-frame (30 min) limit. The paper's baselines used ``<Game>NoFrameskip-v4``, without
  sticky actions; those ids are made as registered and reproduce that setting.
- ``training=False`` (evaluation) drops the two learner-only wrappers: episodes are whole games
  and rewards are the game's own. FIRE on reset stays (baselines' evaluation had it too).
- A ``reset(seed=...)`` always resets the game for real, even right after a life loss: a caller
  who passes a seed wants a reproducible game from its start.
"""

from __future__ import annotations

import re
from typing import Any, Final, SupportsFloat

import gymnasium as gym
import numpy as np

#: info key set on the step where a real game ends (game over or truncation, never at a life
#: loss): ``{"r": float raw score of the whole game, "l": int agent steps of the whole game}``
GAME_EPISODE: Final = "game_episode"
FRAME_STACK: Final = 4
SCREEN_SIZE: Final = 84
NOOP_MAX: Final = 30
FRAME_SKIP: Final = 4

_NO_FRAMESKIP_V4 = re.compile(r"[A-Za-z0-9]+NoFrameskip-v4")


def is_atari_id(env_id: str) -> bool:
    """True for ``ALE/<Game>-v5``-style ids (the ``ALE/`` namespace) and ``<Game>NoFrameskip-v4``.

    Pure string test: it must not import ale_py (the callers check every env id with it)."""
    return env_id.startswith("ALE/") or _NO_FRAMESKIP_V4.fullmatch(env_id) is not None


def make_atari(env_id: str, training: bool = True, render_mode: str | None = None) -> gym.Env:
    """The preprocessed Atari env of ``env_id`` (see the module docstring).

    ``training=True`` adds episodic life and reward clipping (what the learner sees);
    ``training=False`` is evaluation's version (whole games, raw rewards). Both report the raw
    game score in ``info[GAME_EPISODE]``. ``render_mode="rgb_array"``: ``render()`` returns the
    full colour screen (``trulyppo eval --video``). Unknown ids and missing ROMs raise
    gymnasium's errors (``gymnasium.error.Error``); so does an id that is not an Atari id."""
    if not is_atari_id(env_id):
        raise gym.error.Error(
            f"{env_id!r} is not an Atari id (ALE/<Game>-v5, <Game>NoFrameskip-v4)"
        )
    import ale_py  # lazily: loading the ALE costs time the non-Atari users should not pay

    gym.register_envs(ale_py)
    # v5 ids skip 4 frames themselves; AtariPreprocessing does the skipping (with its max-pool)
    kwargs: dict[str, Any] = {"frameskip": 1} if env_id.startswith("ALE/") else {}
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    return _preprocess(gym.make(env_id, **kwargs), training)


def _preprocess(env: gym.Env, training: bool) -> gym.Env:
    """The wrappers of the module docstring around an ALE env that does not skip frames."""
    env = gym.wrappers.AtariPreprocessing(
        env,
        noop_max=NOOP_MAX,
        frame_skip=FRAME_SKIP,
        screen_size=SCREEN_SIZE,
        grayscale_obs=True,
        terminal_on_life_loss=False,
        scale_obs=False,
    )
    env = GameEpisode(env)
    if training:
        env = EpisodicLife(env)
    if "FIRE" in env.unwrapped.get_action_meanings():  # type: ignore[attr-defined]
        env = FireReset(env)
    if training:
        # the scale of the scores differs by orders of magnitude between games; the sign keeps
        # one set of hyperparameters (and the value loss's scale) right for all of them
        env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(float(r))))
    return gym.wrappers.FrameStackObservation(env, FRAME_STACK, padding_type="reset")


class GameEpisode(gym.Wrapper):
    """Adds ``info[GAME_EPISODE] = {"r", "l"}`` on the step where the real game ends.

    It sits under the episodic-life wrapper, so it sees the game as the ALE plays it: "r" sums the
    raw (unclipped) rewards of all lives, "l" counts every agent step (of 4 frames) of the game,
    including the pseudo-reset NOOP step after a life loss and the FIRE/action-2 steps of the fire
    reset (they are steps the game took, as in baselines' ``Monitor``); the no-op starts inside
    ``AtariPreprocessing.reset`` are not counted. Only a real reset reaches this wrapper's
    ``reset``, so the counters cover exactly one game."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._score = 0.0
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self._score = 0.0
        self._steps = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._score += float(reward)
        self._steps += 1
        if terminated or truncated:
            info = {**info, GAME_EPISODE: {"r": self._score, "l": self._steps}}
        return obs, reward, terminated, truncated, info


class EpisodicLife(gym.Wrapper):
    """A life loss ends the episode for the learner; the game itself goes on (baselines' semantics).

    Losing a life is bad, but with the whole game as one episode the value target only sees that
    through the (small, delayed) loss of future score. Cutting the episode there stops the
    bootstrap at the life loss, the paper's (DQN's and baselines') setting. The step that loses a
    life (with lives left) returns ``terminated=True``; the ``reset()`` that follows does not reset
    the game but takes one NOOP step and returns its observation. A real reset happens only after
    a real game end (ALE game over or truncation) or when a seed or options are passed."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._lives = 0
        self._game_over = True

    def _ale_lives(self) -> int:
        return int(self.env.unwrapped.ale.lives())  # type: ignore[attr-defined]

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._game_over = terminated or truncated
        lives = self._ale_lives()
        if 0 < lives < self._lives:
            terminated = True
        self._lives = lives
        return obs, reward, terminated, truncated, info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if self._game_over or seed is not None or options is not None:
            obs, info = self.env.reset(seed=seed, options=options)
        else:
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:  # the game ended during the NOOP: start a new one
                obs, info = self.env.reset()
        self._game_over = False
        self._lives = self._ale_lives()
        return obs, info


class FireReset(gym.Wrapper):
    """After each reset, press FIRE (action 1) then action 2, as baselines' ``FireResetEnv``.

    Games like Breakout wait for FIRE before the play starts; without it a fresh agent can stand
    still forever. The reset is redone if either step ends the (learner's) episode. A game that
    truly ended during these steps is thus never reported in ``info[GAME_EPISODE]`` (it cannot
    happen in practice: no game loses its last life within 8 frames of a (pseudo-)reset)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        meanings = env.unwrapped.get_action_meanings()  # type: ignore[attr-defined]
        if len(meanings) < 3 or meanings[1] != "FIRE":
            raise gym.error.Error(f"FIRE reset needs FIRE as action 1 of >= 3, got {meanings}")

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        for action in (1, 2):
            obs, _, terminated, truncated, step_info = self.env.step(action)
            info = {**info, **step_info}
            if terminated or truncated:
                obs, info = self.env.reset(seed=seed, options=options)
        info.pop(GAME_EPISODE, None)  # a reset's info never reports a game
        return obs, info
