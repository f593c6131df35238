"""Policy and value networks (docs/algorithm.md "The update").

Vector observations: separate policy and value MLPs (2 x 64 tanh by default), orthogonal init
with gain sqrt(2) on the hidden layers, 0.01 on the policy head and 1.0 on the value head, zero
biases; a state-independent log-std for Box actions (initial 0, HalfCheetah -1.34), logits for
Discrete. Image observations (uint8 frames, Atari): the Nature CNN (3 conv + 512 fc, ReLU) as a
trunk shared by a categorical policy head and a value head, the same orthogonal init as the
baselines' Atari policy; frames are scaled by 1/255 inside the network.

All parameters live in ONE flat buffer (``ActorCritic.flat``): the torch module's parameters are
views into it, so the hand-written numpy update (``trulyppo.update``), the autograd reference
and the checkpoint all see the same memory with no copies. Layer weights keep torch's
``(out, in)`` layout, so the state dict loads into plain ``torch.nn.Linear`` layers.

``NumpyPolicy`` is the actors' inference path: a forward over all of an actor's envs at once in
numpy, cheaper than a torch call per step at these sizes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from trulyppo import distributions as D

BOX = "box"
DISCRETE = "discrete"


@dataclass(frozen=True)
class PolicySpec:
    """Shapes of the networks; fixed by the environment and the config."""

    #: flattened observation size
    obs_dim: int
    #: "box" (diagonal Gaussian) or "discrete" (categorical)
    action_kind: str
    #: action dimensions (box) or number of actions (discrete)
    act_dim: int
    #: hidden layer sizes, shared by the policy and the value MLP
    hidden: tuple[int, ...] = (64, 64)
    #: initial log-std of the Gaussian policy
    init_log_std: float = 0.0
    #: image observations [C, H, W] (uint8): the Nature CNN; () = vector observations, the MLPs
    obs_shape: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.action_kind not in (BOX, DISCRETE):
            raise ValueError(f"action_kind must be 'box' or 'discrete', got {self.action_kind!r}")
        if self.obs_dim <= 0 or self.act_dim <= 0:
            raise ValueError("obs_dim and act_dim must be positive")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        if self.obs_shape:
            if len(self.obs_shape) != 3 or math.prod(self.obs_shape) != self.obs_dim:
                raise ValueError(f"obs_shape must be [C, H, W] of obs_dim, got {self.obs_shape}")
            if self.is_box:
                raise ValueError("the CNN policy takes Discrete actions only")
            if min(cnn_out_hw(self.obs_shape[1:])) < 1:
                raise ValueError(f"frames of {self.obs_shape} are too small for the Nature CNN")

    @property
    def is_cnn(self) -> bool:
        """Image observations through the Nature CNN (else vectors through the MLPs)."""
        return bool(self.obs_shape)

    @property
    def dist_param_dim(self) -> int:
        """Width of the recorded behaviour-distribution parameters: [mean, log_std] or logits."""
        return 2 * self.act_dim if self.action_kind == BOX else self.act_dim

    @property
    def is_box(self) -> bool:
        return self.action_kind == BOX

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every parameter (``ActorCritic.numpy_state()``'s keys): the exact
        shape of weights an actor may install."""
        out: dict[str, tuple[int, ...]] = {}
        if self.is_cnn:
            c_in = self.obs_shape[0]
            for i, (c_out, k, _stride) in zip(CNN_CONV_SLOTS, CNN_CONVS, strict=True):
                out[f"trunk.{i}.weight"] = (c_out, c_in, k, k)
                out[f"trunk.{i}.bias"] = (c_out,)
                c_in = c_out
            h, w = cnn_out_hw(self.obs_shape[1:])
            out[f"trunk.{CNN_FC_SLOT}.weight"] = (CNN_HIDDEN, c_in * h * w)
            out[f"trunk.{CNN_FC_SLOT}.bias"] = (CNN_HIDDEN,)
            out["pi.weight"] = (self.act_dim, CNN_HIDDEN)
            out["pi.bias"] = (self.act_dim,)
            out["v.weight"] = (1, CNN_HIDDEN)
            out["v.bias"] = (1,)
            return out
        for prefix, n_out in (("pi", self.act_dim), ("v", 1)):
            sizes = [self.obs_dim, *self.hidden, n_out]
            for i in range(len(sizes) - 1):
                # nn.Sequential indices: Linear, Tanh, Linear, ... (a Linear every 2nd slot)
                out[f"{prefix}.{2 * i}.weight"] = (sizes[i + 1], sizes[i])
                out[f"{prefix}.{2 * i}.bias"] = (sizes[i + 1],)
        if self.is_box:
            out["log_std"] = (self.act_dim,)
        return out

    def check_state(self, state: Mapping[str, np.ndarray]) -> None:
        """``ValueError`` naming the first difference unless ``state`` holds exactly this
        spec's parameters, finite floats of the right shapes."""
        want = self.state_shapes()
        if set(state) != set(want):
            extra = sorted(set(state) - set(want))
            missing = sorted(set(want) - set(state))
            raise ValueError(f"weights do not match the policy: extra {extra}, missing {missing}")
        for name, shape in want.items():
            a = np.asarray(state[name])
            if a.shape != shape:
                raise ValueError(f"weights {name} have shape {a.shape}, the policy needs {shape}")
            if a.dtype.kind != "f" or not np.isfinite(a).all():
                raise ValueError(f"weights {name} are not finite floats")


