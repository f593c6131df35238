"""The Atari preprocessing (trulyppo.atari) on real ALE games, with short random-action loops."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from trulyppo import atari
from trulyppo.atari import GAME_EPISODE, make_atari

# a random-action game of Breakout lasts ~200 agent steps, of SpaceInvaders ~500
MAX_STEPS = 3000


def _ale(env: gym.Env) -> Any:
    return env.unwrapped.ale  # type: ignore[attr-defined]


def _random_actions(env: gym.Env, seed: int) -> Any:
    rng = np.random.default_rng(seed)
    while True:
        yield int(rng.integers(env.action_space.n))  # type: ignore[attr-defined]


class RawRewards(gym.Wrapper):
    """Under the preprocessing: the game's own per-frame rewards since the last real reset."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.rewards: list[float] = []

    def reset(self, **kwargs: Any) -> Any:
        self.rewards = []
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.rewards.append(float(out[1]))
        return out


def _raw_env(game: str, training: bool, **ale_kwargs: Any) -> tuple[gym.Env, RawRewards]:
    import ale_py

    gym.register_envs(ale_py)
    raw = RawRewards(gym.make(f"ALE/{game}-v5", frameskip=1, **ale_kwargs))
    return atari._preprocess(raw, training), raw


@pytest.mark.parametrize(
    "env_id", ["ALE/Breakout-v5", "ALE/Pong-v5", "BreakoutNoFrameskip-v4", "PongNoFrameskip-v4"]
)
def test_is_atari_id_accepts_the_ale_ids(env_id: str) -> None:
    assert atari.is_atari_id(env_id)


@pytest.mark.parametrize(
    "env_id", ["Hopper-v5", "CartPole-v1", "Breakout-v4", "BreakoutDeterministic-v4", "ALE"]
)
def test_is_atari_id_rejects_the_others(env_id: str) -> None:
    assert not atari.is_atari_id(env_id)


def test_importing_the_module_does_not_load_the_ale() -> None:
    code = "import sys, trulyppo.atari; assert 'ale_py' not in sys.modules, 'ale_py loaded'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "ALE/NoSuchGame-v5"])
def test_make_atari_raises_gymnasium_errors(env_id: str) -> None:
    with pytest.raises(gym.error.Error):
        make_atari(env_id)


@pytest.mark.parametrize(
    ("env_id", "sticky"), [("ALE/Breakout-v5", 0.25), ("BreakoutNoFrameskip-v4", 0.0)]
)
@pytest.mark.parametrize("training", [True, False])
def test_spaces_and_the_underlying_ale_settings(env_id: str, sticky: float, training: bool) -> None:
    env = make_atari(env_id, training=training)
    shape = (atari.FRAME_STACK, atari.SCREEN_SIZE, atari.SCREEN_SIZE)
    assert env.observation_space.shape == shape
    assert env.observation_space.dtype == np.uint8
    obs, _ = env.reset(seed=0)
    assert obs.shape == shape
    assert obs.dtype == np.uint8
    obs, *_ = env.step(0)
    assert obs.shape == shape
    assert obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    # one frame per ALE step (the skipping is AtariPreprocessing's), v5 keeps its sticky actions
    assert env.unwrapped._frameskip == 1  # type: ignore[attr-defined]
    assert _ale(env).getFloat("repeat_action_probability") == pytest.approx(sticky)
    assert env.unwrapped.get_action_meanings() == ["NOOP", "FIRE", "RIGHT", "LEFT"]  # type: ignore[attr-defined]


def test_frame_stack_is_oldest_first_and_a_reset_fills_it() -> None:
    env = make_atari("ALE/Breakout-v5")
    obs, _ = env.reset(seed=3)
    assert all(np.array_equal(obs[0], obs[k]) for k in (1, 2, 3))
    resets, moving = 0, 0
    for action in _random_actions(env, 3):
        new, _, terminated, truncated, _ = env.step(action)
        assert np.array_equal(new[:3], obs[1:])
        moving += not np.array_equal(new[2], new[3])
        obs = new
        if terminated or truncated:
            obs, _ = env.reset()  # a life loss's pseudo-reset restarts the stack too
            assert all(np.array_equal(obs[0], obs[k]) for k in (1, 2, 3))
            resets += 1
            if resets == 2:
                break
    assert moving > 10  # the frames do change (ball, paddle): the checks above are not trivial


