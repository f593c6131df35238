"""The update: E epochs x M minibatches of Adam on -mean(L_t) + vf_coef * value loss, then the
paper's diagnostics over the whole batch with the final parameters (SPEC.md "Diagnostics").

Two engines compute the same thing:

- ``FastUpdater`` (default): the forward AND backward pass of the two small MLPs written out in
  numpy, the surrogate's hand-written ``grad``, global grad-norm clipping and Adam on one flat
  parameter buffer. At 64-sample minibatches a torch op costs more in dispatch than in
  arithmetic; these loops do ~100 numpy calls per minibatch and no host syncs.
- ``AutogradUpdater``: the reference. torch autograd through ``Surrogate.objective``,
  ``clip_grad_norm_`` and ``torch.optim.Adam``. Tests hold the fast engine to it (float64,
  1e-8), and it stays selectable (``engine: autograd``).

Both draw minibatches from the same ``numpy.random.Generator`` sequence, so with one seed they
visit the samples in the same order.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from trulyppo import distributions as D
from trulyppo.policy import ActorCritic, PolicySpec, entropy, kl_divergence, log_prob
from trulyppo.surrogates import Surrogate

#: clip_fraction and the ratio-based not_improved_fraction use eps = 0.2 for every surrogate, so
#: runs of different surrogates compare (SPEC.md "Diagnostics")
DIAG_EPSILON = 0.2


@dataclass(frozen=True)
class UpdateSettings:
    """Optimisation hyperparameters of one update (SPEC.md MuJoCo defaults)."""

    #: passes over the batch
    epochs: int = 10
    #: minibatches per epoch
    minibatches: int = 32
    #: Adam learning rate
    lr: float = 3e-4
    #: Adam epsilon
    adam_eps: float = 1e-5
    #: global gradient-norm clip over policy and value parameters
    max_grad_norm: float = 0.5
    #: weight of the clipped value loss
    vf_coef: float = 0.5
    #: weight of the entropy bonus
    ent_coef: float = 0.0
    #: PPO2 value clip range
    value_clip: float = 0.2


@dataclass
class Batch:
    """One update's samples, flattened over time and envs (N = T * envs)."""

    #: normalised observations (with the behaviour policy's normaliser state) [N, obs_dim]
    obs: np.ndarray
    actions: np.ndarray  # [N, act_dim] or [N]
    #: behaviour log-probs, recorded at sampling time [N]
    logp_old: np.ndarray
    #: behaviour distribution parameters [N, P]
    dist_old: np.ndarray
    #: behaviour value estimates [N]
    values_old: np.ndarray
    #: value targets, GAE advantages + values [N]
    returns: np.ndarray
    #: advantages, normalised over the whole batch [N]
    adv: np.ndarray

    def __len__(self) -> int:
        return int(self.adv.shape[0])

    def cast(self, dtype: np.dtype | type) -> Batch:
        act = self.actions if self.actions.dtype.kind in "iu" else self.actions.astype(dtype)
        return Batch(
            obs=np.ascontiguousarray(self.obs, dtype=dtype),
            actions=act,
            logp_old=self.logp_old.astype(dtype),
            dist_old=self.dist_old.astype(dtype),
            values_old=self.values_old.astype(dtype),
            returns=self.returns.astype(dtype),
            adv=self.adv.astype(dtype),
        )


@dataclass(frozen=True)
class UpdateStats:
    """What one update measured. The diagnostics use the final parameters over the whole batch."""

    ratio_max: float
    ratio_min: float
    ratio_mean: float
    clip_fraction: float
    kl_max: float
    kl_mean: float
    trust_region_fraction: float
    not_improved_fraction: float
    entropy: float
    explained_variance: float
    #: means over the update's minibatch steps
    policy_loss: float
    value_loss: float
    mask_fraction: float
    grad_norm: float
    #: max |ratio - 1| and max KL on the first minibatch (0 up to rounding: pi_old == pi_new)
    first_minibatch_ratio_dev: float
    first_minibatch_kl_max: float
    #: per-sample ratio and KL of the diagnostics pass, for the metrics histograms
    ratio: np.ndarray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))
    kl: np.ndarray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))

    def record(self) -> dict[str, float]:
        """The scalar fields, for updates.jsonl."""
        d = asdict(self)
        d.pop("ratio")
        d.pop("kl")
        return {k: float(v) for k, v in d.items()}


