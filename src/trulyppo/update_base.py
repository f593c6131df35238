"""The updater interface and what crosses it: settings, the batch, the statistics.

``Updater`` is what the learner, its checkpoints and the benchmarks use of an update engine
(``trulyppo.update_fast.FastUpdater``, ``trulyppo.update_autograd.AutogradUpdater``); nothing
outside the engines asks which one it holds. Also here: the minibatch order both engines draw
and the paper's diagnostics over the whole batch (docs/algorithm.md "Diagnostics").
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from trulyppo.policy import ActorCritic, PolicySpec, entropy, kl_divergence, log_prob
from trulyppo.surrogates import Surrogate

#: clip_fraction and the ratio-based not_improved_fraction use eps = 0.2 for every surrogate, so
#: runs of different surrogates compare (docs/algorithm.md "Diagnostics")
DIAG_EPSILON = 0.2


@dataclass(frozen=True)
class UpdateSettings:
    """Optimisation hyperparameters of one update (docs/algorithm.md MuJoCo defaults)."""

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
    #: weight of the value loss 0.5*mean(max(...)) (PPO2's definition and default)
    vf_coef: float = 0.5
    #: weight of the entropy bonus
    ent_coef: float = 0.0
    #: PPO2 value clip range
    value_clip: float = 0.2


@dataclass
class Batch:
    """One update's samples, flattened over time and envs (N = T * envs)."""

    #: normalised observations (with the behaviour policy's normaliser state) [N, obs_dim],
    #: or raw uint8 frames [N, C*H*W] for the CNN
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
        # uint8 frames stay uint8 (the CNN scales them; a float copy would be 4-8x the memory)
        obs = self.obs if self.obs.dtype == np.uint8 else self.obs.astype(dtype, copy=False)
        return Batch(
            obs=np.ascontiguousarray(obs),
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
    #: the authors' code's definition of the diagnostics: max ratio / KL of the LAST epoch's
    #: samples, each taken just before its own minibatch step (not after the update)
    ratio_max_last_epoch: float
    kl_max_last_epoch: float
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
    """docs/algorithm.md "Diagnostics" from the final parameters' outputs over the whole batch."""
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


def final_stats(
    spec: PolicySpec,
    surrogate: Surrogate,
    batch: Batch,
    dist_new: np.ndarray,
    values_new: np.ndarray,
    pl: float,
    vl: float,
    mf: float,
    gn: float,
    first_dev: float,
    first_kl: float,
    last_ratio: float,
    last_kl: float,
) -> UpdateStats:
    """The update's statistics: the diagnostics of the final parameters' outputs over the whole
    batch (in float64) beside the means over the minibatch steps."""
    diag = diagnostics(
        spec,
        surrogate,
        batch.cast(np.float64),
        dist_new.astype(np.float64),
        values_new.astype(np.float64),
    )
    scalars = {k: float(v) for k, v in diag.items() if k not in ("ratio", "kl")}
    return UpdateStats(
        **scalars,
        policy_loss=pl,
        value_loss=vl,
        mask_fraction=mf,
        grad_norm=gn,
        first_minibatch_ratio_dev=first_dev,
        first_minibatch_kl_max=first_kl,
        ratio_max_last_epoch=last_ratio,
        kl_max_last_epoch=last_kl,
        ratio=np.asarray(diag["ratio"]),
        kl=np.asarray(diag["kl"]),
    )


class Updater(ABC):
    """An update engine: E epochs x M minibatches of Adam on the model's flat parameters.

    The optimiser state crosses this interface as ``{"m", "v", "step"}``: Adam's first and
    second moments as flat arrays in ``ActorCritic.layout`` order and the step count, whatever
    the engine keeps inside (the checkpoint format: either engine resumes the other's).
    """

    def __init__(self, model: ActorCritic, settings: UpdateSettings):
        self.model = model
        self.spec = model.spec
        self.settings = settings

    @abstractmethod
    def update(self, batch: Batch, surrogate: Surrogate, rng: np.random.Generator) -> UpdateStats:
        """One update on ``batch``; minibatch permutations come from ``rng``."""

    @abstractmethod
    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dist params [N, P], values [N]) of normalised observations, current parameters."""

    def parameters(self) -> np.ndarray:
        """The flat parameter buffer, a view (``ActorCritic.layout`` gives each tensor's slice)."""
        return self.model.flat_numpy()

    @property
    def lr(self) -> float:
        """The learning rate of the next update."""
        return self.settings.lr

    @lr.setter
    def lr(self, lr: float) -> None:
        self.set_schedule(lr, self.settings.value_clip)

    def set_schedule(self, lr: float, value_clip: float) -> None:
        """The annealed learning rate and value-clip range for the next update."""
        self.settings = replace(self.settings, lr=lr, value_clip=value_clip)
        self._set_optimizer_lr(lr)

    @abstractmethod
    def _set_optimizer_lr(self, lr: float) -> None:
        """Hand the learning rate to the engine's optimiser."""

    @abstractmethod
    def optimizer_state(self) -> dict[str, np.ndarray]:
        """A copy of Adam's state as ``{"m", "v", "step"}`` (see the class docstring)."""

    @abstractmethod
    def load_optimizer_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore what ``optimizer_state`` returned (of this engine or the other)."""

    def load_parameters(self) -> None:  # noqa: B027  (an optional hook, no-op by default)
        """Called after the model's flat buffer was written (a checkpoint load): an engine
        training a copy elsewhere (a GPU) refreshes it; engines on the buffer itself do
        nothing."""
