"""trulyppo.policy: init, the flat parameter buffer, numpy inference and per-env sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from trulyppo.policy import (
    ActorCritic,
    NumpyPolicy,
    PolicySpec,
    entropy,
    kl_divergence,
    log_prob,
)

BOX = PolicySpec(obs_dim=3, action_kind="box", act_dim=2)
DISC = PolicySpec(obs_dim=4, action_kind="discrete", act_dim=4)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: intra-op threads only add contention (10x slower on a busy 2-core box)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _linears(seq: nn.Sequential) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


def _check_orthogonal(w: torch.Tensor, gain: float, tol: float) -> None:
    w = w.detach().double()
    out_dim, in_dim = w.shape
    # rows orthonormal when out <= in, columns when out > in (torch.nn.init.orthogonal_)
    g = w @ w.T if out_dim <= in_dim else w.T @ w
    k = min(out_dim, in_dim)
    torch.testing.assert_close(g, gain**2 * torch.eye(k, dtype=torch.float64), atol=tol, rtol=0)


@pytest.mark.parametrize("spec", [BOX, DISC], ids=["box", "discrete"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_orthogonal_init_gains_and_zero_biases(spec: PolicySpec, dtype: torch.dtype) -> None:
    m = ActorCritic(spec, seed=3, dtype=dtype)
    for seq, head_gain in ((m.pi, 0.01), (m.v, 1.0)):
        lins = _linears(seq)
        assert [tuple(lin.weight.shape) for lin in lins] == [
            (64, spec.obs_dim),
            (64, 64),
            (spec.act_dim if seq is m.pi else 1, 64),
        ]
        for i, lin in enumerate(lins):
            gain = head_gain if i == len(lins) - 1 else math.sqrt(2.0)
            _check_orthogonal(lin.weight, gain, tol=1e-5 * max(gain**2, 1e-4) + 1e-9)
            assert lin.weight.dtype == dtype
            assert torch.count_nonzero(lin.bias) == 0
    # the layers are tanh MLPs
    assert sum(isinstance(x, nn.Tanh) for x in m.pi) == 2
    assert sum(isinstance(x, nn.Tanh) for x in m.v) == 2
    if spec.is_box:
        torch.testing.assert_close(m.log_std.detach(), torch.zeros(spec.act_dim, dtype=dtype))
    else:
        assert not hasattr(m, "log_std")


def test_value_head_gain_one_on_one_output() -> None:
    # the value head is a 1 x 64 row: its norm is the gain, 1.0; the policy head rows 0.01
    m = ActorCritic(BOX, seed=0, dtype=torch.float64)
    assert float(m.v[4].weight.detach().norm()) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(m.pi[4].weight.detach().norm(dim=1).numpy(), 0.01, rtol=1e-5)


def test_init_log_std_value_float32() -> None:
    m = ActorCritic(PolicySpec(3, "box", 2, init_log_std=-1.34), seed=0)
    assert m.log_std.dtype == torch.float32
    np.testing.assert_array_equal(m.log_std.detach().numpy(), np.float32(-1.34))


def test_init_log_std_value_float64_exact() -> None:
    m = ActorCritic(PolicySpec(3, "box", 2, init_log_std=-1.34), seed=0, dtype=torch.float64)
    np.testing.assert_array_equal(m.log_std.detach().numpy(), np.full(2, -1.34))


def test_same_seed_same_init_different_seed_different() -> None:
    a = ActorCritic(BOX, seed=5).flat_numpy()
    b = ActorCritic(BOX, seed=5).flat_numpy()
    c = ActorCritic(BOX, seed=6).flat_numpy()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_policy_spec_validation() -> None:
    with pytest.raises(ValueError, match="action_kind"):
        PolicySpec(3, "multibinary", 2)
    with pytest.raises(ValueError, match="positive"):
        PolicySpec(0, "box", 2)
    with pytest.raises(ValueError, match="positive"):
        PolicySpec(3, "box", 0)
    with pytest.raises(ValueError, match="hidden"):
        PolicySpec(3, "box", 2, hidden=())
    with pytest.raises(ValueError, match="hidden"):
        PolicySpec(3, "box", 2, hidden=(64, 0))
    assert BOX.dist_param_dim == 4
    assert DISC.dist_param_dim == 4
    assert PolicySpec(3, "discrete", 7).dist_param_dim == 7


# --- the flat buffer ----------------------------------------------------------------------------
def test_parameters_are_views_of_the_flat_buffer() -> None:
    m = ActorCritic(BOX, seed=0, dtype=torch.float64)
    n_expected = (3 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2) + (3 * 64 + 64 + 64 * 64 + 64 + 64 + 1)
    assert m.num_params == n_expected + 2  # + log_std
    assert sum(p.numel() for p in m.parameters()) == m.num_params
    flat = m.flat_numpy()
    obs = torch.randn(5, 3, dtype=torch.float64)
    before_pi, before_v = m.dist_params(obs).detach().clone(), m.value(obs).detach().clone()
    # write through numpy: the value-head bias is the last v entry in the layout
    off, shape = m.layout["v.4.bias"]
    assert shape == (1,)
    flat[off] += 0.5
    torch.testing.assert_close(m.value(obs).detach(), before_v + 0.5)
    torch.testing.assert_close(m.dist_params(obs).detach(), before_pi)
    off, _ = m.layout["log_std"]
    flat[off : off + 2] = [0.25, -0.5]
    out = m.dist_params(obs).detach()
    torch.testing.assert_close(out[:, 2:], torch.tensor([[0.25, -0.5]] * 5, dtype=torch.float64))
    # and through torch: an in-place parameter update lands in the numpy view
    with torch.no_grad():
        m.pi[0].bias.add_(1.0)
    off, shape = m.layout["pi.0.bias"]
    np.testing.assert_array_equal(flat[off : off + shape[0]], 1.0)


def test_state_dict_loads_into_plain_linear_layers() -> None:
    m = ActorCritic(BOX, seed=1, dtype=torch.float64)
    st = m.numpy_state()
    plain = nn.Sequential(
        nn.Linear(3, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 2)
    ).double()
    pi_state = {k[3:]: torch.from_numpy(v) for k, v in st.items() if k.startswith("pi.")}
    plain.load_state_dict(pi_state)
    x = torch.randn(4, 3, dtype=torch.float64)
    torch.testing.assert_close(plain(x), m.dist_params(x)[:, :2].detach())


def test_numpy_state_round_trip_and_copy_semantics() -> None:
    a = ActorCritic(BOX, seed=1, dtype=torch.float64)
    b = ActorCritic(BOX, seed=2, dtype=torch.float64)
    st = a.numpy_state()
    assert set(st) == set(a.layout)
    # a copy: writing into the returned dict leaves the model alone
    st["pi.0.bias"][:] = 9.0
    assert float(a.pi[0].bias.detach().abs().max()) == 0.0
    st["pi.0.bias"][:] = 0.0
    b.load_numpy_state(st)
    np.testing.assert_array_equal(a.flat_numpy(), b.flat_numpy())
    x = torch.randn(3, 3, dtype=torch.float64)
    torch.testing.assert_close(a.dist_params(x), b.dist_params(x))
    torch.testing.assert_close(a.value(x), b.value(x))


def test_load_numpy_state_rejects_wrong_names_and_shapes() -> None:
    m = ActorCritic(BOX, seed=0)
    before = m.flat_numpy().copy()
    st = m.numpy_state()
    missing = {k: v for k, v in st.items() if k != "log_std"}
    with pytest.raises(ValueError, match="log_std"):
        m.load_numpy_state(missing)
    with pytest.raises(ValueError, match="extra"):
        m.load_numpy_state({**st, "extra": np.zeros(1)})
    bad = dict(st)
    bad["v.2.weight"] = np.zeros((64, 63), np.float32)
    with pytest.raises(ValueError, match=r"v\.2\.weight"):
        m.load_numpy_state(bad)
    # a discrete net's state does not fit a box net
    with pytest.raises(ValueError, match="expects"):
        m.load_numpy_state(ActorCritic(DISC, seed=0).numpy_state())
    np.testing.assert_array_equal(m.flat_numpy()[: before.size], before)


# --- numpy inference ----------------------------------------------------------------------------
@pytest.mark.parametrize("spec", [BOX, DISC], ids=["box", "discrete"])
@pytest.mark.parametrize(("dtype", "tol"), [(torch.float32, 1e-6), (torch.float64, 1e-12)])
def test_numpy_policy_forward_equals_torch_module(spec, dtype, tol) -> None:
    m = ActorCritic(spec, seed=4, dtype=dtype)
    # perturb every parameter, so the zero biases / tiny head don't hide mistakes
    flat = m.flat_numpy()
    flat += np.random.default_rng(0).normal(scale=0.3, size=flat.shape).astype(flat.dtype)
    pol = NumpyPolicy(spec, m.numpy_state())
    obs = np.random.default_rng(1).normal(size=(6, spec.obs_dim))
    params, values = pol.forward(obs)
    x = torch.from_numpy(obs).to(dtype)
    with torch.no_grad():
        ref_p, ref_v = m.dist_params(x).numpy(), m.value(x).numpy()
    assert params.shape == (6, spec.dist_param_dim)
    assert values.shape == (6,)
    assert params.dtype == ref_p.dtype
    np.testing.assert_allclose(params, ref_p, rtol=tol, atol=tol)
    np.testing.assert_allclose(values, ref_v, rtol=tol, atol=tol)
    np.testing.assert_allclose(pol.value(obs), ref_v, rtol=tol, atol=tol)


def _perturbed_policy(spec: PolicySpec, seed: int = 0) -> tuple[ActorCritic, NumpyPolicy]:
    m = ActorCritic(spec, seed=seed, dtype=torch.float64)
    flat = m.flat_numpy()
    flat += np.random.default_rng(seed + 100).normal(scale=0.3, size=flat.shape)
    return m, NumpyPolicy(spec, m.numpy_state())


@pytest.mark.parametrize("spec", [BOX, DISC], ids=["box", "discrete"])
def test_sampling_per_env_generators_are_independent_of_batching(spec) -> None:
    _, pol = _perturbed_policy(spec)
    obs = np.random.default_rng(2).normal(size=(3, spec.obs_dim))

    def rngs(ids):
        return [np.random.default_rng([7, i]) for i in ids]

    together, alone = [], [[], [], []]
    r_all = rngs([0, 1, 2])
    r_one = [rngs([i])[0] for i in range(3)]
    for _ in range(20):
        together.append(pol.sample(obs, r_all)[0])
        for i in range(3):
            alone[i].append(pol.sample(obs[i : i + 1], [r_one[i]])[0][0])
    together_a = np.stack(together)
    for i in range(3):
        # the same draw; a batched matmul may round the mean differently in the last ulp
        np.testing.assert_allclose(together_a[:, i], np.stack(alone[i]), rtol=1e-12, atol=1e-12)
    # the draws actually vary between steps and envs
    assert len({tuple(np.atleast_1d(a)) for a in together_a[:, 0]}) > 1


def test_box_sample_logp_matches_torch_normal_and_moments() -> None:
    m, pol = _perturbed_policy(BOX)
    obs1 = np.random.default_rng(3).normal(size=(1, 3))
    n = 20_000
    obs = np.repeat(obs1, n, axis=0)
    rng = np.random.default_rng(11)
    actions, logp, params, values = pol.sample(obs, [rng] * n)
    x = torch.from_numpy(obs)
    with torch.no_grad():
        dp = m.dist_params(x)
        ref = Normal(dp[:, :2], dp[:, 2:].exp()).log_prob(torch.from_numpy(actions)).sum(-1)
        np.testing.assert_allclose(values, m.value(x).numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(params, dp.numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(logp, ref.numpy(), rtol=1e-10, atol=1e-10)
    mean, std = dp[0, :2].numpy(), dp[0, 2:].exp().numpy()
    np.testing.assert_allclose(actions.mean(0), mean, atol=5 * std.max() / math.sqrt(n))
    np.testing.assert_allclose(actions.std(0), std, rtol=0.03)
    # deterministic -> the mean, and its logp
    a_det, lp_det, _, _ = pol.sample(obs1, [rng], deterministic=True)
    np.testing.assert_allclose(a_det[0], mean, rtol=1e-12)
    assert lp_det[0] == pytest.approx(float(-dp[0, 2:].sum() - math.log(2 * math.pi)), abs=1e-10)


def test_discrete_sampling_frequencies_match_softmax() -> None:
    m = ActorCritic(DISC, seed=0, dtype=torch.float64)
    flat = m.flat_numpy()
    p = np.array([0.1, 0.2, 0.3, 0.4])
    off, shape = m.layout["pi.4.weight"]
    flat[off : off + shape[0] * shape[1]] = 0.0
    off, _ = m.layout["pi.4.bias"]
    flat[off : off + 4] = np.log(p) + 2.0  # a shift: the policy must normalise
    pol = NumpyPolicy(DISC, m.numpy_state())
    n = 40_000
    obs = np.zeros((n, 4))
    actions, logp, params, _ = pol.sample(obs, [np.random.default_rng(5)] * n)
    assert actions.dtype == np.int64
    assert set(np.unique(actions)) == {0, 1, 2, 3}
    counts = np.bincount(actions, minlength=4)
    chi2 = float((((counts - n * p) ** 2) / (n * p)).sum())
    assert chi2 < 20.0  # df = 3; P(chi2 > 20) ~ 2e-4
    np.testing.assert_allclose(logp, np.log(p)[actions], rtol=1e-12)
    ref = Categorical(logits=torch.from_numpy(params)).log_prob(torch.from_numpy(actions))
    np.testing.assert_allclose(logp, ref.numpy(), rtol=1e-12)
    a_det, _, _, _ = pol.sample(obs[:2], [np.random.default_rng(0)] * 2, deterministic=True)
    np.testing.assert_array_equal(a_det, [3, 3])


def test_discrete_deterministic_is_argmax_of_random_logits() -> None:
    m, pol = _perturbed_policy(DISC, seed=2)
    obs = np.random.default_rng(9).normal(size=(50, 4))
    a, _, params, _ = pol.sample(obs, [np.random.default_rng(i) for i in range(50)], True)
    with torch.no_grad():
        ref = m.dist_params(torch.from_numpy(obs)).argmax(-1).numpy()
    np.testing.assert_array_equal(a, ref)
    np.testing.assert_array_equal(a, params.argmax(-1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sampling_dtypes_follow_the_weights(dtype) -> None:
    m = ActorCritic(BOX, seed=0, dtype=dtype)
    pol = NumpyPolicy(BOX, m.numpy_state())
    a, lp, params, v = pol.sample(np.zeros((2, 3)), [np.random.default_rng(i) for i in range(2)])
    want = np.float32 if dtype == torch.float32 else np.float64
    for arr in (a, lp, params, v):
        assert arr.dtype == want


def test_log_prob_kl_entropy_dispatch() -> None:
    rng = np.random.default_rng(0)
    params_o, params_n = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    acts = rng.normal(size=(5, 2))
    to, tn = torch.from_numpy(params_o), torch.from_numpy(params_n)
    po = Normal(to[:, :2], to[:, 2:].exp())
    pn = Normal(tn[:, :2], tn[:, 2:].exp())
    np.testing.assert_allclose(
        log_prob(BOX, params_o, acts), po.log_prob(torch.from_numpy(acts)).sum(-1).numpy()
    )
    np.testing.assert_allclose(
        kl_divergence(BOX, params_o, params_n),
        torch.distributions.kl_divergence(po, pn).sum(-1).numpy(),
    )
    np.testing.assert_allclose(entropy(BOX, params_o), po.entropy().sum(-1).numpy())
    da = rng.integers(0, 4, size=5)
    co, cn = Categorical(logits=to), Categorical(logits=tn)
    np.testing.assert_allclose(log_prob(DISC, params_o, da), co.log_prob(torch.from_numpy(da)))
    np.testing.assert_allclose(
        kl_divergence(DISC, params_o, params_n), torch.distributions.kl_divergence(co, cn)
    )
    np.testing.assert_allclose(entropy(DISC, params_o), co.entropy().numpy())
