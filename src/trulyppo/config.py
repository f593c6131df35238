"""Typed training configuration with the paper's presets (docs/algorithm.md).

One flat frozen dataclass; every field has a one-line doc (``metadata["doc"]``), which is also
its ``--flag`` help text; the flag, the ``TRULYPPO_*`` variable and the YAML key come from
:mod:`trulyppo.settings`. Values are validated at construction. Precedence when building a
config: preset (by env and surrogate) < YAML file (``--config``) < TRULYPPO_* environment <
command-line flags.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import yaml

from trulyppo.errors import ConfigError
from trulyppo.settings import RUNTIME_SECTION, check_types, read_yaml, setting
from trulyppo.surrogates import DEFAULTS as SURROGATE_DEFAULTS
from trulyppo.surrogates import SURROGATES, make_surrogate

PRESETS = ("auto", "mujoco", "discrete", "atari")
RUNTIMES = ("ray", "inprocess")
MODES = ("sync", "async")
ENGINES = ("fast", "autograd")
DTYPES = ("float32", "float64")
DEVICES = ("auto", "cpu", "cuda")


#: a documented field: its flag, TRULYPPO_* variable and YAML key come from trulyppo.settings
_f = setting


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; written to ``RUN_DIR/config.yaml``."""

    # --- what to train -----------------------------------------------------------------------
    env_id: str = _f(
        "Hopper-v5",
        "Gymnasium environment id (Box or Discrete actions)",
        flag="--env",
        dest="env_id",
    )
    surrogate: str = _f("truly-ppo", "surrogate objective, one of trulyppo.surrogates.SURROGATES")
    surrogate_params: dict[str, float] = _f(
        {},
        "surrogate parameters (epsilon, alpha, delta, beta, kl_target); unset ones take the preset",
    )
    preset: str = _f(
        "auto",
        "hyperparameter preset: auto (by observation and action space), mujoco, discrete or atari",
    )
    total_steps: int = _f(1_000_000, "environment steps to train for")
    seed: int = _f(0, "seed of envs (seed + global env index), networks and minibatch order")
    # --- batch layout ------------------------------------------------------------------------
    actors: int = _f(
        2, "actor processes (in-process: collectors); total envs = actors x envs_per_actor"
    )
    envs_per_actor: int = _f(1, "environments stepped in lock-step by each actor")
    steps_per_env: int = _f(1024, "steps per env per chunk; batch = actors x envs_per_actor x this")
    # --- optimisation ------------------------------------------------------------------------
    epochs: int = _f(10, "passes over each batch")
    minibatches: int = _f(32, "minibatches per epoch")
    lr: float = _f(3e-4, "Adam learning rate")
    anneal_lr: bool = _f(False, "anneal the learning rate linearly to 0")
    anneal_clip: bool = _f(
        False, "anneal epsilon, delta and the value clip linearly to 0 (the Atari setting)"
    )
    adam_eps: float = _f(1e-5, "Adam epsilon")
    max_grad_norm: float = _f(0.5, "global gradient-norm clip over policy and value parameters")
    vf_coef: float = _f(0.5, "weight of the value loss 0.5*mean(max(clipped, unclipped)) (PPO2)")
    ent_coef: float = _f(0.0, "weight of the entropy bonus")
    value_clip: float = _f(0.2, "PPO2 value-loss clip range")
    gamma: float = _f(0.99, "discount factor")
    gae_lambda: float = _f(0.95, "GAE lambda")
    # --- networks and normalisation ----------------------------------------------------------
    hidden: tuple[int, ...] = _f((64, 64), "hidden layer sizes of the policy and the value MLP")
    init_log_std: float = _f(0.0, "initial log-std of the Gaussian policy")
    normalize_obs: bool = _f(True, "running mean/std observation normalisation, clipped to +-10")
    normalize_reward: bool = _f(True, "scale rewards by the running std of the discounted return")
    reset_reward_return: bool = _f(
        True,
        "reset the reward scaler's discounted return at episode end (false: never, as the "
        "authors' baselines code)",
    )
    bootstrap_truncation: bool = _f(
        True,
        "bootstrap a time-limit truncation from V(final observation) (false: treat it as a "
        "termination, as the authors' code)",
    )
    clip_actions: bool = _f(
        True,
        "clip Box actions to the action bounds before env.step; the log-prob stays the raw "
        "sample's (false: step the raw sample, as the authors' code)",
    )
    engine: str = _f("fast", "update engine: fast (hand-written backward) or autograd (reference)")
    dtype: str = _f("float32", "floating-point type of the networks and the update")
    device: str = _f(
        "auto",
        "where the learner's update runs: auto (CUDA if torch sees a GPU and the engine is "
        "autograd, else cpu), cpu or cuda; actors always run on the CPU",
    )
    # --- runtime -----------------------------------------------------------------------------
    runtime: str = _f("ray", "ray (actors in Ray processes, Zenoh transport) or inprocess")
    mode: str = _f("sync", "sync (paper-faithful, on-policy) or async (actors never wait)")
    max_policy_lag: int = _f(1, "async: drop chunks more than this many versions old")
    checkpoint_every: int = _f(10, "updates between checkpoints (0: only the final one)")
    # --- evaluation (the paper's protocol: one greedy episode after every update) -----------
    eval_every: int = _f(0, "updates between deterministic evaluations (0: none; the paper: 1)")
    eval_episodes: int = _f(1, "greedy episodes per evaluation, written to evals.jsonl")
    keep_checkpoints: int = _f(3, "checkpoints kept in RUN_DIR/checkpoints")

    # ------------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        check_types(self, ("int", "float", "bool"))  # env_id and hidden: their own messages
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ConfigError("env_id must be a non-empty string")
        _choice("surrogate", self.surrogate, tuple(SURROGATES))
        _choice("preset", self.preset, PRESETS)
        _choice("runtime", self.runtime, RUNTIMES)
        _choice("mode", self.mode, MODES)
        _choice("engine", self.engine, ENGINES)
        _choice("dtype", self.dtype, DTYPES)
        _choice("device", self.device, DEVICES)
        if self.device == "cuda" and self.engine != "autograd":
            raise ConfigError("device cuda needs engine autograd (the fast engine is CPU-only)")
        try:
            make_surrogate(self.surrogate, **self.surrogate_params)
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None
        positive = (
            "total_steps",
            "actors",
            "envs_per_actor",
            "steps_per_env",
            "epochs",
            "minibatches",
            "lr",
            "adam_eps",
            "max_grad_norm",
            "keep_checkpoints",
            "eval_episodes",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "vf_coef",
            "ent_coef",
            "value_clip",
            "max_policy_lag",
            "checkpoint_every",
            "eval_every",
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if not isinstance(self.hidden, tuple):
            # frozen configs stay hashable; from_mapping converts lists
            object.__setattr__(self, "hidden", tuple(self.hidden))
        if not self.hidden or any(
            isinstance(h, bool) or not isinstance(h, int) or h <= 0 for h in self.hidden
        ):
            raise ConfigError(f"hidden must be positive layer sizes, got {self.hidden}")
        if self.batch_size < self.minibatches:
            raise ConfigError(
                f"batch of {self.batch_size} samples (actors x envs_per_actor x steps_per_env) "
                f"cannot make {self.minibatches} minibatches"
            )
        if self.batch_size % self.minibatches:
            raise ConfigError(
                f"batch of {self.batch_size} samples is not divisible into {self.minibatches} "
                "equal minibatches"
            )

    # ------------------------------------------------------------------------------------------
    @property
    def num_envs(self) -> int:
        """Environments in all: actors x envs_per_actor."""
        return self.actors * self.envs_per_actor

    @property
    def batch_size(self) -> int:
        """Samples per update."""
        return self.num_envs * self.steps_per_env

    @property
    def resolved_surrogate_params(self) -> dict[str, float]:
        """The surrogate's parameters with its defaults filled in."""
        return dict(make_surrogate(self.surrogate, **self.surrogate_params).params)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["surrogate_params"] = self.resolved_surrogate_params
        return d

    def to_yaml(self, path: Path) -> None:
        path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Build from a plain mapping (YAML); unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown config keys {unknown}; valid keys: {sorted(known)}")
        kw = dict(data)
        types = {f.name: f.type for f in fields(cls)}
        for k, v in kw.items():
            # YAML 1.1 reads "3e-4" as a string; accept numeric strings for numeric fields
            if isinstance(v, str) and types.get(k) == "float":
                try:
                    kw[k] = float(v)
                except ValueError:
                    raise ConfigError(f"{k} must be a finite number, got {v!r}") from None
        if "hidden" in kw:
            if not isinstance(kw["hidden"], list | tuple):
                raise ConfigError(f"hidden must be a list of layer sizes, got {kw['hidden']!r}")
            kw["hidden"] = tuple(kw["hidden"])
        if "surrogate_params" in kw:
            sp = kw["surrogate_params"] or {}
            if not isinstance(sp, Mapping):
                raise ConfigError("surrogate_params must be a mapping")
            kw["surrogate_params"] = dict(sp)
        try:
            return cls(**kw)
        except TypeError as e:
            raise ConfigError(str(e)) from None


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(choices)}; got {value!r}")


