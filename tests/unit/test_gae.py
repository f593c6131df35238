"""trulyppo.gae against a plain scalar reference loop written here."""

from __future__ import annotations

import numpy as np
import pytest

from trulyppo.gae import gae, normalize_advantages


def reference_gae(rewards, values, term, trunc, final_values, bootstrap, gamma, lam):
    """Per env, scalar Python: the textbook recursion with termination / truncation."""
    T, V = len(rewards), len(rewards[0])
    adv = [[0.0] * V for _ in range(T)]
    for v in range(V):
        running = 0.0
        for t in reversed(range(T)):
            if term[t][v]:
                next_value = 0.0  # terminated wins over truncated
                cont = 0.0
            elif trunc[t][v]:
                next_value = float(final_values[t][v])
                cont = 0.0
            else:
                next_value = float(bootstrap[v]) if t == T - 1 else float(values[t + 1][v])
                cont = 1.0
            delta = float(rewards[t][v]) + gamma * next_value - float(values[t][v])
            running = delta + gamma * lam * cont * running
            adv[t][v] = running
    adv_a = np.array(adv)
    return adv_a, adv_a + np.asarray(values, np.float64)


def numpy_rows_gae(
    rewards, values, terminated, truncated, final_values, bootstrap_values, gamma, lam
):
    """The previous implementation (one numpy row op per step), kept to hold the Python-float
    recursion of ``gae`` to it bit for bit: the determinism tests compare logs exactly."""
    T = rewards.shape[0]
    values = np.asarray(values, np.float64)
    next_values = np.empty_like(values)
    next_values[:-1] = values[1:]
    next_values[-1] = bootstrap_values
    next_values = np.where(truncated, final_values, next_values)
    next_values = np.where(terminated, 0.0, next_values)
    done = np.logical_or(terminated, truncated)
    delta = rewards + gamma * next_values - values
    carry = gamma * lam * (1.0 - done)
    adv = np.empty_like(values)
    last = np.zeros(values.shape[1:], np.float64)
    for t in range(T - 1, -1, -1):
        last = delta[t] + carry[t] * last
        adv[t] = last
    return adv, adv + values


def _random_case(seed: int, T: int = 23, V: int = 4, p_term=0.1, p_trunc=0.1):
    rng = np.random.default_rng(seed)
    term = rng.random((T, V)) < p_term
    trunc = rng.random((T, V)) < p_trunc
    return dict(
        rewards=rng.normal(size=(T, V)),
        values=rng.normal(size=(T, V)),
        terminated=term,
        truncated=trunc,
        final_values=rng.normal(size=(T, V)) * 3.0,
        bootstrap_values=rng.normal(size=V),
    )


def _run(case, gamma=0.99, lam=0.95):
    got = gae(**case, gamma=gamma, lam=lam)
    ref = reference_gae(
        case["rewards"],
        case["values"],
        case["terminated"],
        case["truncated"],
        case["final_values"],
        case["bootstrap_values"],
        gamma,
        lam,
    )
    return got, ref


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize(("gamma", "lam"), [(0.99, 0.95), (0.9, 1.0), (1.0, 0.0), (0.5, 0.3)])
def test_gae_matches_reference_loop(seed, gamma, lam) -> None:
    case = _random_case(seed)
    # make sure every situation is present: both flags at once included
    case["terminated"][3, 1] = case["truncated"][3, 1] = True
    case["truncated"][5, 2], case["terminated"][5, 2] = True, False
    case["terminated"][7, 0], case["truncated"][7, 0] = True, False
    (adv, ret), (radv, rret) = _run(case, gamma, lam)
    np.testing.assert_allclose(adv, radv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret, rret, rtol=1e-12, atol=1e-12)


def test_no_dones_hand_values() -> None:
    # T=2, V=1, gamma .5, lam .5, bootstrap 4
    # delta1 = 1 + .5*4 - 2 = 1 ; delta0 = 1 + .5*2 - 1 = 1 ; adv0 = 1 + .25*1 = 1.25
    r = np.array([[1.0], [1.0]])
    v = np.array([[1.0], [2.0]])
    f = np.zeros((2, 1), bool)
    adv, ret = gae(r, v, f, f, np.zeros((2, 1)), np.array([4.0]), 0.5, 0.5)
    np.testing.assert_allclose(adv[:, 0], [1.25, 1.0])
    np.testing.assert_allclose(ret[:, 0], [2.25, 3.0])


def test_termination_gives_zero_next_value_and_cuts_chain() -> None:
    r = np.array([[1.0], [1.0], [1.0]])
    v = np.array([[0.5], [0.5], [0.5]])
    term = np.array([[False], [True], [False]])
    trunc = np.zeros_like(term)
    fv = np.full((3, 1), 100.0)  # must be ignored: no truncation
    adv, _ = gae(r, v, term, trunc, fv, np.array([2.0]), 1.0, 1.0)
    # t=2: 1 + 2 - .5 = 2.5 ; t=1: 1 + 0 - .5 = .5 (chain cut) ; t=0: 1 + .5 - .5 + .5 = 1.5
    np.testing.assert_allclose(adv[:, 0], [1.5, 0.5, 2.5])


