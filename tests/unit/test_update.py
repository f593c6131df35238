"""trulyppo.update: the fast engine vs autograd vs an independent reference written here.

The reference below uses only torch.distributions, torch.optim.Adam, clip_grad_norm_ and the
docs/algorithm.md formulas typed in again (not trulyppo.surrogates), on plain nn.Linear layers
loaded from the model's state, with its own minibatch permutation loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions import Categorical, Normal, kl_divergence

from trulyppo.policy import ActorCritic, NumpyPolicy, PolicySpec
from trulyppo.surrogates import SURROGATES, make_surrogate
from trulyppo.update import (
    AutogradUpdater,
    Batch,
    FastUpdater,
    FlatAdam,
    Updater,
    UpdateSettings,
    diagnostics,
    explained_variance,
    make_updater,
    minibatch_indices,
)

BOX = PolicySpec(obs_dim=3, action_kind="box", act_dim=2)
DISC = PolicySpec(obs_dim=4, action_kind="discrete", act_dim=3)
SPECS = {"box": BOX, "discrete": DISC}
SETTINGS = UpdateSettings(epochs=4, minibatches=4, lr=3e-3)  # 16 Adam steps of 64 samples
N = 256


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: intra-op threads only add contention (10x slower on a busy 2-core box)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_batch(spec: PolicySpec, seed: int = 0, dtype=torch.float64, adv_scale=3.0) -> Batch:
    """A batch sampled by the model of ``seed`` itself (so pi_old == the initial parameters)."""
    m = ActorCritic(spec, seed=seed, dtype=dtype)
    pol = NumpyPolicy(spec, m.numpy_state())
    rng = np.random.default_rng(seed + 1000)
    obs = rng.normal(size=(N, spec.obs_dim))
    a, lp, dp, v = pol.sample(obs, [rng] * N)
    return Batch(
        obs=obs,
        actions=a,
        logp_old=lp,
        dist_old=dp,
        values_old=v,
        returns=v + 1.0 + 2.0 * rng.normal(size=N),  # an offset: the value moves > clip
        adv=adv_scale * rng.normal(size=N),
    )


# --- the independent reference ------------------------------------------------------------------
def spec_objective(name: str, p: dict[str, float]) -> Callable[..., torch.Tensor]:
    """docs/algorithm.md table, typed in again."""

    def ppo(r, A, kl):
        return torch.min(r * A, torch.clamp(r, 1 - p["epsilon"], 1 + p["epsilon"]) * A)

    def ppo_rb(r, A, kl):
        e, a = p["epsilon"], p["alpha"]
        f = torch.where(
            r <= 1 - e,
            -a * r + (1 + a) * (1 - e),
            torch.where(r >= 1 + e, -a * r + (1 + a) * (1 + e), r),
        )
        return torch.min(r * A, f * A)

    def tr_ppo(r, A, kl):
        f = torch.where(kl >= p["delta"], torch.ones_like(r), r)
        return torch.min(r * A, f * A)

    def truly(r, A, kl):
        hit = (kl >= p["delta"]) & (r * A >= A)
        return torch.where(hit, r * A - p["alpha"] * kl, r * A - p["alpha"] * p["delta"])

    def rb_ratio(r, A, kl):
        hit = (kl >= p["delta"]) & (r * A >= A)
        return torch.where(hit, -p["alpha"] * r * A, r * A)

    def penalty(r, A, kl):
        return r * A - p["beta"] * kl

    def a2c(r, A, kl):
        return r * A

    def direct(r, A, kl):
        return torch.clamp(r, 1 - p["epsilon"], 1 + p["epsilon"]) * A

    def tr_direct(r, A, kl):
        return torch.where(kl >= p["delta"], A, r * A)

    return {
        "ppo": ppo,
        "ppo-rb": ppo_rb,
        "tr-ppo": tr_ppo,
        "truly-ppo": truly,
        "tr-ppo-rb-ratio": rb_ratio,
        "ppo-penalty": penalty,
        "a2c": a2c,
        "ppo-direct": direct,
        "tr-ppo-direct": tr_direct,
    }[name]


def _plain_mlp(state: dict[str, np.ndarray], prefix: str) -> nn.Sequential:
    idx = sorted({int(k.split(".")[1]) for k in state if k.startswith(prefix + ".")})
    layers: list[nn.Module] = []
    for j, i in enumerate(idx):
        w = torch.tensor(state[f"{prefix}.{i}.weight"])
        lin = nn.Linear(w.shape[1], w.shape[0]).double()
        with torch.no_grad():
            lin.weight.copy_(w)
            lin.bias.copy_(torch.tensor(state[f"{prefix}.{i}.bias"]))
        layers.append(lin)
        if j < len(idx) - 1:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def reference_update(
    spec: PolicySpec,
    state: dict[str, np.ndarray],
    batch: Batch,
    objective: Callable[..., torch.Tensor],
    s: UpdateSettings,
    seed: int,
) -> dict[str, np.ndarray]:
    pi, v = _plain_mlp(state, "pi"), _plain_mlp(state, "v")
    params = [*pi.parameters(), *v.parameters()]
    if spec.is_box:
        log_std = nn.Parameter(torch.tensor(state["log_std"]))
        params.append(log_std)
    opt = torch.optim.Adam(params, lr=s.lr, eps=s.adam_eps)
    t = {k: torch.tensor(getattr(batch, k)) for k in batch.__dataclass_fields__}
    rng = np.random.default_rng(seed)
    size = len(batch) // s.minibatches
    for _ in range(s.epochs):
        perm = rng.permutation(len(batch))
        for i in range(s.minibatches):
            idx = torch.from_numpy(perm[i * size : (i + 1) * size])
            obs = t["obs"][idx]
            old = t["dist_old"][idx]
            if spec.is_box:
                d = spec.act_dim
                mean = pi(obs)
                new = Normal(mean, log_std.exp().expand_as(mean))
                old_d = Normal(old[:, :d], old[:, d:].exp())
                logp = new.log_prob(t["actions"][idx]).sum(-1)
                kl = kl_divergence(old_d, new).sum(-1)
                ent = new.entropy().sum(-1)
            else:
                new = Categorical(logits=pi(obs))
                logp = new.log_prob(t["actions"][idx])
                kl = kl_divergence(Categorical(logits=old), new)
                ent = new.entropy()
            r = torch.exp(logp - t["logp_old"][idx])
            pol_loss = -objective(r, t["adv"][idx], kl).mean()
            val = v(obs).squeeze(-1)
            v_old, ret = t["values_old"][idx], t["returns"][idx]
            v_cl = v_old + torch.clamp(val - v_old, -s.value_clip, s.value_clip)
            # PPO2's value loss: 0.5 * mean(max(...)), weighted by vf_coef
            v_loss = 0.5 * torch.max((val - ret) ** 2, (v_cl - ret) ** 2).mean()
            loss = pol_loss + s.vf_coef * v_loss - s.ent_coef * ent.mean()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, s.max_grad_norm)
            opt.step()
    out = {f"pi.{k}": p.detach().numpy().copy() for k, p in pi.state_dict().items()}
    out.update({f"v.{k}": p.detach().numpy().copy() for k, p in v.state_dict().items()})
    if spec.is_box:
        out["log_std"] = log_std.detach().numpy().copy()
    return out


def _assert_states_close(a: dict[str, np.ndarray], b: dict[str, np.ndarray], tol: float) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=tol, err_msg=k)


# --- fast == autograd == reference, every surrogate ---------------------------------------------
@pytest.mark.parametrize("kind", ["box", "discrete"])
@pytest.mark.parametrize("name", list(SURROGATES))
@pytest.mark.parametrize("ent_coef", [0.0, 0.01])
def test_fast_equals_autograd_equals_reference(kind: str, name: str, ent_coef: float) -> None:
    spec = SPECS[kind]
    settings = UpdateSettings(epochs=4, minibatches=4, lr=3e-3, ent_coef=ent_coef)
    batch = make_batch(spec)
    init = ActorCritic(spec, seed=0, dtype=torch.float64).numpy_state()
    mf, ma = (ActorCritic(spec, seed=0, dtype=torch.float64) for _ in range(2))
    sf = FastUpdater(mf, settings).update(batch, make_surrogate(name), np.random.default_rng(7))
    sa = AutogradUpdater(ma, settings).update(batch, make_surrogate(name), np.random.default_rng(7))

    assert not np.allclose(mf.flat_numpy(), ActorCritic(spec, seed=0).flat_numpy(), atol=1e-3)
    np.testing.assert_allclose(mf.flat_numpy(), ma.flat_numpy(), rtol=0, atol=1e-8)
    for field in (
        "policy_loss",
        "value_loss",
        "mask_fraction",
        "grad_norm",
        "ratio_max",
        "ratio_min",
        "ratio_mean",
        "clip_fraction",
        "kl_max",
        "kl_mean",
        "trust_region_fraction",
        "not_improved_fraction",
        "entropy",
        "explained_variance",
        "ratio_max_last_epoch",
        "kl_max_last_epoch",
    ):
        assert getattr(sf, field) == pytest.approx(getattr(sa, field), abs=1e-8), field
    # the authors' definition is a different quantity (pre-step values of the last epoch)
    assert sf.kl_max_last_epoch != pytest.approx(sf.kl_max, abs=1e-12)
    # the mechanisms really triggered
    assert sf.grad_norm > settings.max_grad_norm  # (a mean over steps: clipping on some)
    if name in ("ppo", "truly-ppo", "ppo-rb", "tr-ppo", "tr-ppo-rb-ratio", "ppo-direct"):
        assert sf.mask_fraction > 0
    assert np.max(np.abs(mf_values(mf, batch) - batch.values_old)) > settings.value_clip

    ref = reference_update(
        spec, init, batch, spec_objective(name, make_surrogate(name).params), settings, seed=7
    )
    _assert_states_close(mf.numpy_state(), ref, 1e-8)


def mf_values(m: ActorCritic, batch: Batch) -> np.ndarray:
    with torch.no_grad():
        return m.value(torch.from_numpy(batch.obs)).numpy()


@pytest.mark.parametrize("kind", ["box", "discrete"])
def test_unclipped_gradient_path_equals_reference(kind: str) -> None:
    # max_grad_norm large: the raw gradient is applied; small lr, so masks barely trigger
    spec = SPECS[kind]
    settings = UpdateSettings(epochs=2, minibatches=8, lr=1e-4, max_grad_norm=1e6, ent_coef=0.05)
    batch = make_batch(spec, seed=3, adv_scale=1.0)
    init = ActorCritic(spec, seed=3, dtype=torch.float64).numpy_state()
    m = ActorCritic(spec, seed=3, dtype=torch.float64)
    sur = make_surrogate("truly-ppo")
    st = FastUpdater(m, settings).update(batch, sur, np.random.default_rng(0))
    assert st.grad_norm < settings.max_grad_norm
    ref = reference_update(
        spec,
        init,
        batch,
        spec_objective("truly-ppo", make_surrogate("truly-ppo").params),
        settings,
        seed=0,
    )
    _assert_states_close(m.numpy_state(), ref, 1e-10)


@pytest.mark.parametrize("kind", ["box", "discrete"])
def test_fast_float32_tracks_float64(kind: str) -> None:
    spec = SPECS[kind]
    batch = make_batch(spec)
    m32 = ActorCritic(spec, seed=0, dtype=torch.float32)
    m64 = ActorCritic(spec, seed=0, dtype=torch.float64)
    s = UpdateSettings(epochs=1, minibatches=4, lr=3e-4)
    FastUpdater(m32, s).update(batch, make_surrogate("ppo"), np.random.default_rng(0))
    FastUpdater(m64, s).update(batch, make_surrogate("ppo"), np.random.default_rng(0))
    assert m32.flat_numpy().dtype == np.float32
    np.testing.assert_allclose(m32.flat_numpy(), m64.flat_numpy(), rtol=0, atol=1e-4)


# --- FlatAdam -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dtype", "tdtype", "tol"),
    [(np.float64, torch.float64, 1e-12), (np.float32, torch.float32, 1e-6)],
)
@pytest.mark.parametrize(("lr", "eps"), [(3e-4, 1e-5), (1e-2, 1e-8)])
def test_flat_adam_equals_torch_adam(dtype, tdtype, tol, lr, eps) -> None:
    rng = np.random.default_rng(0)
    p0 = rng.normal(size=50).astype(dtype)
    flat = p0.copy()
    adam = FlatAdam(50, lr, eps, dtype=dtype)
    tp = torch.nn.Parameter(torch.tensor(p0, dtype=tdtype))
    opt = torch.optim.Adam([tp], lr=lr, eps=eps)
    for _ in range(12):
        g = (rng.normal(size=50) * rng.choice([1e-4, 1.0, 10.0], size=50)).astype(dtype)
        adam.step(flat, g)
        tp.grad = torch.tensor(g, dtype=tdtype)
        opt.step()
        np.testing.assert_allclose(flat, tp.detach().numpy(), rtol=tol, atol=tol)
    assert adam.step_count == 12
    assert flat.dtype == dtype
    st = opt.state[tp]
    np.testing.assert_allclose(adam.m, st["exp_avg"].numpy(), rtol=tol, atol=tol)
    np.testing.assert_allclose(adam.v, st["exp_avg_sq"].numpy(), rtol=tol, atol=tol)


def test_flat_adam_first_step_hand_value() -> None:
    # step 1: m_hat = g, v_hat = g^2 -> p -= lr * g / (|g| + eps)
    flat = np.array([1.0, -2.0])
    FlatAdam(2, lr=0.1, eps=1e-8, dtype=np.float64).step(flat, np.array([0.5, -3.0]))
    np.testing.assert_allclose(
        flat, [1.0 - 0.1 * 0.5 / (0.5 + 1e-8), -2.0 + 0.1 * 3.0 / (3.0 + 1e-8)], rtol=1e-15
    )


def test_flat_adam_state_round_trip_and_shape_check() -> None:
    rng = np.random.default_rng(1)
    a = FlatAdam(10, 1e-3, 1e-5, dtype=np.float64)
    pa = rng.normal(size=10)
    for _ in range(3):
        a.step(pa, rng.normal(size=10))
    b = FlatAdam(10, 1e-3, 1e-5, dtype=np.float64)
    b.load_state(a.state())
    pb = pa.copy()
    g = rng.normal(size=10)
    a.step(pa, g)
    b.step(pb, g)
    np.testing.assert_array_equal(pa, pb)
    with pytest.raises(ValueError, match="entries"):
        FlatAdam(11, 1e-3, 1e-5).load_state(a.state())


# --- the first minibatch: pi_new == pi_old ------------------------------------------------------
@pytest.mark.parametrize("kind", ["box", "discrete"])
@pytest.mark.parametrize("engine", ["fast", "autograd"])
@pytest.mark.parametrize(
    ("dtype", "tol"),
    # float32: the actor's numpy forward and the learner's differ by a few ulps of |logp| ~ 5
    # (ulp 4.8e-7), so the ratio is 1 to ~1e-6, not better
    [(torch.float64, 1e-12), (torch.float32, 1e-5)],
)
def test_first_minibatch_ratio_one_kl_zero(kind, engine, dtype, tol) -> None:
    spec = SPECS[kind]
    m = ActorCritic(spec, seed=4, dtype=dtype)
    flat = m.flat_numpy()
    flat += np.random.default_rng(0).normal(scale=0.2, size=flat.shape).astype(flat.dtype)
    pol = NumpyPolicy(spec, m.numpy_state())
    rng = np.random.default_rng(5)
    obs = rng.normal(size=(128, spec.obs_dim))
    a, lp, dp, v = pol.sample(obs, [rng] * 128)
    batch = Batch(obs, a, lp, dp, v, v + rng.normal(size=128), rng.normal(size=128))
    upd = make_updater(engine, m, UpdateSettings(epochs=2, minibatches=4, lr=1e-3))
    st = upd.update(batch, make_surrogate("truly-ppo"), np.random.default_rng(0))
    assert st.first_minibatch_ratio_dev < tol
    assert abs(st.first_minibatch_kl_max) < tol
    # ... and the update moved the policy afterwards
    assert st.ratio_max - st.ratio_min > 1e-3


# --- diagnostics ---------------------------------------------------------------------------------
SPEC1 = PolicySpec(obs_dim=1, action_kind="box", act_dim=1)


def _hand_case() -> tuple[Batch, np.ndarray, dict[str, np.ndarray]]:
    # pi_old = N(0, 1); pi_new = N(m, 1): ratio = exp(a m - m^2 / 2), kl = m^2 / 2
    m = np.array([0.0, 0.1, 0.5, 1.0, -0.6, 0.2, 0.1])
    a = np.array([0.7, 3.0, 0.0, 2.0, 1.0, -1.0, -3.0])
    adv = np.array([1.0, -1.0, 1.0, 1.0, 2.0, 0.5, 1.0])
    n = len(m)
    logp_old = -0.5 * a**2 - 0.5 * math.log(2 * math.pi)
    batch = Batch(
        obs=np.zeros((n, 1)),
        actions=a[:, None],
        logp_old=logp_old,
        dist_old=np.zeros((n, 2)),
        values_old=np.zeros(n),
        returns=np.array([1.0, 2.0, 3.0, 5.0, 1.0, 2.0, 3.0]),
        adv=adv,
    )
    dist_new = np.stack([m, np.zeros(n)], axis=1)
    ratio = np.exp(a * m - m**2 / 2)
    return batch, dist_new, {"ratio": ratio, "kl": m**2 / 2}


def test_diagnostics_hand_built_case() -> None:
    batch, dist_new, ref = _hand_case()
    # sample: r, kl, outside |r-1|>=.2, kl>=.03, r*A<A
    # 0: 1.000 .000  no  no   no
    # 1: 1.343 .005  yes no   yes (A<0)
    # 2: 0.882 .125  no  yes  yes
    # 3: 4.482 .500  yes yes  no
    # 4: 0.458 .180  yes yes  yes
    # 5: 0.803 .020  no  no   yes
    # 6: 0.737 .005  yes no   yes
    values_new = np.array([1.0, 2.0, 3.0, 4.0, 1.0, 2.0, 3.0])
    ppo = diagnostics(SPEC1, make_surrogate("ppo"), batch, dist_new, values_new)
    np.testing.assert_allclose(ppo["ratio"], ref["ratio"], rtol=1e-12)
    np.testing.assert_allclose(ppo["kl"], ref["kl"], rtol=1e-12, atol=1e-15)
    assert ppo["ratio_max"] == pytest.approx(math.exp(1.5))
    assert ppo["ratio_min"] == pytest.approx(math.exp(-0.78))
    assert ppo["ratio_mean"] == pytest.approx(ref["ratio"].mean())
    assert ppo["kl_max"] == pytest.approx(0.5)
    assert ppo["kl_mean"] == pytest.approx((ref["kl"]).mean())
    assert ppo["clip_fraction"] == pytest.approx(4 / 7)
    assert ppo["trust_region_fraction"] == pytest.approx(3 / 7)  # ppo: the default delta 0.03
    assert ppo["not_improved_fraction"] == pytest.approx(3 / 7)  # ratio-based: {1, 4, 6}
    assert ppo["entropy"] == pytest.approx(0.5 * (1 + math.log(2 * math.pi)))
    # explained variance of values [1,2,3,4,1,2,3] for returns [1,2,3,5,1,2,3]: hand-computed
    t = np.array([1.0, 2.0, 3.0, 5.0, 1.0, 2.0, 3.0])
    var_t = np.mean((t - t.mean()) ** 2)
    resid = t - values_new
    var_r = np.mean((resid - resid.mean()) ** 2)
    assert ppo["explained_variance"] == pytest.approx(1 - var_r / var_t)

    truly = diagnostics(SPEC1, make_surrogate("truly-ppo"), batch, dist_new, values_new)
    assert truly["clip_fraction"] == pytest.approx(4 / 7)  # eps 0.2 for every surrogate
    assert truly["trust_region_fraction"] == pytest.approx(3 / 7)
    assert truly["not_improved_fraction"] == pytest.approx(2 / 7)  # kl-based: {2, 4}
    # a larger delta moves samples out of the trust-region count
    tr = diagnostics(SPEC1, make_surrogate("tr-ppo", delta=0.15), batch, dist_new, values_new)
    assert tr["trust_region_fraction"] == pytest.approx(2 / 7)  # {3, 4}
    assert tr["not_improved_fraction"] == pytest.approx(1 / 7)  # {4}
    # ppo with eps 0.6 still counts clip_fraction with the diagnostic eps 0.2
    wide = diagnostics(SPEC1, make_surrogate("ppo", epsilon=0.6), batch, dist_new, values_new)
    assert wide["clip_fraction"] == pytest.approx(4 / 7)


def test_explained_variance_hand_values() -> None:
    assert explained_variance(np.array([1.0, 2, 3, 4]), np.array([1.0, 2, 3, 5])) == pytest.approx(
        32 / 35
    )
    assert explained_variance(np.array([1.0, 2.0]), np.array([1.0, 2.0])) == 1.0
    assert explained_variance(np.zeros(3), np.array([1.0, 2.0, 3.0])) == pytest.approx(
        1 - 1.0 / (2 / 3) * (2 / 3)
    )
    assert math.isnan(explained_variance(np.array([1.0, 2.0]), np.array([3.0, 3.0])))


@pytest.mark.parametrize("kind", ["box", "discrete"])
def test_update_diagnostics_use_final_parameters_over_whole_batch(kind: str) -> None:
    spec = SPECS[kind]
    batch = make_batch(spec)
    m = ActorCritic(spec, seed=0, dtype=torch.float64)
    st = FastUpdater(m, SETTINGS).update(batch, make_surrogate("ppo"), np.random.default_rng(0))
    x = torch.from_numpy(batch.obs)
    with torch.no_grad():
        out = m.pi(x)
        vals = m.value(x).numpy()
        if spec.is_box:
            new = Normal(out, m.log_std.exp().expand_as(out))
            dold = torch.from_numpy(batch.dist_old)
            old = Normal(dold[:, :2], dold[:, 2:].exp())
            logp = new.log_prob(torch.from_numpy(batch.actions)).sum(-1).numpy()
            kl = kl_divergence(old, new).sum(-1).numpy()
            ent = new.entropy().sum(-1).mean().item()
        else:
            new = Categorical(logits=out)
            logp = new.log_prob(torch.from_numpy(batch.actions)).numpy()
            kl = kl_divergence(Categorical(logits=torch.from_numpy(batch.dist_old)), new).numpy()
            ent = new.entropy().mean().item()
    ratio = np.exp(logp - batch.logp_old)
    assert st.ratio.shape == (N,)
    np.testing.assert_allclose(st.ratio, ratio, rtol=1e-10)
    np.testing.assert_allclose(st.kl, kl, rtol=1e-8, atol=1e-12)
    assert st.clip_fraction == pytest.approx(np.mean(np.abs(ratio - 1) >= 0.2))
    assert st.kl_mean == pytest.approx(kl.mean())
    assert st.entropy == pytest.approx(ent)
    ev = 1 - np.var(batch.returns - vals) / np.var(batch.returns)
    assert st.explained_variance == pytest.approx(ev)
    assert st.clip_fraction > 0.05
    rec = st.record()
    assert "ratio" not in rec
    assert "kl" not in rec
    assert all(isinstance(v, float) for v in rec.values())


# --- minibatches --------------------------------------------------------------------------------
def test_minibatch_indices_cover_each_sample_once_per_epoch() -> None:
    mbs = list(minibatch_indices(64, 4, 3, np.random.default_rng(0)))
    assert len(mbs) == 12
    for e in range(3):
        epoch = np.concatenate(mbs[4 * e : 4 * e + 4])
        assert all(len(mb) == 16 for mb in mbs[4 * e : 4 * e + 4])
        np.testing.assert_array_equal(np.sort(epoch), np.arange(64))
    # epochs are reshuffled
    assert not np.array_equal(np.concatenate(mbs[:4]), np.concatenate(mbs[4:8]))
    # the same seed, the same order (both engines rely on it)
    again = list(minibatch_indices(64, 4, 3, np.random.default_rng(0)))
    for x, y in zip(mbs, again, strict=True):
        np.testing.assert_array_equal(x, y)


def test_minibatch_indices_uneven_and_error() -> None:
    mbs = list(minibatch_indices(70, 4, 2, np.random.default_rng(1)))
    assert all(len(mb) == 17 for mb in mbs)
    for e in range(2):
        epoch = np.concatenate(mbs[4 * e : 4 * e + 4])
        assert len(np.unique(epoch)) == 68  # no sample twice; the remainder is dropped
    with pytest.raises(ValueError, match="cannot make"):
        list(minibatch_indices(3, 4, 1, np.random.default_rng(0)))


# --- optimiser state ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["box", "discrete"])
@pytest.mark.parametrize(
    ("first", "second"),
    [("fast", "fast"), ("autograd", "autograd"), ("fast", "autograd"), ("autograd", "fast")],
)
def test_optimizer_state_round_trip(kind: str, first: str, second: str) -> None:
    spec = SPECS[kind]
    s = UpdateSettings(epochs=2, minibatches=4, lr=3e-3)
    b1, b2 = make_batch(spec, seed=0), make_batch(spec, seed=1)
    sur = make_surrogate("ppo")
    # uninterrupted engine
    m0 = ActorCritic(spec, seed=0, dtype=torch.float64)
    u0 = make_updater(first, m0, s)
    rng0 = np.random.default_rng(9)
    u0.update(b1, sur, rng0)
    params_mid = m0.numpy_state()
    opt_mid = u0.optimizer_state()
    assert int(opt_mid["step"]) == 8
    rng_state = rng0.bit_generator.state
    u0.update(b2, sur, rng0)
    # restored engine (possibly of the other kind), fresh model of another seed
    m1 = ActorCritic(spec, seed=123, dtype=torch.float64)
    m1.load_numpy_state(params_mid)
    u1 = make_updater(second, m1, s)
    u1.load_optimizer_state(opt_mid)
    got = u1.optimizer_state()
    np.testing.assert_allclose(got["m"], opt_mid["m"], rtol=0, atol=0)
    np.testing.assert_allclose(got["v"], opt_mid["v"], rtol=0, atol=0)
    assert int(got["step"]) == 8
    rng1 = np.random.default_rng()
    rng1.bit_generator.state = rng_state
    u1.update(b2, sur, rng1)
    tol = 0.0 if first == second else 1e-8
    np.testing.assert_allclose(m1.flat_numpy(), m0.flat_numpy(), rtol=0, atol=tol)
    # without the moments the continuation differs: the test is sensitive to the state
    m2 = ActorCritic(spec, seed=123, dtype=torch.float64)
    m2.load_numpy_state(params_mid)
    rng2 = np.random.default_rng()
    rng2.bit_generator.state = rng_state
    make_updater(second, m2, s).update(b2, sur, rng2)
    assert np.abs(m2.flat_numpy() - m0.flat_numpy()).max() > 1e-5


def test_fresh_optimizer_state_is_zero() -> None:
    for engine in ("fast", "autograd"):
        u = make_updater(engine, ActorCritic(BOX, seed=0, dtype=torch.float64), SETTINGS)
        st = u.optimizer_state()
        assert int(st["step"]) == 0
        assert not st["m"].any()
        assert not st["v"].any()


def test_make_updater_unknown_engine() -> None:
    with pytest.raises(ValueError, match="unknown update engine 'jax'"):
        make_updater("jax", ActorCritic(BOX, seed=0), SETTINGS)


def test_batch_cast_keeps_integer_actions() -> None:
    b = make_batch(DISC)
    c = b.cast(np.float32)
    assert c.actions.dtype == np.int64
    assert c.obs.dtype == np.float32
    assert c.obs.flags.c_contiguous
    assert len(c) == N
    bb = make_batch(BOX).cast(np.float32)
    assert bb.actions.dtype == np.float32


# --- the Updater interface ----------------------------------------------------------------------
@pytest.mark.parametrize("engine", ["fast", "autograd"])
def test_engines_implement_the_updater_interface(engine: str) -> None:
    m = ActorCritic(BOX, seed=0, dtype=torch.float64)
    u = make_updater(engine, m, SETTINGS)
    assert isinstance(u, Updater)
    # parameters(): the model's flat buffer itself, not a copy
    p = u.parameters()
    assert np.shares_memory(p, m.flat_numpy())
    assert p.shape == (m.num_params,)
    # forward(): the model's outputs
    obs = np.random.default_rng(0).normal(size=(5, BOX.obs_dim))
    dist, values = u.forward(obs)
    with torch.no_grad():
        x = torch.from_numpy(obs)
        np.testing.assert_allclose(dist, m.dist_params(x).numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(values, m.value(x).numpy(), rtol=0, atol=1e-12)
    # lr: get/set, and the annealing schedule sets it with the value clip
    assert u.lr == SETTINGS.lr
    u.lr = 1e-4
    assert (u.lr, u.settings.lr, u.settings.value_clip) == (1e-4, 1e-4, SETTINGS.value_clip)
    u.set_schedule(2e-4, 0.1)
    assert (u.lr, u.settings.value_clip) == (2e-4, 0.1)


def test_the_learning_rate_reaches_each_engines_optimiser() -> None:
    """One step of the same gradient under lr and 2 lr: Adam's first step moves every parameter
    by ~lr, so the change doubles (a setter that missed the optimiser would not)."""
    for engine in ("fast", "autograd"):
        moved = []
        for lr in (1e-3, 2e-3):
            m = ActorCritic(BOX, seed=0, dtype=torch.float64)
            before = m.flat_numpy().copy()
            u = make_updater(engine, m, UpdateSettings(epochs=1, minibatches=1, lr=5.0))
            u.lr = lr
            u.update(make_batch(BOX, seed=2), make_surrogate("ppo"), np.random.default_rng(0))
            moved.append(np.abs(m.flat_numpy() - before).max())
        assert moved[1] == pytest.approx(2 * moved[0], rel=1e-6)
        assert moved[0] == pytest.approx(1e-3, rel=1e-3)