def minibatch_indices(
    n: int, minibatches: int, epochs: int, rng: np.random.Generator
) -> Iterator[np.ndarray]:
    """Per epoch a fresh permutation, cut into ``minibatches`` equal slices."""
    size = n // minibatches
    if size < 1:
        raise ValueError(f"batch of {n} samples cannot make {minibatches} minibatches")
    for _ in range(epochs):
        perm = rng.permutation(n)
        for i in range(minibatches):
            yield perm[i * size : (i + 1) * size]


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """1 - Var[target - pred] / Var[target]; NaN when the targets are constant."""
    var = float(np.var(target))
    return float("nan") if var == 0.0 else 1.0 - float(np.var(target - pred)) / var


def diagnostics(
    spec: PolicySpec,
    surrogate: Surrogate,
    batch: Batch,
    dist_new: np.ndarray,
    values_new: np.ndarray,
) -> dict[str, float | np.ndarray]:
    """SPEC.md "Diagnostics" from the final parameters' outputs over the whole batch."""
    logp_new = log_prob(spec, dist_new, batch.actions)
    ratio = np.exp(logp_new - batch.logp_old)
    kl = kl_divergence(spec, batch.dist_old, dist_new)
    adv = batch.adv
    outside = np.abs(ratio - 1.0) >= DIAG_EPSILON
    in_tr = kl >= surrogate.diagnostic_delta
    violated = in_tr if surrogate.constraint == "kl" else outside
    return {
        "ratio_max": float(ratio.max()),
        "ratio_min": float(ratio.min()),
        "ratio_mean": float(ratio.mean()),
        "clip_fraction": float(outside.mean()),
        "kl_max": float(kl.max()),
        "kl_mean": float(kl.mean()),
        "trust_region_fraction": float(in_tr.mean()),
        "not_improved_fraction": float(((ratio * adv < adv) & violated).mean()),
        "entropy": float(np.mean(entropy(spec, dist_new))),
        "explained_variance": explained_variance(values_new, batch.returns),
        "ratio": ratio,
        "kl": kl,
    }


class FlatAdam:
    """torch.optim.Adam's arithmetic (no weight decay, no amsgrad) on one flat numpy buffer."""

    def __init__(
        self,
        size: int,
        lr: float,
        eps: float,
        betas: tuple[float, float] = (0.9, 0.999),
        dtype: np.dtype | type = np.float32,
    ):
        self.lr, self.eps = lr, eps
        self.beta1, self.beta2 = betas
        self.m = np.zeros(size, dtype)
        self.v = np.zeros(size, dtype)
        self.step_count = 0
        self._tmp = np.zeros(size, dtype)

    def step(self, params: np.ndarray, grad: np.ndarray) -> None:
        self.step_count += 1
        b1, b2 = self.beta1, self.beta2
        m, v, tmp = self.m, self.v, self._tmp
        # m = b1 m + (1-b1) g ; v = b2 v + (1-b2) g^2
        m *= b1
        np.multiply(grad, 1.0 - b1, out=tmp)
        m += tmp
        v *= b2
        np.multiply(grad, grad, out=tmp)
        tmp *= 1.0 - b2
        v += tmp
        bc1 = 1.0 - b1**self.step_count
        bc2_sqrt = math.sqrt(1.0 - b2**self.step_count)
        # p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps)
        np.sqrt(v, out=tmp)
        tmp /= bc2_sqrt
        tmp += self.eps
        np.divide(m, tmp, out=tmp)
        tmp *= -self.lr / bc1
        params += tmp

    def state(self) -> dict[str, np.ndarray]:
        return {"m": self.m.copy(), "v": self.v.copy(), "step": np.array(self.step_count)}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        m, v = np.asarray(state["m"]), np.asarray(state["v"])
        if m.shape != self.m.shape or v.shape != self.v.shape:
            raise ValueError(
                f"optimiser state has {m.shape[0]} entries, expected {self.m.shape[0]}"
            )
        self.m[:] = m
        self.v[:] = v
        self.step_count = int(np.asarray(state["step"]))