def field_docs() -> dict[str, str]:
    """Field name -> one-line doc."""
    return {f.name: f.metadata.get("doc", "") for f in fields(TrainConfig)}


def field_defaults() -> dict[str, Any]:
    out = {}
    for f in fields(TrainConfig):
        if f.default is not MISSING:
            out[f.name] = f.default
        elif f.default_factory is not MISSING:
            out[f.name] = f.default_factory()
    return out


# --- presets ---------------------------------------------------------------------------------
# Every number below is a row of docs/algorithm.md "Defaults per task" (the paper's appendix
# tables); tests/unit/test_presets.py holds each row to that document.

#: the paper's per-task MuJoCo overrides (its MuJoCo table): Humanoid's batch, both log-stds
TASK_OVERRIDES: dict[str, dict[str, Any]] = {
    "Humanoid": {
        "envs_per_actor": 32,  # 2 actors x 32 envs = the paper's 64 envs
        "steps_per_env": 1024,  # batch 65536
        "minibatches": 64,  # minibatch 1024
        "total_steps": 20_000_000,
        "init_log_std": -1.34,
    },
    "HalfCheetah": {"init_log_std": -1.34},
}
TASK_SURROGATE_OVERRIDES: dict[str, dict[str, dict[str, float]]] = {
    "Humanoid": {
        "ppo-rb": {"alpha": 0.02},
        "tr-ppo": {"delta": 0.05},
        "truly-ppo": {"delta": 0.05},
    },
}
#: the paper's Atari setting (its Atari table and the baselines Atari defaults it builds on),
#: used for Discrete action spaces: lr, epsilon, delta and the value clip anneal linearly to 0
DISCRETE_PRESET: dict[str, Any] = {
    "actors": 2,
    "envs_per_actor": 4,  # 8 envs
    "steps_per_env": 128,
    "minibatches": 4,
    "epochs": 4,
    "lr": 2.5e-4,
    "anneal_lr": True,
    "anneal_clip": True,
    "ent_coef": 0.01,
    "value_clip": 0.1,  # the authors' code clips the value with the (annealed) 0.1 cliprange
}
DISCRETE_SURROGATE_OVERRIDES: dict[str, dict[str, float]] = {
    "ppo": {"epsilon": 0.1},
    "ppo-rb": {"epsilon": 0.1, "alpha": 0.01},
    "tr-ppo": {"delta": 0.001},
    "truly-ppo": {"delta": 0.0008, "alpha": 20.0},
    # not in the paper's Atari table: the authors' code's Atari values ...
    "tr-ppo-rb-ratio": {"delta": 0.001, "alpha": 0.05},
    # ... and, where their code has none either, ppo's and tr-ppo's (docs/algorithm.md)
    "ppo-direct": {"epsilon": 0.1},
    "tr-ppo-direct": {"delta": 0.001},
}


