"""Atari chunks (issue 13): a real collector on a real ALE game produces uint8 frame chunks
whose episodes are whole games with their raw scores, and the wire carries them as uint8 with
their shape and refuses the variants a hostile or broken actor could send."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest

from trulyppo import pin_threads, wire
from trulyppo.chunk import Chunk
from trulyppo.envs import policy_spec_for, probe_env
from trulyppo.policy import ActorCritic, PolicySpec
from trulyppo.rollout import Collector

ENV = "ALE/Breakout-v5"
FRAMES = (4, 84, 84)
T, V = 200, 2


@cache
def _spec() -> PolicySpec:
    return policy_spec_for(probe_env(ENV), (64, 64), 0.0)


def _chunk_spec(**kw: object) -> wire.ChunkSpec:
    base: dict = {
        "run_id": "atari",
        "obs_dim": math.prod(FRAMES),
        "action_kind": wire.ACTION_DISCRETE,
        "n_actions": 4,
        "dist_param_dim": 4,
        "max_steps": 256,
        "max_envs": 8,
        "max_bytes": 16 << 20,
        "obs_shape": FRAMES,
        "game_episodes": True,
    }
    base.update(kw)
    return wire.ChunkSpec(**base)


@pytest.fixture(scope="module")
def chunks() -> list[Chunk]:
    """Two chunks of 2 envs x 200 steps of Breakout under a fresh CNN (random-like play: a
    game lasts ~150-250 steps, so games and lives end inside them)."""
    pin_threads()  # as an actor process: one torch thread
    spec = _spec()
    col = Collector(ENV, [0, 1], 11, spec, T, "atari", "actor-0", normalize=False)
    col.set_weights(0, ActorCritic(spec, seed=1).numpy_state(), {})
    try:
        return [col.collect(), col.collect()]
    finally:
        col.close()


def test_probe_and_spec_pick_the_cnn() -> None:
    info = probe_env(ENV)
    assert info.is_image
    assert info.obs_shape == FRAMES
    assert info.obs_dtype == "uint8"
    assert info.action_kind == "discrete"
    assert info.act_dim == 4
    assert _spec().is_cnn
    assert _spec().obs_shape == FRAMES
    assert not probe_env("CartPole-v1").is_image


def test_chunk_holds_uint8_frame_stacks(chunks: list[Chunk]) -> None:
    c = chunks[0]
    assert c.obs.dtype == np.uint8
    assert c.obs.shape == (T, V, *FRAMES)
    assert c.bootstrap_obs.dtype == np.uint8
    assert c.bootstrap_obs.shape == (V, *FRAMES)
    assert c.actions.dtype == np.int64
    assert c.dist_params.shape == (T, V, 4)
    # within an episode each stack shifts by one frame: the newest frame is last
    done = c.terminated | c.truncated
    for t in range(T - 1):
        for i in range(V):
            if not done[t, i]:
                np.testing.assert_array_equal(c.obs[t + 1, i, :3], c.obs[t, i, 1:])
    # the chunk continues where the previous one ended
    np.testing.assert_array_equal(chunks[1].obs[0], c.bootstrap_obs)
    assert c.obs.any(), "frames are all black"


def test_episodes_are_whole_games_with_raw_scores(chunks: list[Chunk]) -> None:
    """Episodic life terminates a step at every life lost, but an episode record comes only at
    game over (5 lives), with the game's raw score and its agent steps."""
    terms = sum(int(c.terminated.sum()) for c in chunks)
    games = sum(len(c.episode_returns) for c in chunks)
    assert games >= 1, "no game ended in 800 steps"
    assert terms >= 5 * games, (terms, games)  # every game lost 5 lives first
    for c in chunks:
        for r, n, t in zip(c.episode_returns, c.episode_lengths, c.episode_end_t, strict=True):
            assert c.terminated[t].any() or c.truncated[t].any()
            assert r >= 0
            assert float(r).is_integer()
            assert n >= 5
    # the training rewards are the clipped ones
    assert set(np.unique(np.concatenate([c.rewards.ravel() for c in chunks]))) <= {0.0, 1.0}


def test_frame_chunks_round_trip_on_the_wire(chunks: list[Chunk]) -> None:
    c = chunks[0]
    data = wire.encode_chunk(c)
    # uint8 frames: ~1 byte per pixel (float64 would be 8)
    assert len(data) < 1.01 * c.obs.nbytes + 64 * 1024
    assert len(data) <= _chunk_spec().encoded_size_bound()
    back = wire.decode_chunk(data, _chunk_spec())
    assert back.obs.dtype == np.uint8
    for f in dataclasses.fields(Chunk):
        a, b = getattr(c, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)