def test_episodic_life_ends_the_episode_at_each_life_lost_but_not_the_game() -> None:
    env = make_atari("ALE/Breakout-v5", training=True)
    ale = _ale(env)
    env.reset(seed=1)
    assert ale.lives() == 5
    life_losses, games, lives = 0, 0, 5
    for step, action in enumerate(_random_actions(env, 1)):
        assert step < MAX_STEPS, "two games did not end"
        _, reward, terminated, truncated, info = env.step(action)
        assert reward in (-1.0, 0.0, 1.0)  # clipped to its sign
        if not (terminated or truncated):
            assert GAME_EPISODE not in info
            assert ale.lives() == lives  # a life lost is always an episode end
            continue
        if ale.game_over():
            assert GAME_EPISODE in info
            assert life_losses == 4  # every life but the last ended an episode of its own
            assert ale.lives() == 0
            env.reset()
            assert ale.lives() == 5  # a real reset: a new game
            assert ale.getEpisodeFrameNumber() < 200  # no-ops and FIRE only
            games, life_losses, lives = games + 1, 0, 5
            if games == 2:
                break
        else:
            assert not truncated
            assert GAME_EPISODE not in info
            assert ale.lives() == lives - 1
            lives, life_losses = lives - 1, life_losses + 1
            frame = ale.getEpisodeFrameNumber()
            env.reset()
            assert ale.lives() == lives  # the same game goes on
            # NOOP, FIRE, action 2: three agent steps of the same game
            assert ale.getEpisodeFrameNumber() == frame + 3 * atari.FRAME_SKIP


def test_the_reported_score_is_the_raw_score_of_the_whole_game() -> None:
    # SpaceInvaders' invaders are worth 5 to 30 points: summing the clipped rewards is far off
    env, raw = _raw_env("SpaceInvaders", training=True)
    env.reset(seed=2)
    clipped, life_losses, steps = [], 0, 0
    for action in _random_actions(env, 2):
        assert steps < MAX_STEPS, "the game did not end"
        _, reward, terminated, truncated, info = env.step(action)
        clipped.append(float(reward))
        steps += 1
        if GAME_EPISODE in info:
            break
        if terminated or truncated:
            life_losses += 1
            env.reset()
    game = info[GAME_EPISODE]
    assert life_losses == 2  # three lives: the record covers all of them
    assert set(clipped) <= {-1.0, 0.0, 1.0}
    assert max(raw.rewards) > 1
    assert isinstance(game["r"], float)
    assert game["r"] == sum(raw.rewards)
    assert game["r"] > sum(clipped) + 10
    # every agent step plus the pseudo-reset steps (NOOP, FIRE, action 2 after each life lost)
    # and the fire steps of the first reset
    assert isinstance(game["l"], int)
    assert game["l"] == steps + 3 * life_losses + 2


def test_a_truncation_is_a_real_game_end() -> None:
    # a random-action game of Breakout lasts ~800 frames: it is cut short, with lives left
    env, _ = _raw_env("Breakout", training=True, max_num_frames_per_episode=300)
    ale = _ale(env)
    env.reset(seed=4)
    for step, action in enumerate(_random_actions(env, 4)):
        assert step < 300, "no truncation"
        _, _, terminated, truncated, info = env.step(action)
        if truncated:
            assert ale.lives() > 0  # truncated mid-game, not a game over
            assert GAME_EPISODE in info
            env.reset()
            assert ale.lives() == 5
            assert ale.getEpisodeFrameNumber() < 200
            break
        if terminated:
            assert GAME_EPISODE not in info
            env.reset()


def test_eval_mode_plays_whole_games_with_raw_rewards() -> None:
    env, raw = _raw_env("SpaceInvaders", training=False)
    ale = _ale(env)
    env.reset(seed=5)
    rewards, lives_seen = [], {ale.lives()}
    for step, action in enumerate(_random_actions(env, 5)):
        assert step < MAX_STEPS, "the game did not end"
        _, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        lives_seen.add(ale.lives())
        if terminated or truncated:
            break
        assert GAME_EPISODE not in info
    assert ale.game_over()  # the only episode end is the game's
    assert lives_seen == {3, 2, 1, 0}  # lives were lost without ending the episode
    assert max(rewards) > 1
    assert info[GAME_EPISODE]["r"] == sum(rewards) == sum(raw.rewards)
    assert info[GAME_EPISODE]["l"] == len(rewards) + 2  # the two fire steps of the reset


def test_eval_mode_has_no_life_loss_terminations_in_make_atari() -> None:
    env = make_atari("ALE/Breakout-v5", training=False)
    ale = _ale(env)
    env.reset(seed=6)
    for step, action in enumerate(_random_actions(env, 6)):
        assert step < MAX_STEPS, "the game did not end"
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert ale.game_over()
    assert ale.lives() == 0
    assert GAME_EPISODE in info


def _trajectory(seed: int, steps: int = 400) -> tuple[list[np.ndarray], list[float]]:
    env = make_atari("ALE/Breakout-v5", training=True)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for _, action in zip(range(steps), _random_actions(env, 0), strict=False):
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        rewards.append(float(reward))
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return observations, rewards


def test_a_seed_makes_the_game_deterministic() -> None:
    # the no-op count and the sticky actions (0.25 on v5) both come from the seed
    obs_a, rewards_a = _trajectory(seed=7)
    obs_b, rewards_b = _trajectory(seed=7)
    assert rewards_a == rewards_b
    assert len(obs_a) == len(obs_b)
    assert all(np.array_equal(a, b) for a, b in zip(obs_a, obs_b, strict=True))
    obs_c, _ = _trajectory(seed=8)
    assert len(obs_c) != len(obs_a) or not all(
        np.array_equal(a, c) for a, c in zip(obs_a, obs_c, strict=True)
    )