def _task_family(env_id: str) -> str:
    return env_id.split("/")[-1].split("-")[0]


#: the paper's Atari setting proper: DISCRETE_PRESET (one definition of its hyperparameters and
#: surrogate values) on image frames, plus what frames need: the CNN trains with the torch
#: engine, frames are scaled by 1/255 in the network (no running normalisation) and rewards
#: are clipped to their sign by the env (no return scaling), as in the baselines' Atari runs
ATARI_PRESET: dict[str, Any] = {
    **DISCRETE_PRESET,
    "total_steps": 10_000_000,
    "engine": "autograd",
    "normalize_obs": False,
    "normalize_reward": False,
}


def preset_kind(preset: str, discrete: bool, image: bool = False) -> str:
    """The preset ``auto`` stands for: atari for image frames, discrete, else mujoco."""
    if preset != "auto":
        return preset
    return "atari" if image else ("discrete" if discrete else "mujoco")


def preset_values(
    env_id: str, surrogate: str, preset: str, discrete: bool, image: bool = False
) -> dict[str, Any]:
    """Field values of the preset for this env and surrogate (before YAML and flags)."""
    kind = preset_kind(preset, discrete, image)
    values: dict[str, Any] = {}
    params: dict[str, float] = dict(SURROGATE_DEFAULTS.get(surrogate, {}))
    if kind in ("discrete", "atari"):
        values.update(ATARI_PRESET if kind == "atari" else DISCRETE_PRESET)
        params.update(DISCRETE_SURROGATE_OVERRIDES.get(surrogate, {}))
    else:
        fam = _task_family(env_id)
        values.update(TASK_OVERRIDES.get(fam, {}))
        params.update(TASK_SURROGATE_OVERRIDES.get(fam, {}).get(surrogate, {}))
    values["surrogate_params"] = params
    return values