class _Layer:
    """Numpy views of one Linear layer's weight/bias and of their gradients."""

    __slots__ = ("b", "gb", "gw", "w")

    def __init__(
        self,
        flat: np.ndarray,
        grad: np.ndarray,
        layout: Mapping[str, tuple[int, tuple[int, ...]]],
        name: str,
    ):
        off, shape = layout[name + ".weight"]
        n = shape[0] * shape[1]
        self.w = flat[off : off + n].reshape(shape)
        self.gw = grad[off : off + n].reshape(shape)
        boff, bshape = layout[name + ".bias"]
        self.b = flat[boff : boff + bshape[0]]
        self.gb = grad[boff : boff + bshape[0]]


def _layers(model: ActorCritic, flat: np.ndarray, grad: np.ndarray, prefix: str) -> list[_Layer]:
    mlp = getattr(model, prefix)
    names = [f"{prefix}.{i}" for i, m in enumerate(mlp) if isinstance(m, torch.nn.Linear)]
    return [_Layer(flat, grad, model.layout, n) for n in names]


def _forward(layers: list[_Layer], x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """tanh MLP forward; returns the output and the inputs of every layer (for backward)."""
    acts = [x]
    h = x
    last = len(layers) - 1
    for i, layer in enumerate(layers):
        h = h @ layer.w.T
        h += layer.b
        if i < last:
            np.tanh(h, out=h)
            acts.append(h)
    return h, acts


def _backward(layers: list[_Layer], acts: list[np.ndarray], g_out: np.ndarray) -> None:
    """Backprop g_out = dloss/doutput; writes every layer's gradient into the flat grad buffer."""
    g = g_out
    for i in range(len(layers) - 1, -1, -1):
        layer = layers[i]
        np.matmul(g.T, acts[i], out=layer.gw)
        np.sum(g, axis=0, out=layer.gb)
        if i > 0:
            g = g @ layer.w
            h = acts[i]
            g *= 1.0 - h * h  # tanh'


class FastUpdater:
    """Hand-written forward/backward + flat Adam (see the module docstring)."""

    def __init__(self, model: ActorCritic, settings: UpdateSettings):
        self.model = model
        self.spec = model.spec
        self.settings = settings
        self.flat = model.flat_numpy()
        self.dtype = self.flat.dtype
        self.grad = np.zeros_like(self.flat)
        self.pi = _layers(model, self.flat, self.grad, "pi")
        self.v = _layers(model, self.flat, self.grad, "v")
        if self.spec.is_box:
            off, shape = model.layout["log_std"]
            self.log_std = self.flat[off : off + shape[0]]
            self.g_log_std = self.grad[off : off + shape[0]]
        self.adam = FlatAdam(self.flat.size, settings.lr, settings.adam_eps, dtype=self.dtype)

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dist params [N, P], values [N]) with the current parameters."""
        out, _ = _forward(self.pi, obs)
        if self.spec.is_box:
            out = np.concatenate([out, np.broadcast_to(self.log_std, out.shape)], axis=-1)
        v, _ = _forward(self.v, obs)
        return out, v[:, 0]

    def _policy_grad(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        logp_old: np.ndarray,
        dist_old: np.ndarray,
        adv: np.ndarray,
        surrogate: Surrogate,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Forward + backward of the policy loss; returns (ratio, kl, objective, mask fraction)."""
        B = obs.shape[0]
        ent_coef = self.settings.ent_coef
        out, acts = _forward(self.pi, obs)
        if self.spec.is_box:
            d = self.spec.act_dim
            log_std = self.log_std
            inv_std = np.exp(-log_std)
            z = (actions - out) * inv_std
            logp = -0.5 * (z * z).sum(-1) - log_std.sum() - 0.5 * d * D.LOG_2PI
            ratio = np.exp(logp - logp_old)
            mu_old, ls_old = dist_old[:, :d], dist_old[:, d:]
            var_ratio = np.exp(2.0 * (ls_old - log_std))
            dmu = (out - mu_old) * inv_std  # (mu_new - mu_old) / std_new
            kl = (log_std - ls_old + 0.5 * (var_ratio + dmu * dmu) - 0.5).sum(-1)
            dL_dr, dL_dkl = surrogate.grad(ratio, adv, kl)
            # loss = -mean(L_t): dloss/dlogp = -dL/dr * r / B ; dloss/dkl = -dL/dkl / B
            g_logp = (dL_dr * ratio) * (-1.0 / B)
            g_kl = dL_dkl * (-1.0 / B)
            gl = g_logp[:, None]
            gk = g_kl[:, None]
            # dlogp/dmu = z/std ; dkl/dmu = (mu-mu_old)/std^2
            g_mu = (gl * z + gk * dmu) * inv_std
            # dlogp/dlogstd = z^2 - 1 ; dkl/dlogstd = 1 - var_ratio - dmu^2 ; dH/dlogstd = 1
            g_ls = (gl * (z * z - 1.0) + gk * (1.0 - var_ratio - dmu * dmu)).sum(0)
            self.g_log_std[:] = g_ls - ent_coef
            _backward(self.pi, acts, g_mu)
        else:
            n = self.spec.act_dim
            logp_all = out - D._logsumexp(out)[:, None]
            p = np.exp(logp_all)
            idx = np.arange(B)
            a = actions.astype(np.int64)
            logp = logp_all[idx, a]
            ratio = np.exp(logp - logp_old)
            lp_old = dist_old - D._logsumexp(dist_old)[:, None]
            p_old = np.exp(lp_old)
            kl = (p_old * (lp_old - logp_all)).sum(-1)
            dL_dr, dL_dkl = surrogate.grad(ratio, adv, kl)
            g_logp = (dL_dr * ratio) * (-1.0 / B)
            g_kl = dL_dkl * (-1.0 / B)
            # dlogp/dz = onehot - p ; dkl/dz = p - p_old ; dH/dz = -p (log p + H)
            g_z = -g_logp[:, None] * p
            g_z[idx, a] += g_logp
            g_z += g_kl[:, None] * (p - p_old)
            if ent_coef:
                H = -(p * logp_all).sum(-1)
                g_z += (ent_coef / B) * p * (logp_all + H[:, None])
            assert g_z.shape[1] == n
            _backward(self.pi, acts, g_z)
        out_eval = surrogate.evaluate(ratio, adv, kl)
        return ratio, kl, out_eval.objective, float(out_eval.mask_fraction)

    def _value_grad(self, obs: np.ndarray, values_old: np.ndarray, returns: np.ndarray) -> float:
        """Forward + backward of vf_coef * mean(max((v-R)^2, (v_clip-R)^2)); returns the loss."""
        s = self.settings
        B = obs.shape[0]
        out, acts = _forward(self.v, obs)
        v = out[:, 0]
        dv = v - values_old
        dv_clip = np.clip(dv, -s.value_clip, s.value_clip)
        err = v - returns
        err_clip = values_old + dv_clip - returns
        l1, l2 = err * err, err_clip * err_clip
        use_unclipped = l1 >= l2
        # torch.clamp passes gradient on the closed interval [-c, c]
        inside = np.abs(dv) <= s.value_clip
        g = np.where(use_unclipped, err, np.where(inside, err_clip, 0.0))
        g *= 2.0 * s.vf_coef / B
        _backward(self.v, acts, g[:, None].astype(self.dtype, copy=False))
        return float(np.maximum(l1, l2).mean())

    def update(self, batch: Batch, surrogate: Surrogate, rng: np.random.Generator) -> UpdateStats:
        s = self.settings
        b = batch.cast(self.dtype)
        pl_sum = vl_sum = mf_sum = gn_sum = 0.0
        steps = 0
        first_dev = first_kl = 0.0
        for idx in minibatch_indices(len(b), s.minibatches, s.epochs, rng):
            ratio, kl, obj, mf = self._policy_grad(
                b.obs[idx], b.actions[idx], b.logp_old[idx], b.dist_old[idx], b.adv[idx], surrogate
            )
            vl = self._value_grad(b.obs[idx], b.values_old[idx], b.returns[idx])
            gnorm = float(np.sqrt(np.dot(self.grad, self.grad)))
            coef = s.max_grad_norm / (gnorm + 1e-6)
            if coef < 1.0:
                self.grad *= coef
            self.adam.step(self.flat, self.grad)
            if steps == 0:
                first_dev = float(np.abs(ratio - 1.0).max())
                first_kl = float(kl.max())
            pl_sum -= float(obj.mean())
            vl_sum += vl
            mf_sum += mf
            gn_sum += gnorm
            steps += 1
        dist_new, values_new = self.forward(b.obs)
        diag = diagnostics(
            self.spec,
            surrogate,
            _as64(b),
            dist_new.astype(np.float64),
            values_new.astype(np.float64),
        )
        return _stats(
            diag,
            pl_sum / steps,
            vl_sum / steps,
            mf_sum / steps,
            gn_sum / steps,
            first_dev,
            first_kl,
        )

    def optimizer_state(self) -> dict[str, np.ndarray]:
        return self.adam.state()

    def load_optimizer_state(self, state: Mapping[str, np.ndarray]) -> None:
        self.adam.load_state(state)


