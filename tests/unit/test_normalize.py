"""trulyppo.normalize: running statistics, observation normalisation and reward scaling."""

from __future__ import annotations

import numpy as np
import pytest

from trulyppo.normalize import RewardScaler, RunningMeanStd, normalize_obs

INIT_COUNT = 1e-4


def pooled(data: np.ndarray, count0: float = INIT_COUNT) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean/var of ``data`` plus the initial pseudo-sample (mean 0, var 1, weight count0)."""
    n = data.shape[0]
    tot = count0 + n
    mean = data.sum(0) / tot
    m2 = count0 * (1.0 + mean**2) + ((data - mean) ** 2).sum(0)
    return mean, m2 / tot, tot


def test_running_mean_std_uneven_batches_equal_all_data() -> None:
    rng = np.random.default_rng(0)
    rms = RunningMeanStd((3,))
    seen = []
    for size in (1, 7, 100, 2, 513, 30):
        x = rng.normal(loc=[1.0, -2.0, 5.0], scale=[0.5, 3.0, 10.0], size=(size, 3))
        rms.update(x)
        seen.append(x)
        data = np.concatenate(seen)
        mean, var, count = pooled(data)
        np.testing.assert_allclose(rms.mean, mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rms.var, var, rtol=1e-10)
        assert rms.count == pytest.approx(count, rel=1e-15)
    # and, up to the epsilon pseudo-count, plain np.mean / np.var of everything seen
    data = np.concatenate(seen)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-5)
    assert rms.count == pytest.approx(data.shape[0] + INIT_COUNT, rel=1e-15)


def test_running_mean_std_batch_equals_one_by_one() -> None:
    x = np.random.default_rng(1).normal(size=(50, 2))
    a, b = RunningMeanStd((2,)), RunningMeanStd((2,))
    a.update(x)
    for row in x:
        b.update(row[None])
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12)
    np.testing.assert_allclose(a.var, b.var, rtol=1e-10)
    assert a.count == pytest.approx(b.count)


def test_running_mean_std_initial_state_and_empty_batch() -> None:
    rms = RunningMeanStd((2,))
    np.testing.assert_array_equal(rms.mean, [0.0, 0.0])
    np.testing.assert_array_equal(rms.var, [1.0, 1.0])
    assert rms.count == INIT_COUNT
    rms.update(np.zeros((0, 2)))
    assert rms.count == INIT_COUNT
    # the first batch dominates: one sample 4.0 -> mean ~ 4, var ~ 1e-4 * (1 + 16)
    s = RunningMeanStd(())
    s.update(np.array([4.0]))
    assert s.mean == pytest.approx(4.0 / (1 + INIT_COUNT))
    assert s.var == pytest.approx(pooled(np.array([4.0]))[1])


def test_running_mean_std_state_round_trip_and_validation() -> None:
    rng = np.random.default_rng(2)
    a = RunningMeanStd((3,))
    a.update(rng.normal(size=(20, 3)))
    st = a.state()
    b = RunningMeanStd((3,))
    b.load_state(st)
    st["mean"][:] = 99.0  # the state is a copy
    more = rng.normal(size=(11, 3))
    a.update(more)
    b.update(more)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.var, b.var)
    assert a.count == b.count
    good = a.state()
    with pytest.raises(ValueError, match="shape"):
        RunningMeanStd((4,)).load_state(good)
    with pytest.raises(ValueError, match="finite"):
        b.load_state({**good, "mean": np.array([np.nan, 0.0, 0.0])})
    with pytest.raises(ValueError, match="non-negative"):
        b.load_state({**good, "var": np.array([1.0, -1.0, 1.0])})


def test_normalize_obs_hand_values_and_clip() -> None:
    state = {"mean": np.array([1.0, -1.0, 0.0]), "var": np.array([4.0, 0.25, 1e-12])}
    obs = np.array([[3.0, -1.5, 0.0], [1.0, 100.0, -1.0]])
    out = normalize_obs(obs, state)
    s = np.sqrt(state["var"] + 1e-8)
    np.testing.assert_allclose(out[0], [2.0 / s[0], -0.5 / s[1], 0.0])
    assert out[1, 0] == 0.0
    assert out[1, 1] == 10.0  # 101 / 0.5 -> clipped
    assert out[1, 2] == -10.0  # -1 / 1e-4 -> clipped
    assert out.dtype == np.float64
    # batched == elementwise
    np.testing.assert_array_equal(normalize_obs(obs[1], state), out[1])
    # a custom clip
    np.testing.assert_array_equal(normalize_obs(obs, state, clip=1.0)[1], [0.0, 1.0, -1.0])
    # the input is not modified
    np.testing.assert_array_equal(obs[1], [1.0, 100.0, -1.0])


class HandScaler:
    """Independent reference: per-stream discounted return, reset at episode end, pooled var."""

    def __init__(self, gamma: float):
        self.gamma = gamma
        self.ret: dict[int, float] = {}
        self.seen: list[float] = []

    def scale(self, rewards, dones, env_ids):
        T, V = rewards.shape
        out = np.empty((T, V))
        for v, e in enumerate(env_ids):
            r = self.ret.get(int(e), 0.0)
            for t in range(T):
                r = self.gamma * r + float(rewards[t, v])
                self.seen.append(r)
                if dones[t, v]:
                    r = 0.0
            self.ret[int(e)] = r
        _, var, _ = pooled(np.array(self.seen))
        for t in range(T):
            for v in range(V):
                x = float(rewards[t, v]) / float(np.sqrt(var + 1e-8))
                out[t, v] = min(max(x, -10.0), 10.0)
        return out


def test_reward_scaler_matches_hand_loop_across_calls_and_streams() -> None:
    rng = np.random.default_rng(3)
    gamma = 0.97
    s, h = RewardScaler(gamma), HandScaler(gamma)
    # calls with different env sets and orders: the per-stream return must be carried by env id
    for ids in ([0, 1], [1, 0], [2], [0, 2, 1], [5, 0]):
        T, V = 9, len(ids)
        rew = rng.normal(1.0, 2.0, size=(T, V))
        dones = rng.random((T, V)) < 0.2
        got = s.scale(rew, dones, np.array(ids))
        ref = h.scale(rew, dones, ids)
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
        for e in ids:
            assert s.returns[e] == pytest.approx(h.ret[e], rel=1e-12, abs=1e-12)


def test_reward_scaler_resets_the_return_at_episode_end() -> None:
    s = RewardScaler(gamma=0.5)
    rew = np.array([[1.0], [1.0], [1.0], [1.0]])
    dones = np.array([[False], [True], [False], [False]])
    s.scale(rew, dones, np.array([0]))
    # returns seen: 1, 1.5 (done -> reset), 1, 1.5 ; carried: 1.5
    assert s.returns[0] == pytest.approx(1.5)
    seen = np.array([1.0, 1.5, 1.0, 1.5])
    _, var, _ = pooled(seen)
    assert s.rms.var == pytest.approx(var, rel=1e-12)
    # without the reset (the baselines bug) the seen returns would be 1, 1.5, 1.75, 1.875
    _, var_bug, _ = pooled(np.array([1.0, 1.5, 1.75, 1.875]))
    assert abs(s.rms.var - var_bug) > 1e-3
    # a done on the last step leaves 0 to carry
    s.scale(np.array([[2.0]]), np.array([[True]]), np.array([0]))
    assert s.returns[0] == 0.0


def test_reward_scaler_clips_at_ten() -> None:
    s = RewardScaler(gamma=0.99)
    T = 1000
    rew = np.zeros((T, 1))
    rew[10, 0], rew[20, 0] = 1.0, -1.0
    dones = np.ones((T, 1), bool)  # every step ends an episode: returns == rewards
    out = s.scale(rew, dones, np.array([0]))
    assert out[10, 0] == 10.0
    assert out[20, 0] == -10.0
    assert np.count_nonzero(out) == 2
    # custom clip
    s2 = RewardScaler(gamma=0.99, clip=3.0)
    assert s2.scale(rew, dones, np.array([0]))[10, 0] == 3.0


def test_reward_scaler_divides_by_sqrt_var_plus_eps() -> None:
    s = RewardScaler(gamma=0.0)  # returns == rewards
    rew = np.array([[2.0, -2.0]])
    out = s.scale(rew, np.zeros((1, 2), bool), np.array([0, 1]))
    _, var, _ = pooled(np.array([2.0, -2.0]))
    np.testing.assert_allclose(out[0], rew[0] / np.sqrt(var + 1e-8), rtol=1e-12)


def test_reward_scaler_state_round_trip_and_forget() -> None:
    rng = np.random.default_rng(4)
    a = RewardScaler(0.99)
    a.scale(rng.normal(size=(20, 3)), rng.random((20, 3)) < 0.1, np.array([4, 1, 7]))
    st = a.state()
    np.testing.assert_array_equal(st["env_ids"], [1, 4, 7])
    b = RewardScaler(0.99)
    b.load_state(st)
    assert dict(b.returns) == dict(a.returns)
    rew, dones = rng.normal(size=(15, 3)), rng.random((15, 3)) < 0.1
    np.testing.assert_array_equal(
        a.scale(rew, dones, np.array([7, 1, 4])), b.scale(rew, dones, np.array([7, 1, 4]))
    )
    assert a.rms.var == b.rms.var
    a.forget(4)
    assert 4 not in a.returns
    a.forget(12345)  # unknown ids are fine
    # a forgotten stream restarts from 0
    c = RewardScaler(0.5)
    c.scale(np.array([[1.0]]), np.array([[False]]), np.array([3]))
    c.forget(3)
    c.scale(np.array([[1.0]]), np.array([[False]]), np.array([3]))
    assert c.returns[3] == 1.0


def test_reward_scaler_without_reset_is_the_authors_baselines() -> None:
    """``reset_reward_return: false``: the running return carries over episode ends."""
    s = RewardScaler(gamma=0.5, reset=False)
    rew = np.array([[1.0], [1.0], [1.0], [1.0]])
    dones = np.array([[False], [True], [False], [False]])
    s.scale(rew, dones, np.array([0]))
    _, var_bug, _ = pooled(np.array([1.0, 1.5, 1.75, 1.875]))
    assert s.rms.var == pytest.approx(var_bug, rel=1e-12)
    assert s.returns[0] == pytest.approx(1.875)


def test_reward_scaler_streams_are_bounded_least_recent_first() -> None:
    s = RewardScaler(0.9, max_streams=3)
    for e in range(6):
        s.scale(np.ones((2, 1)), np.zeros((2, 1), bool), np.array([e]))
    assert list(s.returns) == [3, 4, 5]
    s.scale(np.ones((2, 1)), np.zeros((2, 1), bool), np.array([3]))  # seen again: most recent
    s.scale(np.ones((2, 1)), np.zeros((2, 1), bool), np.array([9]))
    assert list(s.returns) == [5, 3, 9]


def test_reward_scaler_without_update_moves_no_statistic() -> None:
    s = RewardScaler(0.99)
    s.scale(np.ones((4, 2)), np.zeros((4, 2), bool), np.array([0, 1]))
    var, count = s.rms.var, s.rms.count
    out = s.scale(np.full((4, 1), 1e6), np.zeros((4, 1), bool), np.array([99]), update=False)
    assert (s.rms.var, s.rms.count) == (var, count)
    np.testing.assert_allclose(out, np.clip(1e6 / np.sqrt(var + 1e-8), -10, 10))


def test_reward_scaler_valid_mask_hand_values() -> None:
    """``valid``: an invalid step adds nothing, is not seen and ends its stream's return; a
    stream whose first step is invalid drops the return carried from the previous chunk."""
    s = RewardScaler(gamma=0.5)
    s.returns[0] = 2.0  # carried into this chunk; env 0 breaks at once
    rew = np.array([[1.0, 2.0], [1.0, 4.0], [1.0, 8.0], [1.0, 2.0]])
    dones = np.array([[False, True], [False, False], [False, False], [False, False]])
    valid = np.array([[False, True], [True, False], [True, True], [True, True]])
    out = s.scale(rew, dones, np.array([0, 1]), valid=valid)
    # env 0: 0 (invalid, carried 2 dropped), 1, 1.5, 1.75 ; env 1: 2 (done), 0 (invalid), 8, 6
    assert (s.returns[0], s.returns[1]) == (1.75, 6.0)
    seen = np.array([2.0, 1.0, 1.5, 8.0, 1.75, 6.0])  # valid steps, row-major
    _, var, count = pooled(seen)
    assert s.rms.var == pytest.approx(var, rel=1e-12)
    assert s.rms.count == pytest.approx(count)
    np.testing.assert_allclose(out, rew / np.sqrt(var + 1e-8), rtol=1e-12)


def test_reward_scaler_valid_mask_without_reset_ends_only_broken_episodes() -> None:
    s = RewardScaler(gamma=0.5, reset=False)
    rew = np.array([[1.0], [1.0], [1.0], [1.0]])
    dones = np.array([[True], [False], [False], [False]])
    valid = np.array([[True], [False], [True], [True]])
    s.scale(rew, dones, np.array([0]), valid=valid)
    # 1 (the done does not reset), 0.5 -> invalid: cut to 0, 1, 1.5
    _, var, _ = pooled(np.array([1.0, 1.0, 1.5]))
    assert s.rms.var == pytest.approx(var, rel=1e-12)
    assert s.returns[0] == 1.5


def test_reward_scaler_all_valid_mask_equals_no_mask() -> None:
    rng = np.random.default_rng(5)
    a, b = RewardScaler(0.99), RewardScaler(0.99)
    for _ in range(3):
        rew, dones = rng.normal(size=(16, 3)), rng.random((16, 3)) < 0.2
        ids = np.array([2, 0, 1])
        got = a.scale(rew, dones, ids, valid=np.ones((16, 3), bool))
        np.testing.assert_array_equal(got, b.scale(rew, dones, ids))
    assert (a.rms.var, a.rms.count, dict(a.returns)) == (b.rms.var, b.rms.count, dict(b.returns))


def test_reward_scaler_valid_mask_without_update_moves_no_statistic() -> None:
    s = RewardScaler(0.99)
    var, count = s.rms.var, s.rms.count
    valid = np.array([[True], [False]])
    s.scale(np.ones((2, 1)), np.zeros((2, 1), bool), np.array([0]), update=False, valid=valid)
    assert (s.rms.var, s.rms.count) == (var, count)
    assert s.returns[0] == 0.0  # the broken episode's return is still cut