def test_truncation_bootstraps_from_final_value() -> None:
    r = np.array([[1.0], [1.0], [1.0]])
    v = np.array([[0.5], [0.5], [0.5]])
    trunc = np.array([[False], [True], [False]])
    term = np.zeros_like(trunc)
    fv = np.array([[0.0], [10.0], [0.0]])
    adv, _ = gae(r, v, term, trunc, fv, np.array([2.0]), 1.0, 1.0)
    # t=1: 1 + 10 - .5 = 10.5 (chain cut, the next step belongs to the new episode)
    np.testing.assert_allclose(adv[:, 0], [1.0 + 10.5, 10.5, 2.5])


def test_terminated_and_truncated_at_once_terminated_wins() -> None:
    r = np.array([[1.0]])
    v = np.array([[0.5]])
    t = np.array([[True]])
    adv, _ = gae(r, v, t, t, np.array([[10.0]]), np.array([2.0]), 0.9, 0.9)
    assert adv[0, 0] == pytest.approx(0.5)


def test_chunk_end_bootstrap_and_truncation_at_last_step() -> None:
    r = np.zeros((1, 3))
    v = np.zeros((1, 3))
    term = np.array([[False, True, False]])
    trunc = np.array([[False, False, True]])
    fv = np.array([[7.0, 7.0, 5.0]])
    adv, _ = gae(r, v, term, trunc, fv, np.array([3.0, 3.0, 3.0]), 0.5, 0.9)
    # env0 bootstraps V(after chunk) = 3, env1 terminated: 0, env2 truncated: V(final) = 5
    np.testing.assert_allclose(adv[0], [1.5, 0.0, 2.5])


def test_float32_inputs_give_float64_outputs_matching_reference() -> None:
    case = _random_case(9)
    case32 = {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in case.items()}
    adv, ret = gae(**case32, gamma=0.99, lam=0.95)
    assert adv.dtype == np.float64
    (_, _), (radv, rret) = _run(
        {k: (v.astype(np.float64) if v.dtype == np.float32 else v) for k, v in case32.items()}
    )
    np.testing.assert_allclose(adv, radv, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ret, rret, rtol=1e-10, atol=1e-10)


def test_normalize_advantages() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(3.0, 5.0, size=1000)
    n = normalize_advantages(a)
    assert abs(n.mean()) < 1e-12
    assert n.std() == pytest.approx(1.0, abs=1e-8)  # eps 1e-8 in the denominator
    # a whole-batch affine map: order preserved
    np.testing.assert_array_equal(np.argsort(n), np.argsort(a))
    # constant advantages do not divide by zero
    z = normalize_advantages(np.full(8, 2.0))
    np.testing.assert_array_equal(z, 0.0)
    # hand values: [1, 3] -> mean 2, std 1 -> [-1, 1] (up to eps)
    np.testing.assert_allclose(normalize_advantages(np.array([1.0, 3.0])), [-1.0, 1.0], atol=1e-7)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(("T", "V"), [(1024, 1), (1024, 16), (37, 3), (1, 1), (1, 5)])
def test_gae_equals_the_numpy_row_recursion_bit_for_bit(seed, T, V) -> None:
    case = _random_case(seed, T=T, V=V, p_term=0.02, p_trunc=0.02)
    case["rewards"] *= 10.0 ** np.random.default_rng(seed).integers(-3, 4)  # magnitudes vary
    for dtype in (np.float64, np.float32):
        c = {k: (v.astype(dtype) if v.dtype.kind == "f" else v) for k, v in case.items()}
        adv, ret = gae(**c, gamma=0.99, lam=0.95)
        radv, rret = numpy_rows_gae(**c, gamma=0.99, lam=0.95)
        assert adv.dtype == radv.dtype == np.float64
        assert adv.flags.c_contiguous
        np.testing.assert_array_equal(adv, radv, strict=True)
        np.testing.assert_array_equal(ret, rret, strict=True)


def test_gae_accepts_a_single_stream_of_shape_t() -> None:
    case = _random_case(11, T=50, V=1)
    flat = {k: v.reshape(-1) if k != "bootstrap_values" else v[0] for k, v in case.items()}
    adv, ret = gae(**flat, gamma=0.99, lam=0.95)
    radv, rret = numpy_rows_gae(**flat, gamma=0.99, lam=0.95)
    assert adv.shape == (50,)
    np.testing.assert_array_equal(adv, radv, strict=True)
    np.testing.assert_array_equal(ret, rret, strict=True)