def _as64(b: Batch) -> Batch:
    return b.cast(np.float64)


def _stats(
    diag: Mapping[str, float | np.ndarray],
    pl: float,
    vl: float,
    mf: float,
    gn: float,
    first_dev: float,
    first_kl: float,
) -> UpdateStats:
    scalars = {k: float(v) for k, v in diag.items() if k not in ("ratio", "kl")}
    return UpdateStats(
        **scalars,
        policy_loss=pl,
        value_loss=vl,
        mask_fraction=mf,
        grad_norm=gn,
        first_minibatch_ratio_dev=first_dev,
        first_minibatch_kl_max=first_kl,
        ratio=np.asarray(diag["ratio"]),
        kl=np.asarray(diag["kl"]),
    )


class AutogradUpdater:
    """The reference: torch autograd, ``clip_grad_norm_`` and ``torch.optim.Adam``."""

    def __init__(self, model: ActorCritic, settings: UpdateSettings):
        self.model = model
        self.spec = model.spec
        self.settings = settings
        self.opt = torch.optim.Adam(
            model.parameters(), lr=settings.lr, eps=settings.adam_eps, foreach=False
        )

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            x = torch.from_numpy(np.asarray(obs, dtype=self.model.flat.numpy().dtype))
            return self.model.dist_params(x).numpy(), self.model.value(x).numpy()

    def update(self, batch: Batch, surrogate: Surrogate, rng: np.random.Generator) -> UpdateStats:
        s = self.settings
        dtype = self.model.flat.numpy().dtype
        b = batch.cast(dtype)
        t = {
            k: torch.from_numpy(np.asarray(getattr(b, k)))
            for k in ("obs", "actions", "logp_old", "dist_old", "values_old", "returns", "adv")
        }
        params = list(self.model.parameters())
        pl_sum = vl_sum = mf_sum = gn_sum = 0.0
        steps = 0
        first_dev = first_kl = 0.0
        for idx_np in minibatch_indices(len(b), s.minibatches, s.epochs, rng):
            idx = torch.from_numpy(idx_np)
            obs = t["obs"][idx]
            dist_new = self.model.dist_params(obs)
            logp = log_prob(self.spec, dist_new, t["actions"][idx])
            ratio = torch.exp(logp - t["logp_old"][idx])
            kl = kl_divergence(self.spec, t["dist_old"][idx], dist_new)
            adv = t["adv"][idx]
            out = surrogate.evaluate(ratio, adv, kl)
            policy_loss = -out.objective.mean()
            v = self.model.value(obs)
            v_old, ret = t["values_old"][idx], t["returns"][idx]
            v_clip = v_old + torch.clamp(v - v_old, -s.value_clip, s.value_clip)
            value_loss = torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
            ent = entropy(self.spec, dist_new).mean()
            loss = policy_loss + s.vf_coef * value_loss - s.ent_coef * ent
            self.opt.zero_grad(set_to_none=False)
            loss.backward()
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, s.max_grad_norm))
            self.opt.step()
            if steps == 0:
                first_dev = float((ratio.detach() - 1.0).abs().max())
                first_kl = float(kl.detach().max())
            pl_sum += float(policy_loss.detach())
            vl_sum += float(value_loss.detach())
            mf_sum += float(out.mask_fraction)
            gn_sum += gnorm
            steps += 1
        dist_np, values_np = self.forward(b.obs)
        diag = diagnostics(
            self.spec, surrogate, _as64(b), dist_np.astype(np.float64), values_np.astype(np.float64)
        )
        return _stats(
            diag,
            pl_sum / steps,
            vl_sum / steps,
            mf_sum / steps,
            gn_sum / steps,
            first_dev,
            first_kl,
        )

    def optimizer_state(self) -> dict[str, np.ndarray]:
        """Adam's moments flattened in the model's layout, the same format as FlatAdam."""
        n = self.model.num_params
        dtype = self.model.flat.numpy().dtype
        m, v = np.zeros(n, dtype), np.zeros(n, dtype)
        step = 0
        for (_name, (off, shape)), p in zip(
            self.model.layout.items(), self.model.parameters(), strict=True
        ):
            st = self.opt.state.get(p)
            if st:
                size = int(np.prod(shape))
                m[off : off + size] = st["exp_avg"].reshape(-1).numpy()
                v[off : off + size] = st["exp_avg_sq"].reshape(-1).numpy()
                step = int(st["step"])
        return {"m": m, "v": v, "step": np.array(step)}

    def load_optimizer_state(self, state: Mapping[str, np.ndarray]) -> None:
        step = int(np.asarray(state["step"]))
        self.opt.state.clear()
        if step == 0:
            return
        m, v = np.asarray(state["m"]), np.asarray(state["v"])
        for (_name, (off, shape)), p in zip(
            self.model.layout.items(), self.model.parameters(), strict=True
        ):
            size = int(np.prod(shape))
            self.opt.state[p] = {
                "step": torch.tensor(float(step)),
                "exp_avg": torch.from_numpy(m[off : off + size].reshape(shape).copy()),
                "exp_avg_sq": torch.from_numpy(v[off : off + size].reshape(shape).copy()),
            }


Updater = FastUpdater | AutogradUpdater
ENGINES: dict[str, type[FastUpdater] | type[AutogradUpdater]] = {
    "fast": FastUpdater,
    "autograd": AutogradUpdater,
}


def make_updater(
    name: str, model: ActorCritic, settings: UpdateSettings
) -> FastUpdater | AutogradUpdater:
    """An update engine by name: 'fast' (default) or 'autograd' (the reference)."""
    if name not in ENGINES:
        raise ValueError(f"unknown update engine {name!r}; choose one of {sorted(ENGINES)}")
    return ENGINES[name](model, settings)
