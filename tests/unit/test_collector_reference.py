"""``Collector.collect`` against a manual gymnasium replay of the same env, seeds and policy:
Pendulum-v1 (time limit 200) for 256 steps, so the chunk holds a truncation at t = 199, its
final observation and V(final observation), the finished episode's return, the log-probability
of the raw (unclipped) Gaussian sample, the clipped action sent to the env, and the chunk-end
bootstrap."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch

from trulyppo.normalize import normalize_obs
from trulyppo.policy import ActorCritic, NumpyPolicy, PolicySpec
from trulyppo.rollout import Collector

SEED, T = 4, 256


def test_collector_equals_a_manual_replay() -> None:
    spec = PolicySpec(3, "box", 1, (16, 16), init_log_std=0.5)  # std e^0.5: many clipped
    state = ActorCritic(spec, seed=2, dtype=torch.float64).numpy_state()
    col = Collector("Pendulum-v1", [0], SEED, spec, T, "ref", "inproc-0")
    col.set_weights(5, state, {})
    chunk = col.collect()
    col.close()

    policy = NumpyPolicy(spec, state)
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng([SEED, 0])
    obs, _ = env.reset(seed=SEED + 0)
    std = math.exp(0.5)
    ret, sent = 0.0, []
    logp, final_t, final_obs, returns = [], [], [], []
    for t in range(T):
        x = np.asarray(obs, np.float64)
        out, value = policy.forward(x[None])
        mean = out[0, 0]
        z = rng.standard_normal(1, dtype=np.float64)[0]
        a = mean + std * z
        logp.append(-0.5 * z * z - 0.5 - 0.5 * math.log(2 * math.pi))  # log N(a; mean, e^0.5)
        assert chunk.values[t, 0] == value[0]
        assert chunk.obs[t, 0].tolist() == x.tolist()
        sent.append(min(max(a, -2.0), 2.0))
        assert chunk.actions[t, 0, 0] == a  # the raw sample is what the chunk keeps
        obs, r, term, trunc, _ = env.step(np.array([sent[-1]]))
        ret += float(r)
        assert chunk.rewards[t, 0] == r
        assert not term
        if trunc:
            final_t.append(t)
            final_obs.append(np.asarray(obs, np.float64))
            returns.append(ret)
            ret = 0.0
            obs, _ = env.reset()
    env.close()
    np.testing.assert_allclose(chunk.logp[:, 0], logp, rtol=0, atol=1e-12)
    assert np.flatnonzero(chunk.truncated[:, 0]).tolist() == final_t == [199]
    assert not chunk.terminated.any()
    np.testing.assert_array_equal(chunk.final_index, [199])
    np.testing.assert_array_equal(chunk.final_obs, np.stack(final_obs))
    np.testing.assert_array_equal(chunk.final_values, policy.value(np.stack(final_obs)))
    np.testing.assert_allclose(chunk.episode_returns, returns, rtol=1e-12)
    np.testing.assert_array_equal(chunk.episode_lengths, [200])
    np.testing.assert_array_equal(chunk.episode_end_t, [199])
    np.testing.assert_array_equal(chunk.bootstrap_obs[0], np.asarray(obs, np.float64))
    np.testing.assert_array_equal(chunk.bootstrap_values, policy.value(np.asarray(obs)[None]))
    assert chunk.policy_version == 5
    assert chunk.valid.all()
    # some samples really were outside the bounds (the clip mattered)
    assert np.abs(chunk.actions).max() > 2.0


def test_two_envs_normalised_across_chunks_equal_a_batched_replay() -> None:
    """Two envs in one forward, observation normalisation on, an episode spanning two chunks:
    raw observations stored, normalised ones fed to the policy, the return summed across the
    chunk boundary, and chunk k's bootstrap observation is chunk k + 1's first."""
    spec = PolicySpec(3, "box", 1, (16, 16), init_log_std=0.0)
    state = ActorCritic(spec, seed=3, dtype=torch.float32).numpy_state()
    norm = {"mean": np.array([0.3, -0.2, 0.5]), "var": np.array([0.5, 2.0, 9.0])}
    T2 = 150  # the time limit (200) falls inside the second chunk
    col = Collector("Pendulum-v1", [0, 1], SEED, spec, T2, "ref", "inproc-0")
    col.set_weights(1, state, norm)
    chunks = [col.collect(), col.collect()]
    col.close()

    policy = NumpyPolicy(spec, state)
    envs = [gym.make("Pendulum-v1") for _ in range(2)]
    rngs = [np.random.default_rng([SEED, i]) for i in range(2)]
    obs = np.stack([np.asarray(e.reset(seed=SEED + i)[0], np.float64) for i, e in enumerate(envs)])
    ret = [0.0, 0.0]
    returns: list[float] = []
    for c in chunks:
        assert c.obs.shape == (T2, 2, 3)
        for t in range(T2):
            assert c.obs[t].tolist() == obs.tolist()
            x = normalize_obs(obs, norm)
            actions, logp, mean, values = policy.act_box(x, rngs)
            np.testing.assert_array_equal(c.actions[t], actions)
            np.testing.assert_array_equal(c.logp[t], logp)
            np.testing.assert_array_equal(c.dist_params[t, :, :1], mean)
            np.testing.assert_array_equal(c.values[t], values)
            nxt = np.empty_like(obs)
            for i, env in enumerate(envs):
                # the bounds are float64, so the env gets the float64 of the float32 sample
                o, r, _, trunc, _ = env.step(np.clip(actions[i].astype(np.float64), -2.0, 2.0))
                assert c.rewards[t, i] == r
                ret[i] += float(r)
                if trunc:
                    returns.append(ret[i])
                    ret[i] = 0.0
                    o, _ = env.reset()
                nxt[i] = o
            obs = nxt
        np.testing.assert_array_equal(c.bootstrap_obs, obs)
        np.testing.assert_array_equal(c.bootstrap_values, policy.value(normalize_obs(obs, norm)))
    for env in envs:
        env.close()
    assert chunks[0].episode_returns.size == 0
    assert chunks[1].episode_returns.tolist() == returns  # summed in the same order: exact
    np.testing.assert_array_equal(chunks[1].episode_lengths, [200, 200])
    np.testing.assert_array_equal(chunks[1].episode_end_t, [49, 49])
