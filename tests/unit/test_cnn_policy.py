"""The Atari policy (issue 13): the Nature CNN against a torch reference written out here, its
parameter layout and init, the actors' batched inference, and the torch engine's update of it
(in place and through a device copy, the GPU path run on the CPU)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from trulyppo.policy import (
    ActorCritic,
    PolicySpec,
    TorchPolicy,
    inference_policy,
    sample_categorical,
)
from trulyppo.surrogates import make_surrogate
from trulyppo.update import AutogradUpdater, Batch, UpdateSettings, make_updater

FRAMES = (4, 84, 84)
SPEC = PolicySpec(math.prod(FRAMES), "discrete", 4, obs_shape=FRAMES)


def _reference(state: dict[str, np.ndarray]) -> tuple[nn.Module, nn.Module, nn.Module]:
    """The Nature CNN as Mnih et al. (2015) / the baselines' ``nature_cnn`` define it, built
    layer by layer with plain torch and loaded with the policy's weights."""
    trunk = nn.Sequential(
        nn.Conv2d(4, 32, 8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(64 * 7 * 7, 512),
        nn.ReLU(),
    )
    pi, v = nn.Linear(512, 4), nn.Linear(512, 1)
    for mod, prefix in ((trunk, "trunk."), (pi, "pi."), (v, "v.")):
        own = {
            k[len(prefix) :]: torch.from_numpy(a) for k, a in state.items() if k.startswith(prefix)
        }
        mod.load_state_dict(own)
    return trunk, pi, v


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, *FRAMES), dtype=np.uint8)