#: the Nature CNN (Mnih et al. 2015), as the baselines' Atari policy: (channels, kernel, stride)
CNN_CONVS: tuple[tuple[int, int, int], ...] = ((32, 8, 4), (64, 4, 2), (64, 3, 1))
#: width of the fully connected layer the policy and value heads share
CNN_HIDDEN = 512
#: nn.Sequential slots of the trunk's conv layers and its Linear (ReLUs and a Flatten between)
CNN_CONV_SLOTS = (0, 2, 4)
CNN_FC_SLOT = 7


def cnn_out_hw(hw: tuple[int, ...]) -> tuple[int, int]:
    """Height and width after the three unpadded convolutions (84 x 84 -> 7 x 7)."""
    h, w = hw
    for _c, k, s in CNN_CONVS:
        h, w = (h - k) // s + 1, (w - k) // s + 1
    return h, w


def _nature_cnn(spec: PolicySpec) -> nn.Sequential:
    c_in = spec.obs_shape[0]
    layers: list[nn.Module] = []
    for c_out, k, s in CNN_CONVS:
        layers += [nn.Conv2d(c_in, c_out, k, stride=s), nn.ReLU()]
        c_in = c_out
    h, w = cnn_out_hw(spec.obs_shape[1:])
    layers += [nn.Flatten(), nn.Linear(c_in * h * w, CNN_HIDDEN), nn.ReLU()]
    return nn.Sequential(*layers)


#: samples per forward pass when a whole batch is evaluated without gradients
FORWARD_SLICE = 1024


