"""The learner's algorithm, independent of where the chunks come from.

Per update (docs/algorithm.md): normalise each chunk's raw observations with the normaliser
state its policy version was shipped with (so the first minibatch has ratio == 1 and KL == 0), scale
rewards by the running std of the discounted return, GAE per env stream, normalise advantages
over the whole batch, run E x M minibatch steps with the selected surrogate, measure the
diagnostics with the final parameters, adapt ppo-penalty's beta, then fold the batch's raw
observations into the normaliser that ships with the next version.

Samples an actor marked invalid (``Chunk.valid``: the episode its env broke) never reach the
batch, the advantage normalisation, the reward scaler's statistics or the observation
normaliser; GAE is cut at them. A chunk with ``seq == 0`` comes from a fresh collector (new run
or restarted actor): its envs' running discounted returns are forgotten, and since GAE runs per
chunk (each chunk's tail bootstraps from its own ``bootstrap_values``), no advantage ever chains
across chunks, so none can chain across an actor's incarnations.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import time
import uuid
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from trulyppo import pin_threads
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.envs import policy_spec_for, probe_env
from trulyppo.errors import ConfigError
from trulyppo.gae import gae, normalize_advantages
from trulyppo.normalize import RewardScaler, RunningMeanStd, normalize_obs
from trulyppo.policy import ActorCritic, PolicySpec
from trulyppo.surrogates import make_surrogate
from trulyppo.update import Batch, Updater, UpdateSettings, UpdateStats, make_updater

#: actor ids of the actors a learner starts itself: Ray slots (``actor-<i>.<token>``) and
#: in-process collectors (``inproc-<i>``), i below the configured number of actors
_MANAGED_RE = re.compile(r"actor-(\d{1,6})\.[A-Za-z0-9]{1,16}|inproc-(\d{1,6})")
#: the minibatch-order generator's stream, apart from the envs' seeds
_MINIBATCH_STREAM = 0x5EED


@dataclass(frozen=True)
class UpdateResult:
    """What one update produced."""

    stats: UpdateStats
    #: the updates.jsonl fields known to the learner (the loop adds timing)
    record: dict[str, Any]
    #: finished episodes as (env_steps, return, length)
    episodes: list[tuple[int, float, int]]
    #: policy lag of each chunk of the batch, in versions
    lags: np.ndarray
    #: env errors reported in the batch's chunks, by reason
    env_errors: dict[str, int]


def policy_spec(cfg: TrainConfig) -> PolicySpec:
    return policy_spec_for(probe_env(cfg.env_id), cfg.hidden, cfg.init_log_std)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``n`` inside the block (restored after)."""
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def resolve_device(cfg: TrainConfig) -> str:
    """``device`` as torch names it: auto picks CUDA for the torch engine when torch sees a
    GPU; an explicit cuda without one is a ConfigError (not a silent fall-back)."""
    cuda = torch.cuda.is_available()
    if cfg.device == "auto":
        return "cuda" if cuda and cfg.engine == "autograd" else "cpu"
    if cfg.device == "cuda" and not cuda:
        raise ConfigError(
            f"device cuda: torch {torch.__version__} sees no CUDA GPU on this machine "
            "(use --device auto or cpu)"
        )
    return cfg.device