def test_forward_equals_the_torch_reference() -> None:
    model = ActorCritic(SPEC, seed=3)
    trunk, pi, v = _reference(model.numpy_state())
    x = _frames(5)
    with torch.no_grad():
        h = trunk(torch.from_numpy(x).float() / 255.0)
        want_logits, want_v = pi(h).numpy(), v(h).squeeze(-1).numpy()
        logits, values = model.heads(torch.from_numpy(x))
        # the flattened wire layout [N, C*H*W] is the same input
        flat_logits = model.dist_params(torch.from_numpy(x.reshape(5, -1)))
    np.testing.assert_allclose(logits.numpy(), want_logits, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(values.numpy(), want_v, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(flat_logits.numpy(), logits.numpy())
    # the actors' inference is the same network
    got_l, got_v = TorchPolicy(SPEC, model.numpy_state()).forward(x)
    np.testing.assert_array_equal(got_l, logits.numpy())
    np.testing.assert_array_equal(got_v, values.numpy())


def test_layout_init_and_state_check() -> None:
    model = ActorCritic(SPEC, seed=0)
    shapes = {k: tuple(a.shape) for k, a in model.numpy_state().items()}
    assert shapes == SPEC.state_shapes()
    assert shapes["trunk.7.weight"] == (512, 3136)
    # conv 8224 + 32832 + 36928, fc 1606144, heads 2052 + 513 (hand-summed)
    assert model.num_params == 1_686_693
    st = model.numpy_state()
    SPEC.check_state(st)
    # orthogonal init, gain sqrt(2) in the trunk, 0.01 policy head, 1 value head; zero biases
    w = st["trunk.7.weight"].astype(np.float64)  # (512, 3136): orthonormal rows * gain
    np.testing.assert_allclose(w @ w.T, 2.0 * np.eye(512), atol=1e-4)
    p = st["pi.weight"].astype(np.float64)
    np.testing.assert_allclose(p @ p.T, 1e-4 * np.eye(4), atol=1e-8)
    assert np.linalg.norm(st["v.weight"]) == pytest.approx(1.0, rel=1e-6)
    for k, a in st.items():
        if k.endswith("bias"):
            assert not a.any(), k
    # different seeds, different nets; the same seed, the same net
    assert not np.array_equal(ActorCritic(SPEC, seed=1).flat_numpy(), model.flat_numpy())
    np.testing.assert_array_equal(ActorCritic(SPEC, seed=0).flat_numpy(), model.flat_numpy())
    bad = dict(st)
    bad["trunk.0.weight"] = np.zeros((32, 4, 8, 7), np.float32)
    with pytest.raises(ValueError, match=r"trunk\.0\.weight"):
        SPEC.check_state(bad)


def test_spec_rules() -> None:
    with pytest.raises(ValueError, match="Discrete"):
        PolicySpec(math.prod(FRAMES), "box", 2, obs_shape=FRAMES)
    with pytest.raises(ValueError, match="obs_dim"):
        PolicySpec(100, "discrete", 4, obs_shape=FRAMES)
    with pytest.raises(ValueError, match="too small"):
        PolicySpec(4 * 20 * 20, "discrete", 4, obs_shape=(4, 20, 20))
    assert isinstance(inference_policy(SPEC, ActorCritic(SPEC).numpy_state()), TorchPolicy)


def test_batched_sampling_never_changes_a_draw() -> None:
    """Each env draws from its own generator: four envs in one forward act as four alone."""
    policy = TorchPolicy(SPEC, ActorCritic(SPEC, seed=2).numpy_state())
    x = _frames(4, seed=1)
    together = policy.sample(x, [np.random.default_rng([7, i]) for i in range(4)])
    for i in range(4):
        alone = policy.sample(x[i : i + 1], [np.random.default_rng([7, i])])
        assert together[0][i] == alone[0][0]
        assert together[1][i] == pytest.approx(alone[1][0], abs=1e-6)
    actions, logp, logits, values = together
    assert actions.dtype == np.int64
    assert logits.shape == (4, 4)
    assert values.shape == (4,)
    lsm = torch.log_softmax(torch.from_numpy(logits), -1).numpy()
    np.testing.assert_allclose(logp, lsm[np.arange(4), actions], atol=1e-6)
    assert policy.greedy(x[0]) == int(logits[0].argmax())


def test_sample_categorical_inverse_cdf_hand_computed() -> None:
    # probabilities (0.1, 0.2, 0.7): u = 0.05 -> 0, u = 0.25 -> 1, u = 0.95 -> 2
    logits = np.log(np.array([[0.1, 0.2, 0.7]] * 3))

    class U:
        def __init__(self, u: float):
            self.u = u

        def random(self) -> float:
            return self.u

    actions, logp = sample_categorical(logits, [U(0.05), U(0.25), U(0.95)])  # type: ignore[list-item]
    assert actions.tolist() == [0, 1, 2]
    np.testing.assert_allclose(logp, np.log([0.1, 0.2, 0.7]))


def _batch(model: ActorCritic, n: int = 64) -> Batch:
    rng = np.random.default_rng(0)
    obs = _frames(n).reshape(n, -1)
    with torch.no_grad():
        logits, values = model.heads(torch.from_numpy(obs))
    actions = rng.integers(0, 4, n)
    logp = torch.log_softmax(logits, -1).numpy()[np.arange(n), actions]
    return Batch(
        obs=obs,
        actions=actions,
        logp_old=logp,
        dist_old=logits.numpy(),
        values_old=values.numpy(),
        returns=rng.standard_normal(n),
        adv=rng.standard_normal(n),
    )


SETTINGS = UpdateSettings(epochs=2, minibatches=4, lr=2.5e-4, ent_coef=0.01, value_clip=0.1)


def test_the_cnn_trains_with_the_torch_engine_only() -> None:
    model = ActorCritic(SPEC)
    with pytest.raises(ValueError, match="autograd"):
        make_updater("fast", model, SETTINGS)
    upd = make_updater("autograd", model, SETTINGS)
    before = model.flat_numpy().copy()
    batch = _batch(model)
    assert batch.cast(np.float32).obs.dtype == np.uint8  # frames are never copied to floats
    stats = upd.update(
        batch, make_surrogate("truly-ppo", delta=0.0008, alpha=20.0), np.random.default_rng(1)
    )
    assert not np.array_equal(model.flat_numpy(), before)
    # the first minibatch sees pi_old == pi_new; the whole-batch diagnostics are finite
    assert stats.first_minibatch_ratio_dev < 1e-5
    assert np.isfinite([stats.kl_max, stats.entropy, stats.value_loss]).all()
    assert stats.entropy == pytest.approx(math.log(4), abs=0.01)


def test_the_device_copy_path_matches_training_in_place() -> None:
    """The GPU path (a copy of the model trained elsewhere, copied back after the update, the
    optimiser state read from the copy) forced on the CPU: the same numbers as in place."""
    sur = make_surrogate("ppo", epsilon=0.1)
    a, b = ActorCritic(SPEC, seed=4), ActorCritic(SPEC, seed=4)
    in_place = AutogradUpdater(a, SETTINGS)
    copied = AutogradUpdater(b, SETTINGS, device_copy=True)
    assert copied.net is not b
    assert in_place.net is a
    batch = _batch(a)
    sa = in_place.update(batch, sur, np.random.default_rng(5))
    sb = copied.update(batch, sur, np.random.default_rng(5))
    np.testing.assert_array_equal(a.flat_numpy(), b.flat_numpy())
    assert sa.kl_max == sb.kl_max
    assert sa.policy_loss == sb.policy_loss
    oa, ob = in_place.optimizer_state(), copied.optimizer_state()
    for k in ("m", "v", "step"):
        np.testing.assert_array_equal(oa[k], ob[k])
    # a checkpoint load writes the host buffer: load_parameters refreshes the copy
    fresh = ActorCritic(SPEC, seed=9)
    b.load_numpy_state(fresh.numpy_state())
    copied.load_parameters()
    copied.load_optimizer_state(oa)
    np.testing.assert_array_equal(
        torch.cat([p.detach().reshape(-1) for p in copied.net.parameters()]).numpy(),
        fresh.flat_numpy(),
    )


def test_new_weights_reuse_the_actors_network() -> None:
    """An actor swaps weights every version: the CNN is reused (no ~0.2-0.4 s of init), and
    acts exactly as one built from those weights; another dtype gets a new network."""
    a, b = ActorCritic(SPEC, seed=1).numpy_state(), ActorCritic(SPEC, seed=2).numpy_state()
    first = inference_policy(SPEC, a)
    again = inference_policy(SPEC, b, previous=first)
    assert again is first
    x = _frames(3, seed=4)
    for got, want in zip(again.forward(x), TorchPolicy(SPEC, b).forward(x), strict=True):
        np.testing.assert_array_equal(got, want)
    b64 = {k: v.astype(np.float64) for k, v in b.items()}
    assert inference_policy(SPEC, b64, previous=first) is not first
