"""The update: E epochs x M minibatches of Adam on -mean(L_t) + vf_coef * value loss, then the
paper's diagnostics over the whole batch with the final parameters (docs/algorithm.md
"Diagnostics"). The value loss is PPO2's: ``0.5 * mean(max((v-R)^2, (v_clip-R)^2))``.

Two engines implement one interface, ``Updater`` (``trulyppo.update_base``: ``update``,
``forward``, ``parameters``, ``lr`` / ``set_schedule``, ``optimizer_state`` /
``load_optimizer_state``), and compute the same thing:

- ``FastUpdater`` (default, ``trulyppo.update_fast``): the forward and backward pass written
  out in numpy, the surrogate's hand-written ``grad``, grad-norm clipping and Adam on one flat
  buffer.
- ``AutogradUpdater`` (``trulyppo.update_autograd``): the reference, torch autograd,
  ``clip_grad_norm_`` and ``torch.optim.Adam``.

Both draw minibatches from the same ``numpy.random.Generator`` sequence, so with one seed they
visit the samples in the same order. This module is where callers import them from.
"""

from __future__ import annotations

from trulyppo.policy import ActorCritic
from trulyppo.update_autograd import AutogradUpdater
from trulyppo.update_base import (
    DIAG_EPSILON,
    Batch,
    Updater,
    UpdateSettings,
    UpdateStats,
    diagnostics,
    explained_variance,
    minibatch_indices,
)
from trulyppo.update_fast import FastUpdater, FlatAdam

__all__ = [
    "DIAG_EPSILON",
    "ENGINES",
    "AutogradUpdater",
    "Batch",
    "FastUpdater",
    "FlatAdam",
    "UpdateSettings",
    "UpdateStats",
    "Updater",
    "diagnostics",
    "explained_variance",
    "make_updater",
    "minibatch_indices",
]

ENGINES: dict[str, type[Updater]] = {
    "fast": FastUpdater,
    "autograd": AutogradUpdater,
}


def make_updater(
    name: str, model: ActorCritic, settings: UpdateSettings, device: str = "cpu"
) -> Updater:
    """An update engine by name: 'fast' (default, MLPs on the CPU) or 'autograd' (the torch
    engine: the MLPs' reference, the CNN's engine, the only one that runs on a GPU)."""
    if name not in ENGINES:
        raise ValueError(f"unknown update engine {name!r}; choose one of {sorted(ENGINES)}")
    if name == "autograd":
        return AutogradUpdater(model, settings, device)
    if model.spec.is_cnn:
        raise ValueError("the fast engine is written for the MLPs; the CNN trains with autograd")
    if device != "cpu":
        raise ValueError(f"the fast engine runs on the CPU only (device {device!r})")
    return FastUpdater(model, settings)