class Learner:
    """Owns the networks, optimiser, normalisers, surrogate and counters of one run."""

    def __init__(self, cfg: TrainConfig, run_id: str):
        pin_threads()
        self.cfg = cfg
        self.run_id = run_id
        #: identifies this run's checkpoints (a resume never loads another run's)
        self.run_uuid = uuid.uuid4().hex
        self.spec = policy_spec(cfg)
        dtype = torch.float32 if cfg.dtype == "float32" else torch.float64
        self.model = ActorCritic(self.spec, seed=cfg.seed, dtype=dtype)
        self.settings = UpdateSettings(
            epochs=cfg.epochs,
            minibatches=cfg.minibatches,
            lr=cfg.lr,
            adam_eps=cfg.adam_eps,
            max_grad_norm=cfg.max_grad_norm,
            vf_coef=cfg.vf_coef,
            ent_coef=cfg.ent_coef,
            value_clip=cfg.value_clip,
        )
        #: the update engine, used only through the Updater interface (optimiser state included)
        self.device = resolve_device(cfg)
        #: torch threads of the update: the CNN's convolutions use every core in sync mode,
        #: where the actors wait for the weights during the update (one thread otherwise: the
        #: MLPs are too small for a pool, and async actors keep the other cores busy)
        self.update_threads = (
            len(os.sched_getaffinity(0)) if self.spec.is_cnn and cfg.mode == "sync" else 1
        )
        self.updater: Updater = make_updater(cfg.engine, self.model, self.settings, self.device)
        self.surrogate = make_surrogate(cfg.surrogate, **cfg.surrogate_params)
        self.obs_rms = RunningMeanStd((self.spec.obs_dim,))
        self.reward_scaler = RewardScaler(cfg.gamma, reset=cfg.reset_reward_return)
        self.rng = np.random.default_rng([cfg.seed, _MINIBATCH_STREAM])
        self.version = 0
        self.env_steps = 0
        #: steps of external actors' chunks trained on (not counted in env_steps)
        self.external_steps = 0
        self.updates = 0
        self.episodes = 0
        self.recent_returns: deque[float] = deque(maxlen=10)
        # normaliser state each recent policy version was shipped with (async chunks lag)
        self.norm_history: dict[int, dict[str, np.ndarray]] = {0: self.obs_rms.state()}

    def is_managed(self, actor_id: str) -> bool:
        """True for the learner's own actors; every other chunk is external: it trains, but its
        steps do not count toward total_steps and it never moves the normalisers or the logs."""
        m = _MANAGED_RE.fullmatch(actor_id)
        return m is not None and int(m.group(1) or m.group(2)) < self.cfg.actors

    # --- what actors get ---------------------------------------------------------------------
    def weights_message(self) -> WeightsMessage:
        return WeightsMessage(
            run_id=self.run_id,
            policy_version=self.version,
            state=self.model.numpy_state(),
            # no normaliser state = "do not normalise" (tells standalone actors too)
            obs_norm=self.norm_history[self.version] if self.cfg.normalize_obs else {},
            surrogate=self.surrogate.name,
            surrogate_params=dict(self.surrogate.params),
            mode=self.cfg.mode,
        )

    def recent_mean(self) -> float:
        """Mean return of the last 10 finished episodes (NaN before the first)."""
        return float(np.mean(self.recent_returns)) if self.recent_returns else math.nan

    # --- one update --------------------------------------------------------------------------
    def _anneal(self) -> None:
        # the fraction of training left before this update: 1 at the first update, as the
        # baselines schedule f = 1 - (update - 1) / updates
        frac = 1.0 - self.env_steps / self.cfg.total_steps
        frac = max(frac, 1e-8)
        if self.cfg.anneal_clip:
            self.surrogate.set_anneal(frac)
        if self.cfg.anneal_lr or self.cfg.anneal_clip:
            lr = self.cfg.lr * (frac if self.cfg.anneal_lr else 1.0)
            clip = self.cfg.value_clip * (frac if self.cfg.anneal_clip else 1.0)
            self.updater.set_schedule(lr, clip)

    def _advantages(self, c: Chunk, all_valid: bool, own: bool) -> tuple[np.ndarray, np.ndarray]:
        """(advantages, returns) [T, V] of one chunk: reward scaling, then GAE
        (docs/algorithm.md "The update", 2 and 3); invalid steps cut both."""
        cfg = self.cfg
        if cfg.bootstrap_truncation:
            term_c, trunc_c = c.terminated, c.truncated
        else:  # the authors' code: a time limit ends the return like a termination
            term_c, trunc_c = c.terminated | c.truncated, np.zeros_like(c.truncated)
        rewards = c.rewards
        if cfg.normalize_reward:
            rewards = self.reward_scaler.scale(
                c.rewards,
                term_c | trunc_c,
                c.env_ids,
                update=own,
                valid=None if all_valid else c.valid,
            )
        final_values = np.zeros((c.num_steps, c.num_envs))
        final_values.reshape(-1)[c.final_index] = c.final_values
        # an invalid step ends its (discarded) episode: no value flows back across it
        terminated = term_c if all_valid else (term_c | ~c.valid)
        return gae(
            rewards,
            c.values,
            terminated,
            trunc_c,
            final_values,
            c.bootstrap_values,
            cfg.gamma,
            cfg.gae_lambda,
        )

    def make_batch(self, chunks: Sequence[Chunk]) -> tuple[Batch, list[tuple[int, float, int]]]:
        """Chunks -> one flat Batch, plus the finished episodes as (env_steps, return, length)."""
        cfg = self.cfg
        chunks = sorted(chunks, key=lambda c: int(c.env_ids.min()))
        total_envs = sum(c.num_envs for c in chunks if self.is_managed(c.actor_id))
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("obs", "act", "logp", "dist", "val", "ret", "adv")
        }
        episodes: list[tuple[int, float, int]] = []
        for c in chunks:
            T, V = c.num_steps, c.num_envs
            if c.seq == 0:
                # a fresh collector (new run, restarted actor): its episodes start anew, so the
                # discounted return of the old incarnation must not carry over
                for e in c.env_ids:
                    self.reward_scaler.forget(int(e))
            norm = self.norm_history[c.policy_version]
            obs = normalize_obs(c.obs, norm) if cfg.normalize_obs else c.obs
            all_valid = bool(c.valid.all())
            own = self.is_managed(c.actor_id)
            adv, ret = self._advantages(c, all_valid, own)
            keep = None if all_valid else c.valid.reshape(-1)

            def take(a: np.ndarray, keep: np.ndarray | None = keep) -> np.ndarray:
                return a if keep is None else a[keep]

            parts["obs"].append(take(obs.reshape(T * V, -1)))
            parts["act"].append(take(c.actions.reshape(T * V, *c.actions.shape[2:])))
            parts["logp"].append(take(c.logp.reshape(-1)))
            parts["dist"].append(take(c.dist_params.reshape(T * V, -1)))
            parts["val"].append(take(c.values.reshape(-1)))
            parts["ret"].append(take(ret.reshape(-1)))
            parts["adv"].append(take(adv.reshape(-1)))
            if not own:
                continue  # an external actor's episodes are not the run's learning curve
            for r, n, t in zip(c.episode_returns, c.episode_lengths, c.episode_end_t, strict=True):
                episodes.append((self.env_steps + (int(t) + 1) * total_envs, float(r), int(n)))
        adv = np.concatenate(parts["adv"])
        batch = Batch(
            obs=np.concatenate(parts["obs"]),
            actions=np.concatenate(parts["act"]),
            logp_old=np.concatenate(parts["logp"]),
            dist_old=np.concatenate(parts["dist"]),
            values_old=np.concatenate(parts["val"]),
            returns=np.concatenate(parts["ret"]),
            adv=normalize_advantages(adv) if adv.size else adv,  # all invalid: skipped
        )
        episodes.sort()
        return batch, episodes

    def train_on(self, chunks: Sequence[Chunk]) -> UpdateResult:
        """One update on these chunks.

        With fewer valid samples than minibatches (every env of the batch broke) the optimiser
        step is skipped, but the version still advances so sync actors are released; the record
        then has ``skipped: true`` and no optimisation statistics.
        """
        if not chunks:
            raise ValueError("train_on needs at least one chunk")
        self._anneal()
        batch, episodes = self.make_batch(chunks)
        lags = np.array([self.version - c.policy_version for c in chunks], np.float64)
        env_errors: dict[str, int] = {}
        for c in chunks:
            for reason, n in c.env_errors.items():
                env_errors[reason] = env_errors.get(reason, 0) + int(n)
        invalid = sum(c.env_steps - c.num_valid for c in chunks)
        skipped = len(batch) < self.cfg.minibatches
        t0 = time.perf_counter()
        with torch_threads(self.update_threads):
            stats = None if skipped else self.updater.update(batch, self.surrogate, self.rng)
        update_seconds = time.perf_counter() - t0
        if stats is not None:
            self.surrogate.after_update(stats.kl_mean)
        if self.cfg.normalize_obs:
            self._fold_observations(chunks)
        self.version += 1
        self.norm_history[self.version] = self.obs_rms.state()
        for v in [v for v in self.norm_history if v < self.version - self.cfg.max_policy_lag - 1]:
            del self.norm_history[v]
        external = [c for c in chunks if not self.is_managed(c.actor_id)]
        # --total-steps counts the learner's own actors' steps (external ones are extra data)
        self.env_steps += sum(c.env_steps for c in chunks) - sum(c.env_steps for c in external)
        self.external_steps += sum(c.env_steps for c in external)
        self.updates += 1
        self.episodes += len(episodes)
        self.recent_returns.extend(r for _, r, _ in episodes)
        rec: dict[str, Any] = {
            "update": self.updates,
            "env_steps": self.env_steps,
            **(stats.record() if stats is not None else {"skipped": True}),
            "episode_return_mean": self.recent_mean(),
            "episodes": self.episodes,
            "policy_version": self.version,
            "policy_lag_max": float(lags.max()),
            "policy_lag_mean": float(lags.mean()),
            "chunks": len(chunks),
            # chunks from actors the learner did not start (``trulyppo actor``)
            "external_chunks": len(external),
            "external_steps": self.external_steps,
            "update_seconds": update_seconds,
            "samples": len(batch),
            # samples of broken episodes the actors discarded, and the env errors behind them
            "invalid_samples": invalid,
            "env_errors": sum(env_errors.values()),
        }
        params = self.surrogate.params
        if self.surrogate.name == "ppo-penalty":
            rec["beta"] = float(params["beta"])
        if stats is None:
            stats = _skipped_stats()
        return UpdateResult(stats, rec, episodes, lags, env_errors)

    def _fold_observations(self, chunks: Sequence[Chunk]) -> None:
        """The batch's valid raw observations of the learner's own actors into the normaliser
        that ships with the next version (untrusted observations never move it)."""
        for c in chunks:
            if self.is_managed(c.actor_id):
                flat = c.obs.reshape(-1, self.spec.obs_dim)
                self.obs_rms.update(flat if c.valid.all() else flat[c.valid.reshape(-1)])

    # --- checkpoint state --------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "format": "trulyppo-checkpoint/1",
            "config": self.cfg.to_dict(),
            "run_id": self.run_id,
            "run_uuid": self.run_uuid,
            "weights": self.model.numpy_state(),
            "optimizer": self.updater.optimizer_state(),
            "obs_rms": self.obs_rms.state(),
            "norm_history": {str(k): v for k, v in self.norm_history.items()},
            "reward_scaler": self.reward_scaler.state(),
            "surrogate": self.surrogate.state(),
            "policy_version": self.version,
            "env_steps": self.env_steps,
            "external_steps": self.external_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "recent_returns": list(self.recent_returns),
            "rng": _rng_state_to_plain(self.rng),
        }

    def load_state(self, st: Mapping[str, Any]) -> None:
        if st.get("run_uuid") is not None:
            self.run_uuid = str(st["run_uuid"])
        self.model.load_numpy_state(st["weights"])
        self.updater.load_parameters()
        self.updater.load_optimizer_state(st["optimizer"])
        self.obs_rms.load_state(st["obs_rms"])
        self.norm_history = {int(k): dict(v) for k, v in st["norm_history"].items()}
        self.reward_scaler.load_state(st["reward_scaler"])
        self.surrogate.load_state(dict(st["surrogate"]))
        self.version = int(st["policy_version"])
        self.env_steps = int(st["env_steps"])
        self.external_steps = int(st.get("external_steps", 0))
        self.updates = int(st["updates"])
        self.episodes = int(st["episodes"])
        self.recent_returns = deque((float(x) for x in st["recent_returns"]), maxlen=10)
        self.rng.bit_generator.state = _rng_state_from_plain(st["rng"])


def _skipped_stats() -> UpdateStats:
    """Statistics of an update that did not run: every required field NaN (never logged)."""
    required = [
        f.name
        for f in dataclasses.fields(UpdateStats)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    values: dict[str, Any] = dict.fromkeys(required, math.nan)
    return UpdateStats(**values)


def _rng_state_to_plain(rng: np.random.Generator) -> dict[str, Any]:
    s = rng.bit_generator.state
    # PCG64 state ints exceed 64 bits: store them as decimal strings
    return {
        "bit_generator": s["bit_generator"],
        "state": str(s["state"]["state"]),
        "inc": str(s["state"]["inc"]),
        "has_uint32": int(s["has_uint32"]),
        "uinteger": int(s["uinteger"]),
    }


def _rng_state_from_plain(d: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": int(d["has_uint32"]),
        "uinteger": int(d["uinteger"]),
    }