def _refused(chunk: Chunk, spec: wire.ChunkSpec, reason: str) -> None:
    with pytest.raises(wire.WireError) as e:
        wire.decode_chunk(wire.encode_chunk(chunk), spec)
    assert e.value.reason == reason, e.value


def test_the_wire_refuses_bad_frames(chunks: list[Chunk]) -> None:
    c = chunks[0]
    spec = _chunk_spec()
    big = _chunk_spec(max_bytes=64 << 20)  # room for the float copies: refused for their dtype
    # frames as floats (valid-looking values, 4-8x the bytes): not the image schema
    _refused(dataclasses.replace(c, obs=c.obs.astype(np.float32)), big, wire.R_DTYPE)
    _refused(
        dataclasses.replace(c, bootstrap_obs=c.bootstrap_obs.astype(np.float64)), spec, wire.R_DTYPE
    )
    # a cropped frame, a missing stack member, frames flattened
    _refused(dataclasses.replace(c, obs=np.ascontiguousarray(c.obs[..., :80])), spec, wire.R_SHAPE)
    _refused(dataclasses.replace(c, obs=np.ascontiguousarray(c.obs[:, :, :3])), spec, wire.R_SHAPE)
    _refused(dataclasses.replace(c, obs=c.obs.reshape(T, V, -1)), spec, wire.R_SHAPE)
    # uint8 observations to a run of vector observations
    vec = _chunk_spec(obs_shape=(), game_episodes=False)
    _refused(c, vec, wire.R_DTYPE)
    # bigger than the configured limit: refused before it is parsed
    with pytest.raises(wire.WireError) as e:
        wire.decode_chunk(wire.encode_chunk(c), _chunk_spec(max_bytes=c.obs.nbytes // 2))
    assert e.value.reason == wire.R_TOO_LARGE


def test_game_episode_records_may_be_fewer_than_dones_never_more(chunks: list[Chunk]) -> None:
    c = next(ch for ch in chunks if len(ch.episode_returns))
    spec = _chunk_spec()
    # a record at a step where nothing ended
    quiet = int(np.flatnonzero(~(c.terminated | c.truncated).any(axis=1))[0])
    extra = dataclasses.replace(
        c,
        episode_returns=np.append(c.episode_returns, 3.0),
        episode_lengths=np.append(c.episode_lengths, 10),
        episode_end_t=np.append(c.episode_end_t, quiet),
    )
    _refused(extra, spec, wire.R_EPISODE)
    # without the game rule (vector runs) a record per terminated step is required
    strict = dataclasses.replace(spec, game_episodes=False)
    _refused(c, strict, wire.R_EPISODE)
    none = dataclasses.replace(
        c,
        episode_returns=np.zeros(0),
        episode_lengths=np.zeros(0, np.int64),
        episode_end_t=np.zeros(0, np.int64),
    )
    assert len(wire.decode_chunk(wire.encode_chunk(none), spec).episode_returns) == 0


def test_image_spec_rules() -> None:
    with pytest.raises(ValueError, match="obs_shape"):
        _chunk_spec(obs_shape=(4, 84, 83))
    assert _chunk_spec().obs_item_shape == FRAMES
    assert _chunk_spec(obs_shape=()).obs_item_shape == (math.prod(FRAMES),)
    # the size bound counts frames at one byte per pixel
    small = _chunk_spec(max_steps=128, max_envs=4).encoded_size_bound()
    assert 2 * 128 * 4 * math.prod(FRAMES) < small < 3 * 128 * 4 * math.prod(FRAMES)


def test_a_layout_whose_chunks_cannot_travel_is_refused_at_start() -> None:
    """8 envs x 128 steps of frames is ~29 MB, over the 16 MiB default message limit: the
    learner says so before starting any actor (they would fail on every chunk)."""
    from trulyppo.config import build_config
    from trulyppo.errors import ConfigError
    from trulyppo_learner.endpoint import check_chunk_fits, chunk_spec

    ok = build_config({"env_id": ENV})  # the preset: 2 actors x 4 envs
    spec = chunk_spec(ok, "atari", 16 << 20)
    check_chunk_fits(ok, spec)
    # ~14.6 MB (a real one measured 14,586,532 bytes)
    assert 14e6 < spec.typical_size(ok.steps_per_env, ok.envs_per_actor) < 16 << 20
    big = build_config({"env_id": ENV, "actors": 1, "envs_per_actor": 8})
    with pytest.raises(ConfigError, match=r"~2\d\.\d MiB.*--max-message-mb"):
        check_chunk_fits(big, chunk_spec(big, "atari", 16 << 20))
    check_chunk_fits(big, chunk_spec(big, "atari", 32 << 20))
