"""Broken episodes in-process (no Ray): what the collector discards never influences an update.

The collector runs a flaky Hopper (tests/reliability/flaky_env.py) often enough to break many
episodes; the learner's batch, advantages, reward scaling, normaliser and weights must be
exactly the same whatever the discarded samples contain.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from tests.reliability import _helpers as H
from tests.reliability.flaky_env import ENV_ID as FLAKY_ENV
from trulyppo import wire
from trulyppo.chunk import Chunk
from trulyppo.rollout import Collector
from trulyppo_learner.core import Learner, policy_spec


def _flaky_chunks(n: int, p: float = 0.03) -> tuple[Any, list[Chunk]]:
    import gymnasium as gym

    import tests.reliability.flaky_env  # noqa: F401  (registers the env)

    cfg = H.small_cfg(env_id=FLAKY_ENV, runtime="inprocess", steps_per_env=128, actors=1)
    learner = Learner(cfg, "mask")
    col = Collector(FLAKY_ENV, [0, 1], cfg.seed, policy_spec(cfg), 128, "mask", "inproc-0")
    for env in col.envs:  # break often
        inner = env
        while not hasattr(inner, "p"):
            inner = inner.env
        inner.p = p
    assert isinstance(col.envs[0], gym.Env)
    w = learner.weights_message()
    col.set_weights(w.policy_version, w.state, w.obs_norm)
    chunks = [col.collect() for _ in range(n)]
    col.close()
    return cfg, chunks


def _poison(c: Chunk, value: float) -> Chunk:
    """The same chunk with every discarded sample replaced by (finite) junk."""
    bad = ~c.valid

    def put(a: np.ndarray) -> np.ndarray:
        out = np.array(a, copy=True)
        out[bad] = value
        return out

    return dataclasses.replace(
        c,
        obs=put(c.obs),
        actions=put(c.actions),
        logp=put(c.logp),
        dist_params=put(c.dist_params),
        values=put(c.values),
        rewards=put(c.rewards),
    )


def test_collector_discards_broken_episodes_only() -> None:
    _cfg, chunks = _flaky_chunks(4)
    spec = wire.ChunkSpec(
        run_id="mask",
        obs_dim=11,
        action_kind="box",
        act_dim=3,
        dist_param_dim=6,
        max_steps=128,
        max_envs=2,
        max_bytes=1 << 22,
    )
    errors: dict[str, int] = {}
    for c in chunks:
        out = wire.decode_chunk(wire.encode_chunk(c), spec)  # the wire rules hold
        assert out.num_valid == c.num_valid
        done = c.terminated | c.truncated
        assert not (done & ~c.valid).any()
        for r, n in c.env_errors.items():
            errors[r] = errors.get(r, 0) + n
        for arr in (c.obs, c.rewards, c.values, c.logp):
            assert np.isfinite(arr).all()
    assert sum(errors.values()) >= 5, errors
    assert sum(c.num_valid for c in chunks) < sum(c.env_steps for c in chunks)


def test_discarded_samples_cannot_influence_an_update() -> None:
    cfg, chunks = _flaky_chunks(3)
    assert any(not c.valid.all() for c in chunks)
    results = []
    for value in (0.0, 1e5, -3.0):
        learner = Learner(cfg, "mask")
        batches = []
        for c in chunks:
            poisoned = _poison(c, value)
            batch, _ = learner.make_batch([poisoned])
            batches.append(batch)
            learner.train_on([poisoned])
        results.append((batches, learner.model.numpy_state(), learner.obs_rms.state()))
    (b0, w0, n0), *others = results
    for batches, weights, norm in others:
        for x, y in zip(b0, batches, strict=True):
            for f in dataclasses.fields(x):
                np.testing.assert_array_equal(getattr(x, f.name), getattr(y, f.name), f.name)
        for name in w0:
            np.testing.assert_array_equal(w0[name], weights[name], name)
        for name in n0:
            np.testing.assert_array_equal(n0[name], norm[name], name)
    batch, _ = Learner(cfg, "mask").make_batch(chunks[:1])
    assert len(batch) == chunks[0].num_valid


def test_a_new_incarnation_never_continues_the_old_ones_returns() -> None:
    """seq 0 means a fresh collector: the reward scaler forgets its envs' running returns (and
    GAE runs per chunk), so nothing of an old incarnation's episode reaches the new one's."""
    cfg = H.small_cfg(runtime="inprocess", steps_per_env=64, actors=1)
    learner = Learner(cfg, "inc")
    w = learner.weights_message()

    def collector(actor_id: str) -> Collector:
        c = Collector("Hopper-v5", [0, 1], cfg.seed, policy_spec(cfg), 64, "inc", actor_id)
        c.set_weights(w.policy_version, w.state, w.obs_norm)
        return c

    old = collector("actor-0.aaaaaa")
    for _ in range(3):
        learner.make_batch([old.collect()])
    assert any(v != 0.0 for v in learner.reward_scaler.returns.values())
    fresh = collector("actor-0.bbbbbb").collect()
    assert fresh.seq == 0
    twin = Learner(cfg, "inc")
    twin.reward_scaler.rms = learner.reward_scaler.rms.__class__(())
    twin.reward_scaler.rms.load_state(learner.reward_scaler.rms.state())
    twin.reward_scaler.returns.clear()  # what "forget" must amount to
    a, _ = learner.make_batch([fresh])
    b, _ = twin.make_batch([fresh])
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.adv, b.adv)
    old.close()


def test_an_all_invalid_batch_skips_the_step_but_advances_the_version() -> None:
    _, chunks = _flaky_chunks(1)
    c = chunks[0]
    none_valid = dataclasses.replace(
        c,
        terminated=np.zeros_like(c.terminated),
        truncated=np.zeros_like(c.truncated),
        final_index=np.zeros(0, np.int64),
        final_obs=np.zeros((0, c.obs.shape[2])),
        final_values=np.zeros(0),
        episode_returns=np.zeros(0),
        episode_lengths=np.zeros(0, np.int64),
        episode_end_t=np.zeros(0, np.int64),
        valid=np.zeros_like(c.valid),
    )
    cfg = H.small_cfg(env_id=FLAKY_ENV, runtime="inprocess", steps_per_env=128, actors=1)
    learner = Learner(cfg, "mask")
    before = learner.model.numpy_state()
    res = learner.train_on([none_valid])
    assert res.record["skipped"] is True
    assert res.record["samples"] == 0
    assert res.record["invalid_samples"] == none_valid.env_steps
    assert learner.version == 1
    for name, w in learner.model.numpy_state().items():
        np.testing.assert_array_equal(w, before[name])