def build_config(
    overrides: Mapping[str, Any],
    yaml_path: Path | None = None,
    discrete: bool | None = None,
    image: bool = False,
) -> TrainConfig:
    """preset < YAML < overrides. ``discrete`` (and ``image``: frame observations) tell the
    preset the spaces (``discrete`` None: probe the env for both)."""
    data: dict[str, Any] = {}
    if yaml_path is not None:
        data.update(read_yaml(Path(yaml_path)))
        data.pop(RUNTIME_SECTION, None)  # RuntimeOptions' section, read by its own layers
    # surrogate params merge key by key across the layers
    sp: dict[str, float] = {}
    for layer in (data, overrides):
        layer_sp = layer.get("surrogate_params") or {}
        if not isinstance(layer_sp, Mapping):
            raise ConfigError("surrogate_params must be a mapping of parameter names to numbers")
        sp.update(layer_sp)
    data.update({k: v for k, v in overrides.items() if k != "surrogate_params"})
    defaults = field_defaults()
    env_id = data.get("env_id", defaults["env_id"])
    surrogate = data.get("surrogate", defaults["surrogate"])
    preset = data.get("preset", defaults["preset"])
    # checked before they are used to probe the env or look up presets
    if not isinstance(env_id, str) or not env_id:
        raise ConfigError(f"env_id must be a non-empty string, got {env_id!r}")
    _choice("surrogate", surrogate, tuple(SURROGATES))
    _choice("preset", preset, PRESETS)
    if discrete is None:
        from trulyppo.envs import probe_env

        info = probe_env(env_id)
        discrete, image = info.action_kind == "discrete", info.is_image
    base = preset_values(env_id, surrogate, preset, discrete, image)
    # a param the surrogate doesn't take (YAML/flags) is still an error, from make_surrogate
    base_params = base.pop("surrogate_params")
    merged = {**base, **data}
    merged["surrogate_params"] = {**base_params, **sp}
    cfg = TrainConfig.from_mapping(merged)
    if image:
        _check_image_config(cfg)
    return cfg


def _check_image_config(cfg: TrainConfig) -> None:
    """What the CNN path cannot do, refused here rather than failing in an actor."""
    if cfg.engine != "autograd":
        raise ConfigError(
            f"{cfg.env_id} has image observations: the CNN trains with engine autograd "
            f"(got {cfg.engine}; the fast engine is written for the MLPs)"
        )
    if cfg.normalize_obs:
        raise ConfigError(
            f"{cfg.env_id} has image observations: the CNN scales frames by 1/255, so "
            "normalize_obs must be false"
        )


def with_changes(cfg: TrainConfig, **changes: Any) -> TrainConfig:
    """A validated copy with some fields replaced."""
    return replace(cfg, **changes)
