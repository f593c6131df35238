"""The torch engine: autograd through ``Surrogate.objective``, ``clip_grad_norm_`` and
``torch.optim.Adam``. For MLPs it is the reference the fast engine is held to (float64, 1e-8)
and stays selectable (``engine: autograd``); the CNN policy (Atari) always trains with it, on
a CUDA GPU when one is given (``device``)."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping

import numpy as np
import torch

from trulyppo.distributions import Array
from trulyppo.policy import ActorCritic, as_tensor, entropy, kl_divergence, log_prob
from trulyppo.surrogates import Surrogate
from trulyppo.update_base import (
    Batch,
    Updater,
    UpdateSettings,
    UpdateStats,
    final_stats,
    minibatch_indices,
)

_FIELDS = ("obs", "actions", "logp_old", "dist_old", "values_old", "returns", "adv")


class AutogradUpdater(Updater):
    """torch autograd, ``clip_grad_norm_`` and ``torch.optim.Adam``.

    ``device``: where the update runs. On "cpu" the optimiser steps the model itself (its
    parameters are views into the flat buffer). On another device (CUDA) a copy of the model
    lives there, the batch is moved there once per update, and the trained parameters are
    copied back into the flat buffer after each update (what actors and checkpoints read).
    """

    def __init__(
        self,
        model: ActorCritic,
        settings: UpdateSettings,
        device: str = "cpu",
        device_copy: bool | None = None,
    ):
        """``device_copy``: train a separate copy of the model (default: on any device but
        the CPU; tests force it on the CPU to exercise the copy-back path)."""
        super().__init__(model, settings)
        self.device = torch.device(device)
        separate = self.device.type != "cpu" if device_copy is None else device_copy
        self.net = copy.deepcopy(model).to(self.device) if separate else model
        self.opt = torch.optim.Adam(
            self.net.parameters(), lr=settings.lr, eps=settings.adam_eps, foreach=False
        )

    def _set_optimizer_lr(self, lr: float) -> None:
        for g in self.opt.param_groups:
            g["lr"] = lr

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.net.heads_numpy(obs, self.device)

    def _sync_to_host(self) -> None:
        """The device copy's trained parameters into the model's flat buffer."""
        if self.net is not self.model:
            _copy_parameters(self.net, self.model)

    def _losses(
        self, t: Mapping[str, torch.Tensor], idx: torch.Tensor, surrogate: Surrogate
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, Array]:
        """(loss, policy loss, value loss, ratio, kl, mask fraction) of one minibatch:
        -mean(L_t) + vf_coef * 0.5 * mean(max((v-R)^2, (v_clip-R)^2)) - ent_coef * mean(H)."""
        s = self.settings
        obs = t["obs"][idx]
        dist_new, v = self.net.heads(obs)
        logp = log_prob(self.spec, dist_new, t["actions"][idx])
        ratio = torch.exp(logp - t["logp_old"][idx])
        kl = kl_divergence(self.spec, t["dist_old"][idx], dist_new)
        out = surrogate.evaluate(ratio, t["adv"][idx], kl)
        policy_loss = -out.objective.mean()
        v_old, ret = t["values_old"][idx], t["returns"][idx]
        v_clip = v_old + torch.clamp(v - v_old, -s.value_clip, s.value_clip)
        value_loss = 0.5 * torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
        ent = entropy(self.spec, dist_new).mean()
        loss = policy_loss + s.vf_coef * value_loss - s.ent_coef * ent
        return loss, policy_loss, value_loss, ratio, kl, out.mask_fraction

    def update(self, batch: Batch, surrogate: Surrogate, rng: np.random.Generator) -> UpdateStats:
        s = self.settings
        b = batch.cast(self.model.flat.numpy().dtype)
        dtype = self.model.flat.dtype
        t = {k: as_tensor(getattr(b, k), dtype, self.device) for k in _FIELDS}
        params = list(self.net.parameters())
        pl_sum = vl_sum = mf_sum = gn_sum = 0.0
        steps = 0
        first_dev = first_kl = 0.0
        last_ratio = last_kl = -math.inf
        last_epoch_from = (s.epochs - 1) * s.minibatches
        for idx_np in minibatch_indices(len(b), s.minibatches, s.epochs, rng):
            loss, policy_loss, value_loss, ratio, kl, mf = self._losses(
                t, torch.from_numpy(idx_np).to(self.device), surrogate
            )
            self.opt.zero_grad(set_to_none=False)
            loss.backward()
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, s.max_grad_norm))
            self.opt.step()
            if steps == 0:
                first_dev = float((ratio.detach() - 1.0).abs().max())
                first_kl = float(kl.detach().max())
            if steps >= last_epoch_from:
                last_ratio = max(last_ratio, float(ratio.detach().max()))
                last_kl = max(last_kl, float(kl.detach().max()))
            pl_sum += float(policy_loss.detach())
            vl_sum += float(value_loss.detach())
            mf_sum += float(mf)
            gn_sum += gnorm
            steps += 1
        self._sync_to_host()
        dist_np, values_np = self.forward(b.obs)
        return final_stats(
            self.spec,
            surrogate,
            b,
            dist_np,
            values_np,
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
        """Adam's moments flattened in the model's layout, the same format as FlatAdam."""
        n = self.model.num_params
        dtype = self.model.flat.numpy().dtype
        m, v = np.zeros(n, dtype), np.zeros(n, dtype)
        step = 0
        for (_name, (off, shape)), p in zip(
            self.model.layout.items(), self.net.parameters(), strict=True
        ):
            st = self.opt.state.get(p)
            if st:
                size = int(np.prod(shape))
                m[off : off + size] = st["exp_avg"].reshape(-1).cpu().numpy()
                v[off : off + size] = st["exp_avg_sq"].reshape(-1).cpu().numpy()
                step = int(st["step"])
        return {"m": m, "v": v, "step": np.array(step)}

    def load_optimizer_state(self, state: Mapping[str, np.ndarray]) -> None:
        step = int(np.asarray(state["step"]))
        self.opt.state.clear()
        if step == 0:
            return
        m, v = np.asarray(state["m"]), np.asarray(state["v"])
        for (_name, (off, shape)), p in zip(
            self.model.layout.items(), self.net.parameters(), strict=True
        ):
            size = int(np.prod(shape))
            self.opt.state[p] = {
                "step": torch.tensor(float(step)),
                "exp_avg": torch.from_numpy(m[off : off + size].reshape(shape).copy()).to(
                    self.device
                ),
                "exp_avg_sq": torch.from_numpy(v[off : off + size].reshape(shape).copy()).to(
                    self.device
                ),
            }

    def load_parameters(self) -> None:
        if self.net is not self.model:
            _copy_parameters(self.model, self.net)


def _copy_parameters(src: torch.nn.Module, dst: torch.nn.Module) -> None:
    """Every parameter of ``src`` into the same parameter of ``dst`` (across devices)."""
    with torch.no_grad():
        for p_src, p_dst in zip(src.parameters(), dst.parameters(), strict=True):
            p_dst.copy_(p_src.detach().to(p_dst.device))