def as_tensor(
    a: np.ndarray, dtype: torch.dtype, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """A numpy batch array as a tensor on ``device``: floats in ``dtype``, integers (actions,
    uint8 frames) as they are."""
    t = torch.from_numpy(np.ascontiguousarray(a))
    return (t.to(dtype) if t.is_floating_point() else t).to(device)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def _orthogonal_init(mlp: nn.Sequential, head_gain: float, generator: torch.Generator) -> None:
    linears = [m for m in mlp if isinstance(m, nn.Linear)]
    for i, lin in enumerate(linears):
        gain = head_gain if i == len(linears) - 1 else math.sqrt(2.0)
        nn.init.orthogonal_(lin.weight, gain=gain, generator=generator)
        nn.init.zeros_(lin.bias)


class ActorCritic(nn.Module):
    """Policy MLP + value MLP (+ log-std), or CNN trunk + policy and value heads; parameters
    stored in one flat buffer."""

    pi: nn.Module
    v: nn.Module

    def __init__(self, spec: PolicySpec, seed: int = 0, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.spec = spec
        generator = torch.Generator().manual_seed(seed)
        if spec.is_cnn:
            self.trunk = _nature_cnn(spec)
            self.pi = nn.Linear(CNN_HIDDEN, spec.act_dim)
            self.v = nn.Linear(CNN_HIDDEN, 1)
            self.to(torch.float64)
            layers = [m for m in self.trunk if isinstance(m, nn.Conv2d | nn.Linear)]
            for layer, gain in [*((m, math.sqrt(2.0)) for m in layers), (self.pi, 0.01)]:
                nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
                nn.init.zeros_(layer.bias)  # type: ignore[arg-type]
            nn.init.orthogonal_(self.v.weight, gain=1.0, generator=generator)
            nn.init.zeros_(self.v.bias)
        else:
            self.pi = _mlp([spec.obs_dim, *spec.hidden, spec.act_dim])
            self.v = _mlp([spec.obs_dim, *spec.hidden, 1])
            # initialise in float64 whatever the target dtype: a float64 model then starts
            # exactly orthogonal (and at log_std -1.34, not its float32 rounding)
            self.to(torch.float64)
            if spec.is_box:
                self.log_std = nn.Parameter(
                    torch.full((spec.act_dim,), float(spec.init_log_std), dtype=torch.float64)
                )
            for mlp, head_gain in ((self.pi, 0.01), (self.v, 1.0)):
                if isinstance(mlp, nn.Sequential):
                    _orthogonal_init(mlp, head_gain, generator)
        self.to(dtype)
        # Re-home every parameter into one contiguous buffer (see module docstring).
        params = list(self.named_parameters())
        total = sum(p.numel() for _, p in params)
        self.flat = torch.zeros(total, dtype=dtype)
        self.layout: dict[str, tuple[int, tuple[int, ...]]] = {}
        off = 0
        for name, p in params:
            n = p.numel()
            self.flat[off : off + n] = p.detach().reshape(-1)
            p.data = self.flat[off : off + n].view(p.shape)
            self.layout[name] = (off, tuple(p.shape))
            off += n

    @property
    def num_params(self) -> int:
        return int(self.flat.numel())

    def flat_numpy(self) -> np.ndarray:
        """The flat parameter buffer as a numpy view (writes go straight into the module)."""
        return self.flat.numpy()

    def numpy_state(self) -> dict[str, np.ndarray]:
        """Copy of the parameters as name -> numpy array (the weights message payload)."""
        flat = self.flat.detach().numpy()
        return {
            name: flat[off : off + int(np.prod(shape))].reshape(shape).copy()
            for name, (off, shape) in self.layout.items()
        }

    def load_numpy_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Write name -> array into the flat buffer, checking names and shapes."""
        if set(state) != set(self.layout):
            raise ValueError(
                f"state has parameters {sorted(state)}, the policy expects {sorted(self.layout)}"
            )
        flat = self.flat.detach().numpy()
        for name, (off, shape) in self.layout.items():
            arr = np.asarray(state[name])
            if tuple(arr.shape) != shape:
                raise ValueError(f"parameter {name}: shape {arr.shape}, expected {shape}")
            flat[off : off + arr.size] = arr.reshape(-1)

    # --- torch forward: the autograd update, the CNN's inference, tests ----------------------
    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The CNN trunk on frames [N, C*H*W] or [N, C, H, W] (uint8 or already float 0-255):
        scaled by 1/255 as the baselines' Atari policy."""
        x = obs.reshape(-1, *self.spec.obs_shape).to(self.flat.dtype) / 255.0
        out: torch.Tensor = self.trunk(x)
        return out

    def heads_numpy(
        self, obs: np.ndarray, device: torch.device | str = "cpu"
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`heads` of a numpy batch without gradients, ``FORWARD_SLICE`` samples at a
        time (bounds the CNN's activations); floats are taken in the model's dtype."""
        dist, values = [], []
        with torch.no_grad():
            for i in range(0, max(len(obs), 1), FORWARD_SLICE):
                d, v = self.heads(as_tensor(obs[i : i + FORWARD_SLICE], self.flat.dtype, device))
                dist.append(d.cpu().numpy())
                values.append(v.cpu().numpy())
        return np.concatenate(dist), np.concatenate(values)

    def heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(distribution parameters, values) with one pass through a shared trunk."""
        if self.spec.is_cnn:
            h = self.features(obs)
            return self.pi(h), self.v(h).squeeze(-1)
        return self.dist_params(obs), self.value(obs)

    def dist_params(self, obs: torch.Tensor) -> torch.Tensor:
        """Distribution parameters: [mean, log_std] (box) or logits (discrete)."""
        if self.spec.is_cnn:
            return self.pi(self.features(obs))
        out = self.pi(obs)
        if self.spec.is_box:
            return torch.cat([out, self.log_std.expand_as(out)], dim=-1)
        return out

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        if self.spec.is_cnn:
            return self.v(self.features(obs)).squeeze(-1)
        return self.v(obs).squeeze(-1)


def log_prob(spec: PolicySpec, dist_params: D.Array, actions: D.Array) -> D.Array:
    """log pi(a|s) from recorded or fresh distribution parameters (numpy or torch)."""
    if spec.is_box:
        mean, log_std = D.split_gaussian(dist_params)
        return D.gaussian_log_prob(actions, mean, log_std)
    return D.categorical_log_prob(actions, dist_params)


def kl_divergence(spec: PolicySpec, params_old: D.Array, params_new: D.Array) -> D.Array:
    """Closed-form KL(old || new) per state."""
    if spec.is_box:
        mo, lo = D.split_gaussian(params_old)
        mn, ln = D.split_gaussian(params_new)
        return D.gaussian_kl(mo, lo, mn, ln)
    return D.categorical_kl(params_old, params_new)


def entropy(spec: PolicySpec, dist_params: D.Array) -> D.Array:
    """Entropy per state."""
    if spec.is_box:
        return D.gaussian_entropy(D.split_gaussian(dist_params)[1])
    return D.categorical_entropy(dist_params)


def _linear_layers(
    state: Mapping[str, np.ndarray], prefix: str, dtype: np.dtype
) -> list[tuple[np.ndarray, np.ndarray]]:
    idx = sorted({int(k.split(".")[1]) for k in state if k.startswith(prefix + ".")})
    return [
        (
            np.asarray(state[f"{prefix}.{i}.weight"], dtype=dtype),
            np.asarray(state[f"{prefix}.{i}.bias"], dtype=dtype),
        )
        for i in idx
    ]


_add_reduce = np.add.reduce


def _block_diag(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0] + b.shape[0], a.shape[1] + b.shape[1]), a.dtype)
    out[: a.shape[0], : a.shape[1]] = a
    out[a.shape[0] :, a.shape[1] :] = b
    return out


class NumpyPolicy:
    """Batched inference over all of an actor's envs: one fused forward per step, no torch.

    The policy and value MLPs run as ONE network: the first layers are stacked, the later ones
    block-diagonal, so a step costs ~3 matmuls instead of 6 plus their adds and tanhs (at batch
    sizes of 1-16 envs the call count, not the arithmetic, is the cost). Outputs are
    ``[policy head | value]``.
    """

    def __init__(self, spec: PolicySpec, state: Mapping[str, np.ndarray]):
        self.spec = spec
        dtype = np.asarray(state["pi.0.weight"]).dtype
        self.dtype = dtype
        pi = _linear_layers(state, "pi", dtype)
        v = _linear_layers(state, "v", dtype)
        if len(pi) != len(v):
            raise ValueError("policy and value MLPs must have the same depth")
        self.wt: list[np.ndarray] = []
        self.b: list[np.ndarray] = []
        for i, ((wp, bp), (wv, bv)) in enumerate(zip(pi, v, strict=True)):
            w = np.concatenate([wp, wv], axis=0) if i == 0 else _block_diag(wp, wv)
            self.wt.append(np.ascontiguousarray(w.T))
            self.b.append(np.concatenate([bp, bv]))
        self.n_out = pi[-1][0].shape[0]
        if spec.is_box:
            self.log_std = np.asarray(state["log_std"], dtype=dtype).copy()
            self.std = np.exp(self.log_std)
            # log N(mean + std*z; mean, std) = -|z|^2/2 - sum(log_std) - d/2 log(2 pi)
            self.logp_const = dtype.type(-self.log_std.sum() - 0.5 * spec.act_dim * D.LOG_2PI)

    def _net(self, x: np.ndarray) -> np.ndarray:
        """The fused network on [V, obs_dim] (or on one observation [obs_dim]: a 1-D input
        runs as vector-matrix products, ~20% cheaper per call and bit-identical)."""
        h = x.astype(self.dtype, copy=False)
        last = len(self.wt) - 1
        for i in range(last + 1):
            h = h @ self.wt[i]
            h += self.b[i]
            if i < last:
                np.tanh(h, out=h)
        return h

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised observations [V, obs_dim] -> (dist params [V, P], values [V])."""
        out = self._net(obs)
        head = out[:, : self.n_out]
        if self.spec.is_box:
            head = np.concatenate([head, np.broadcast_to(self.log_std, head.shape)], axis=-1)
        return head, out[:, self.n_out]

    def value(self, obs: np.ndarray) -> np.ndarray:
        return self._net(obs)[:, self.n_out]

    def act_box(
        self, obs: np.ndarray, rngs: list[np.random.Generator]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The actors' hot path for Gaussian policies: (actions, logp, mean, values).

        The log-std is state-independent, so the caller records it once per chunk. One env
        (the paper's layout) takes a 1-D path: the same arithmetic on vectors, fewer and
        cheaper numpy calls (the call count, not the arithmetic, is the cost at this size).
        """
        V = obs.shape[0]
        if len(rngs) != V:
            raise ValueError(f"{V} observations but {len(rngs)} generators")
        d = self.n_out
        if V == 1:
            out = self._net(obs[0])
            mean = out[:d]
            noise = rngs[0].standard_normal(d, dtype=self.dtype)  # = the (1, d) draw
            actions = noise * self.std
            actions += mean
            sq = noise * noise
            logp = _add_reduce(sq, keepdims=True)
            logp *= -0.5
            logp += self.logp_const
            return actions.reshape(1, d), logp, mean.reshape(1, d), out[d:]
        out = self._net(obs)
        mean = out[:, :d]
        noise = np.stack([rng.standard_normal(d, dtype=self.dtype) for rng in rngs])
        actions = noise * self.std
        actions += mean
        logp = _add_reduce(noise * noise, axis=-1)
        logp *= -0.5
        logp += self.logp_const
        return actions, logp, mean, out[:, d]

    def greedy(self, obs: np.ndarray) -> np.ndarray | int:
        """The deterministic action for ONE normalised observation [obs_dim]: the Gaussian's
        mean, or the most likely category (evaluation's hot path: the 1-D network path)."""
        head = self._net(obs)[: self.n_out]
        if self.spec.is_box:
            return head
        return int(head.argmax())

    def sample(
        self, obs: np.ndarray, rngs: list[np.random.Generator], deterministic: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One action per env, each from its own generator (so batching never changes a draw).

        Returns (actions, logp, dist_params, values).
        """
        if self.spec.is_box and not deterministic:
            actions, logp, mean, values = self.act_box(obs, rngs)
            params = np.concatenate([mean, np.broadcast_to(self.log_std, mean.shape)], axis=-1)
            return actions, logp, params, values
        params, values = self.forward(obs)
        if self.spec.is_box:
            actions = params[:, : self.spec.act_dim].copy()
            return actions, log_prob(self.spec, params, actions), params, values
        return (*sample_categorical(params, rngs, deterministic), params, values)


def sample_categorical(
    logits: np.ndarray, rngs: list[np.random.Generator], deterministic: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(actions int64 [V], logp [V]) from logits [V, n]: inverse-CDF draws, one uniform from
    each env's own generator (so the draw never depends on the batch), or the argmax."""
    logp_all = D.categorical_log_softmax(logits)
    if deterministic:
        actions = logp_all.argmax(-1)
    else:
        u = np.array([rng.random() for rng in rngs])
        cdf = np.cumsum(np.exp(logp_all.astype(np.float64)), axis=-1)
        actions = np.minimum((cdf < u[:, None] * cdf[:, -1:]).sum(-1), logits.shape[-1] - 1)
    actions = actions.astype(np.int64)
    return actions, np.take_along_axis(logp_all, actions[:, None], axis=-1)[:, 0]


class TorchPolicy:
    """The CNN's inference on CPU: one batched torch forward over all of an actor's envs (the
    convolutions are where the time goes, so numpy would gain nothing). The same interface as
    :class:`NumpyPolicy` for Discrete actions."""

    def __init__(self, spec: PolicySpec, state: Mapping[str, np.ndarray]):
        if not spec.is_cnn:
            raise ValueError("TorchPolicy runs the CNN policy; vector policies use NumpyPolicy")
        self.spec = spec
        dtype = np.asarray(state["pi.weight"]).dtype
        self.dtype = dtype
        self.net = ActorCritic(spec, dtype=torch.float64 if dtype == np.float64 else torch.float32)
        self.net.requires_grad_(False)
        self.n_out = spec.act_dim
        self.load_weights(state)

    def load_weights(self, state: Mapping[str, np.ndarray]) -> None:
        """New weights into the same network (building one costs ~0.4 s of orthogonal init
        that the weights would overwrite; actors swap weights every policy version)."""
        self.net.load_numpy_state(state)

    def forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frames [V, C, H, W] or [V, C*H*W] -> (logits [V, n], values [V])."""
        return self.net.heads_numpy(obs)

    def value(self, obs: np.ndarray) -> np.ndarray:
        return self.forward(obs)[1]

    def greedy(self, obs: np.ndarray) -> int:
        """The most likely action for ONE frame stack."""
        return int(self.forward(np.asarray(obs)[None])[0][0].argmax())

    def sample(
        self, obs: np.ndarray, rngs: list[np.random.Generator], deterministic: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One action per env from its own generator: (actions, logp, logits, values)."""
        logits, values = self.forward(obs)
        return (*sample_categorical(logits, rngs, deterministic), logits, values)


def inference_policy(
    spec: PolicySpec,
    state: Mapping[str, np.ndarray],
    previous: NumpyPolicy | TorchPolicy | None = None,
) -> NumpyPolicy | TorchPolicy:
    """The actors' and the evaluator's forward for these weights: numpy MLP or torch CNN.
    ``previous``: the policy these weights replace; a CNN of the same spec and dtype is
    reused (its weights overwritten) instead of built again."""
    if not spec.is_cnn:
        return NumpyPolicy(spec, state)
    if (
        isinstance(previous, TorchPolicy)
        and previous.spec == spec
        and previous.dtype == np.asarray(state["pi.weight"]).dtype
    ):
        previous.load_weights(state)
        return previous
    return TorchPolicy(spec, state)
