"""The fast engine: the forward AND backward pass of the two small MLPs written out in numpy,
the surrogate's hand-written ``grad``, global grad-norm clipping and Adam on one flat parameter
buffer. At 64-sample minibatches a torch op costs more in dispatch than in arithmetic; these
loops do ~100 numpy calls per minibatch and no host syncs. Held to the autograd reference in
float64 to 1e-8 (tests/unit/test_update.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from trulyppo import distributions as D
from trulyppo.policy import ActorCritic
from trulyppo.surrogates import Surrogate
from trulyppo.update_base import Batch, Updater, UpdateSettings, UpdateStats, final_stats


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

    def step(self, params: np.ndarray, grad: np.ndarray, scale: float = 1.0) -> None:
        """One Adam step on the gradient ``scale * grad`` (``scale``: the grad-norm clip
        coefficient, folded into the moment updates instead of a pass over ``grad``)."""
        self.step_count += 1
        b1, b2 = self.beta1, self.beta2
        m, v, tmp = self.m, self.v, self._tmp
        # m = b1 m + (1-b1) g ; v = b2 v + (1-b2) g^2
        m *= b1
        np.multiply(grad, (1.0 - b1) * scale, out=tmp)
        m += tmp
        v *= b2
        np.multiply(grad, grad, out=tmp)
        tmp *= (1.0 - b2) * (scale * scale)
        v += tmp
        bc1 = 1.0 - b1**self.step_count
        bc2_sqrt = math.sqrt(1.0 - b2**self.step_count)
        # p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps)
        #    = lr*sqrt(bc2)/bc1 * m / (sqrt(v) + eps*sqrt(bc2))   (one pass fewer)
        np.sqrt(v, out=tmp)
        tmp += self.eps * bc2_sqrt
        np.divide(m, tmp, out=tmp)
        tmp *= -self.lr * bc2_sqrt / bc1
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
    """Numpy views of one Linear layer's weight/bias and of their gradients.

    ``wt`` is ``w.T`` for the forward pass ``x @ wt``. For the larger layers it is a
    C-contiguous copy (``refresh()`` after every parameter change): OpenBLAS multiplies by a
    transposed view ~1.8x slower than by a contiguous matrix at 64 x 64, more than the copy.
    """

    __slots__ = ("b", "copied", "gb", "gw", "w", "wt")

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
        self.copied = min(shape) >= 32
        self.wt = np.ascontiguousarray(self.w.T) if self.copied else self.w.T
        self.gw = grad[off : off + n].reshape(shape)
        boff, bshape = layout[name + ".bias"]
        self.b = flat[boff : boff + bshape[0]]
        self.gb = grad[boff : boff + bshape[0]]

    def refresh(self) -> None:
        if self.copied:
            np.copyto(self.wt, self.w.T)


def _layers(model: ActorCritic, flat: np.ndarray, grad: np.ndarray, prefix: str) -> list[_Layer]:
    mlp = getattr(model, prefix)
    names = [f"{prefix}.{i}" for i, m in enumerate(mlp) if isinstance(m, torch.nn.Linear)]
    return [_Layer(flat, grad, model.layout, n) for n in names]


_add_reduce = np.add.reduce


def _forward(layers: list[_Layer], x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """tanh MLP forward; returns the output and the inputs of every layer (for backward)."""
    acts = [x]
    h = x
    last = len(layers) - 1
    for i, layer in enumerate(layers):
        h = h @ layer.wt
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
        _add_reduce(g, axis=0, out=layer.gb)
        if i > 0:
            g = g @ layer.w
            h = acts[i]
            d = h * h
            np.subtract(1.0, d, out=d)
            g *= d  # tanh'


@dataclass
class _StepBuffers:
    """Per minibatch step k: the ratio, KL and value-loss terms of its samples; per epoch:
    the advantages in the order the epoch visited them (the deferred statistics' inputs)."""

    ratio: np.ndarray  # [steps, size]
    kl: np.ndarray  # [steps, size]
    vloss: np.ndarray  # [steps, size]
    adv: np.ndarray  # [epochs, minibatches * size]


class FastUpdater(Updater):
    """Hand-written forward/backward + flat Adam (see the module docstring).

    Per update the batch is packed once into one [N, K] array (observations and every
    per-sample input of the loss, plus what depends only on the behaviour policy: the
    categorical log-softmax of the old logits). Each epoch gathers it once in permuted order, so
    a minibatch is a contiguous row block: no per-minibatch gathers. The statistics that do not
    steer the optimisation (policy loss, mask fraction, value loss, first-minibatch ratio/KL)
    are evaluated once after the loop from per-step buffers, not per minibatch.
    """

    def __init__(self, model: ActorCritic, settings: UpdateSettings):
        super().__init__(model, settings)
        self.flat = model.flat_numpy()
        self.dtype = self.flat.dtype
        self.grad = np.zeros_like(self.flat)
        self.pi = _layers(model, self.flat, self.grad, "pi")
        self.v = _layers(model, self.flat, self.grad, "v")
        self._copies = [layer for layer in self.pi + self.v if layer.copied]
        if self.spec.is_box:
            off, shape = model.layout["log_std"]
            self.log_std = self.flat[off : off + shape[0]]
            self.g_log_std = self.grad[off : off + shape[0]]
        self.adam = FlatAdam(self.flat.size, settings.lr, settings.adam_eps, dtype=self.dtype)

    def _set_optimizer_lr(self, lr: float) -> None:
        self.adam.lr = lr

    def _refresh(self) -> None:
        for layer in self._copies:
            layer.refresh()

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dist params [N, P], values [N]) with the current parameters."""
        self._refresh()
        out, _ = _forward(self.pi, obs)
        if self.spec.is_box:
            out = np.concatenate([out, np.broadcast_to(self.log_std, out.shape)], axis=-1)
        v, _ = _forward(self.v, obs)
        return out, v[:, 0]

    # --- the packed batch ----------------------------------------------------------------
    def _pack(self, b: Batch) -> tuple[np.ndarray, dict[str, slice | int]]:
        """One C-contiguous [N, K] array of everything a minibatch step reads, and its columns.

        box: obs | actions, mu_old (adjacent: read as one [B, 2, d] block) | log_std_old |
        logp_old, values_old, returns, adv. discrete: obs | log_softmax(old logits) |
        softmax(old logits) | logp_old, values_old, returns, adv (actions stay int64).
        """
        spec = self.spec
        n = b.obs.shape[0]
        if spec.is_box:
            d = spec.act_dim
            parts = [b.obs, b.actions.reshape(n, d), b.dist_old[:, :d], b.dist_old[:, d:]]
        else:
            lp_old = D.categorical_log_softmax(b.dist_old)
            parts = [b.obs, lp_old, np.exp(lp_old)]
        width = sum(p.shape[1] for p in parts)
        packed = np.empty((n, width + 4), self.dtype)
        cols: dict[str, slice | int] = {}
        off = 0
        names = ("obs", "act", "mu_old", "ls_old") if spec.is_box else ("obs", "lp_old", "p_old")
        for name, part in zip(names, parts, strict=True):
            packed[:, off : off + part.shape[1]] = part
            cols[name] = slice(off, off + part.shape[1])
            off += part.shape[1]
        for name, col in (
            ("logp_old", b.logp_old),
            ("values_old", b.values_old),
            ("returns", b.returns),
            ("adv", b.adv),
        ):
            packed[:, off] = col
            cols[name] = off
            off += 1
        return packed, cols

    # --- one minibatch step --------------------------------------------------------------
    def _box_policy_grad(
        self,
        mb: np.ndarray,
        cols: dict[str, slice | int],
        surrogate: Surrogate,
        ratio: np.ndarray,
        kl: np.ndarray,
    ) -> None:
        """Forward + backward of the Gaussian policy loss; writes ``ratio`` and ``kl``."""
        B = mb.shape[0]
        d = self.spec.act_dim
        obs = mb[:, cols["obs"]]
        adv = mb[:, cols["adv"]]
        mu, acts = _forward(self.pi, obs)
        log_std = self.log_std
        inv_std = np.exp(-log_std)
        ls_sum = float(log_std.sum())
        # [actions, mu_old] - mu, scaled: Z[:, 0] = z = (a - mu)/std, Z[:, 1] = -(mu - mu_old)/std
        a0 = cols["act"].start  # type: ignore[union-attr]
        Z = mb[:, a0 : a0 + 2 * d].reshape(B, 2, d) - mu[:, None, :]
        Z *= inv_std
        Z2 = Z * Z
        S = _add_reduce(Z2, axis=2)  # [B, 2]: |z|^2, |mu - mu_old|^2/std^2
        # ratio = exp(logp - logp_old), logp = -|z|^2/2 - sum(log_std) - d/2 log(2 pi)
        np.multiply(S[:, 0], -0.5, out=ratio)
        ratio -= mb[:, cols["logp_old"]]
        ratio -= ls_sum + 0.5 * d * D.LOG_2PI
        np.exp(ratio, out=ratio)
        # kl = sum_j (ls - ls_old) + var_ratio/2 + dmu^2/2 - 1/2, var_ratio = exp(2 (ls_old - ls))
        dls = log_std - mb[:, cols["ls_old"]]
        var_ratio = np.multiply(dls, -2.0)
        np.exp(var_ratio, out=var_ratio)
        t = var_ratio * 0.5
        t += dls
        _add_reduce(t, axis=1, out=kl)
        S1 = S[:, 1] * 0.5
        kl += S1
        kl -= 0.5 * d
        dL_dr, dL_dkl = surrogate.grad(ratio, adv, kl)
        # loss = -mean(L_t): G[:, 0] = dloss/dlogp = -dL/dr * r / B ; G[:, 1] = -dloss/dkl
        G = np.empty((B, 2), self.dtype)
        np.multiply(dL_dr, ratio, out=G[:, 0])
        G[:, 0] *= -1.0 / B
        np.multiply(dL_dkl, 1.0 / B, out=G[:, 1])
        # dlogp/dmu = z/std ; dkl/dmu = (mu - mu_old)/std^2  ->  g_mu = sum_k G_k Z_k / std
        GZ = Z * G[:, :, None]
        g_mu = _add_reduce(GZ, axis=1)
        g_mu *= inv_std
        # dlogp/dls = z^2 - 1 ; dkl/dls = 1 - var_ratio - dmu^2 ; dH/dls = 1
        # g_ls = sum_{i,k} G_ik Z2_ik + G[:, 1] @ var_ratio - sum(G) - ent_coef
        g_ls = self.g_log_std
        np.dot(G.reshape(-1), Z2.reshape(2 * B, d), out=g_ls)
        g_ls += G[:, 1] @ var_ratio
        g_ls -= float(G.sum()) + self.settings.ent_coef
        _backward(self.pi, acts, g_mu)

    def _discrete_policy_grad(
        self,
        mb: np.ndarray,
        a: np.ndarray,
        cols: dict[str, slice | int],
        surrogate: Surrogate,
        ratio: np.ndarray,
        kl: np.ndarray,
    ) -> None:
        """Forward + backward of the categorical policy loss; writes ``ratio`` and ``kl``."""
        B = mb.shape[0]
        ent_coef = self.settings.ent_coef
        obs = mb[:, cols["obs"]]
        adv = mb[:, cols["adv"]]
        lp_old = mb[:, cols["lp_old"]]
        p_old = mb[:, cols["p_old"]]
        out, acts = _forward(self.pi, obs)
        logp_all = D.categorical_log_softmax(out)
        p = np.exp(logp_all)
        idx = np.arange(B)
        logp = logp_all[idx, a]
        np.subtract(logp, mb[:, cols["logp_old"]], out=ratio)
        np.exp(ratio, out=ratio)
        _add_reduce(p_old * (lp_old - logp_all), axis=1, out=kl)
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
        _backward(self.pi, acts, g_z)

    def _value_grad(self, mb: np.ndarray, cols: dict[str, slice | int], loss: np.ndarray) -> None:
        """Forward + backward of vf_coef * 0.5 * mean(max((v-R)^2, (v_clip-R)^2)); writes the
        per-sample max(...) into ``loss``."""
        s = self.settings
        B = mb.shape[0]
        c = s.value_clip
        out, acts = _forward(self.v, mb[:, cols["obs"]])
        v = out[:, 0]
        values_old = mb[:, cols["values_old"]]
        returns = mb[:, cols["returns"]]
        dv = v - values_old
        dv_clip = np.minimum(np.maximum(dv, -c), c)
        err = v - returns
        err_clip = dv_clip + values_old
        err_clip -= returns
        l1, l2 = err * err, err_clip * err_clip
        np.maximum(l1, l2, out=loss)
        # torch.clamp passes gradient on the closed interval [-c, c], i.e. where clip(dv) == dv
        err_clip *= dv_clip == dv
        g = np.where(l1 >= l2, err, err_clip)
        g *= s.vf_coef / B  # d/dv of vf_coef * 0.5 * (v - R)^2 / B
        _backward(self.v, acts, g[:, None])

    def update(self, batch: Batch, surrogate: Surrogate, rng: np.random.Generator) -> UpdateStats:
        s = self.settings
        b = batch.cast(self.dtype)
        n = len(b)
        size = n // s.minibatches
        if size < 1:
            raise ValueError(f"batch of {n} samples cannot make {s.minibatches} minibatches")
        steps = s.epochs * s.minibatches
        bufs = _StepBuffers(
            ratio=np.empty((steps, size), self.dtype),
            kl=np.empty((steps, size), self.dtype),
            vloss=np.empty((steps, size), self.dtype),
            adv=np.empty((s.epochs, s.minibatches * size), self.dtype),
        )
        gn_sum = self._optimise(b, surrogate, rng, size, bufs)
        return self._statistics(b, surrogate, bufs, gn_sum)

    def _optimise(
        self,
        b: Batch,
        surrogate: Surrogate,
        rng: np.random.Generator,
        size: int,
        bufs: _StepBuffers,
    ) -> float:
        """The E x M minibatch steps; fills ``bufs``, returns the sum of the gradient norms."""
        s = self.settings
        n = len(b)
        packed, cols = self._pack(b)
        box = self.spec.is_box
        actions_int = None if box else np.ascontiguousarray(b.actions, np.int64)
        used = s.minibatches * size
        gn_sum = 0.0
        grad, flat, adam = self.grad, self.flat, self.adam
        max_norm = s.max_grad_norm
        copies = self._copies
        self._refresh()  # the parameters may have been loaded since
        k = 0
        for epoch in range(s.epochs):
            # the permutation minibatch_indices() draws: same generator sequence as before
            perm = rng.permutation(n)
            P = packed.take(perm, axis=0)
            A = None if actions_int is None else actions_int.take(perm)
            bufs.adv[epoch] = P[:used, cols["adv"]]
            for i in range(s.minibatches):
                lo, hi = i * size, (i + 1) * size
                mb = P[lo:hi]
                if box:
                    self._box_policy_grad(mb, cols, surrogate, bufs.ratio[k], bufs.kl[k])
                else:
                    assert A is not None
                    self._discrete_policy_grad(
                        mb, A[lo:hi], cols, surrogate, bufs.ratio[k], bufs.kl[k]
                    )
                self._value_grad(mb, cols, bufs.vloss[k])
                # global grad-norm clip, g <- g * max_norm / (|g| + 1e-6), folded into Adam
                gnorm = math.sqrt(float(np.dot(grad, grad)))
                coef = max_norm / (gnorm + 1e-6)
                adam.step(flat, grad, coef if coef < 1.0 else 1.0)
                for layer in copies:
                    layer.refresh()
                gn_sum += gnorm
                k += 1
        return gn_sum

    def _statistics(
        self, b: Batch, surrogate: Surrogate, bufs: _StepBuffers, gn_sum: float
    ) -> UpdateStats:
        """The statistics, from the per-step buffers (the surrogate is elementwise) and one
        forward of the final parameters over the batch."""
        s = self.settings
        steps, size = bufs.ratio.shape
        r_all, a_all, k_all = bufs.ratio.reshape(-1), bufs.adv.reshape(-1), bufs.kl.reshape(-1)
        obj_means = surrogate.objective(r_all, a_all, k_all).reshape(steps, size).mean(axis=1)
        mask_means = np.mean(
            surrogate.mask(r_all, a_all, k_all).reshape(steps, size), axis=1, dtype=self.dtype
        )
        pl_sum = vl_sum = mf_sum = 0.0
        for j in range(steps):
            pl_sum -= float(obj_means[j])
            mf_sum += float(mask_means[j])
        for x in bufs.vloss.mean(axis=1):
            vl_sum += 0.5 * float(x)
        first_dev = float(np.abs(bufs.ratio[0] - 1.0).max())
        first_kl = float(bufs.kl[0].max())
        last = slice(steps - s.minibatches, steps)
        last_ratio = float(bufs.ratio[last].max())
        last_kl = float(bufs.kl[last].max())
        dist_new, values_new = self.forward(b.obs)
        return final_stats(
            self.spec,
            surrogate,
            b,
            dist_new,
            values_new,
            pl_sum / steps,
            vl_sum / steps,
            mf_sum / steps,
            gn_sum / steps,
            first_dev,
            first_kl,
            last_ratio,
            last_kl,
        )

    def optimizer_state(self) -> dict[str, np.ndarray]:
        return self.adam.state()

    def load_optimizer_state(self, state: Mapping[str, np.ndarray]) -> None:
        self.adam.load_state(state)
