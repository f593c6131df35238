"""Experience collection: V environments stepped in lock-step with one batched policy forward.

Used unchanged by the actor service (inside a Ray actor) and by the in-process runtime, so a
distributed run and an in-process run of the same config produce the same chunks.

Determinism: env ``i`` (global index) is reset once with ``seed + i``, and its action noise comes
from its own generator seeded ``(seed, i)``; batching several envs into one forward never changes
a draw. Envs keep running across chunks (an episode may span chunks); the chunk carries what the
learner needs to bootstrap at its end.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from trulyppo.chunk import Chunk
from trulyppo.envs import make_env, probe_env
from trulyppo.normalize import CLIP, EPS
from trulyppo.policy import NumpyPolicy, PolicySpec


@dataclass
class CollectTimes:
    """Seconds spent in one chunk's collection, by part (for the performance breakdown)."""

    env_step: float = 0.0
    inference: float = 0.0
    total: float = 0.0


class Collector:
    """Owns V envs and produces fixed-length ``Chunk``s under the weights it was given."""

    def __init__(
        self,
        env_id: str,
        env_ids: Sequence[int],
        seed: int,
        spec: PolicySpec,
        steps_per_env: int,
        run_id: str,
        actor_id: str,
        normalize: bool = True,
    ):
        info = probe_env(env_id)
        self.spec = spec
        self.env_ids = np.asarray(env_ids, np.int64)
        self.steps = int(steps_per_env)
        self.run_id, self.actor_id = run_id, actor_id
        self.normalize = normalize
        self.envs = [make_env(env_id) for _ in env_ids]
        self.rngs = [np.random.default_rng([seed, int(i)]) for i in env_ids]
        self.low = np.asarray(info.action_low) if spec.is_box else None
        self.high = np.asarray(info.action_high) if spec.is_box else None
        self.obs = np.stack(
            [
                np.asarray(env.reset(seed=seed + int(i))[0], np.float64).reshape(-1)
                for env, i in zip(self.envs, env_ids, strict=True)
            ]
        )
        self.ep_return = np.zeros(len(env_ids))
        self.ep_length = np.zeros(len(env_ids), np.int64)
        self.seq = 0
        self.policy: NumpyPolicy | None = None
        self.norm_mean: np.ndarray | None = None
        self.norm_denom: np.ndarray | None = None
        self.policy_version = -1
        self.times = CollectTimes()

    def set_weights(
        self, version: int, state: Mapping[str, np.ndarray], obs_norm: Mapping[str, np.ndarray]
    ) -> None:
        """Swap in new weights; called between chunks only."""
        self.policy = NumpyPolicy(self.spec, state)
        if obs_norm:
            mean = np.asarray(obs_norm["mean"], np.float64)
            var = np.asarray(obs_norm["var"], np.float64)
            # the same arithmetic as trulyppo.normalize.normalize_obs, with the sqrt hoisted
            self.norm_mean, self.norm_denom = mean, np.sqrt(var + EPS)
        else:  # the learner does not normalise observations
            self.norm_mean = self.norm_denom = None
        self.policy_version = int(version)

    def _norm(self, obs: np.ndarray) -> np.ndarray:
        if not self.normalize or self.norm_mean is None or self.norm_denom is None:
            return obs
        out = obs - self.norm_mean
        out /= self.norm_denom
        np.minimum(out, CLIP, out=out)
        np.maximum(out, -CLIP, out=out)
        return out

    def collect(self) -> Chunk:
        """Step every env ``steps_per_env`` times and return the chunk."""
        if self.policy is None:
            raise RuntimeError("collect() before set_weights()")
        policy = self.policy
        box = self.spec.is_box
        T, V, D = self.steps, len(self.envs), self.spec.obs_dim
        P = self.spec.dist_param_dim
        A = self.spec.act_dim
        obs_buf = np.empty((T, V, D), np.float64)
        act_buf = np.empty((T, V, A), policy.dtype) if box else np.empty((T, V), np.int64)
        logp_buf = np.empty((T, V), policy.dtype)
        dist_buf = np.empty((T, V, P), policy.dtype)
        if box:
            dist_buf[:, :, A:] = policy.log_std  # state-independent: written once per chunk
        val_buf = np.empty((T, V), policy.dtype)
        rew_buf = np.empty((T, V), np.float64)
        term_buf = np.zeros((T, V), bool)
        trunc_buf = np.zeros((T, V), bool)
        final_index: list[int] = []
        final_obs: list[np.ndarray] = []
        ep_ret: list[float] = []
        ep_len: list[int] = []
        ep_t: list[int] = []
        rngs = self.rngs
        envs = self.envs
        low = self.low if self.low is not None else np.full(A, -np.inf)
        high = self.high if self.high is not None else np.full(A, np.inf)
        t_inf = t_env = 0.0
        clock = time.perf_counter
        t0 = clock()
        obs = self.obs
        for t in range(T):
            ta = clock()
            obs_buf[t] = obs
            if box:
                actions, logp, mean, values = policy.act_box(self._norm(obs), rngs)
                dist_buf[t, :, :A] = mean
                env_actions = np.minimum(np.maximum(actions, low), high)
            else:
                actions, logp, params, values = policy.sample(self._norm(obs), rngs)
                dist_buf[t] = params
                env_actions = actions
            act_buf[t] = actions
            logp_buf[t] = logp
            val_buf[t] = values
            tb = clock()
            next_obs = np.empty_like(obs)
            for i in range(V):
                env = envs[i]
                o, r, term, trunc, _ = env.step(env_actions[i])
                rew_buf[t, i] = r
                self.ep_return[i] += r
                self.ep_length[i] += 1
                if term or trunc:
                    term_buf[t, i] = bool(term)
                    trunc_buf[t, i] = bool(trunc) and not term
                    if trunc_buf[t, i]:
                        final_index.append(t * V + i)
                        final_obs.append(np.asarray(o, np.float64).reshape(-1))
                    ep_ret.append(float(self.ep_return[i]))
                    ep_len.append(int(self.ep_length[i]))
                    ep_t.append(t)
                    self.ep_return[i] = 0.0
                    self.ep_length[i] = 0
                    o = env.reset()[0]
                next_obs[i] = np.ravel(o)
            obs = next_obs
            t_inf += tb - ta
            t_env += clock() - tb
        self.obs = obs
        fobs = np.stack(final_obs) if final_obs else np.zeros((0, D))
        fval = policy.value(self._norm(fobs)) if final_obs else np.zeros(0, policy.dtype)
        chunk = Chunk(
            run_id=self.run_id,
            actor_id=self.actor_id,
            seq=self.seq,
            policy_version=self.policy_version,
            env_ids=self.env_ids.copy(),
            obs=obs_buf,
            actions=act_buf,
            logp=logp_buf,
            dist_params=dist_buf,
            values=val_buf,
            rewards=rew_buf,
            terminated=term_buf,
            truncated=trunc_buf,
            final_index=np.asarray(final_index, np.int64),
            final_obs=fobs,
            final_values=np.asarray(fval),
            bootstrap_obs=obs.copy(),
            bootstrap_values=policy.value(self._norm(obs)),
            episode_returns=np.asarray(ep_ret, np.float64),
            episode_lengths=np.asarray(ep_len, np.int64),
            episode_end_t=np.asarray(ep_t, np.int64),
        )
        self.seq += 1
        self.times = CollectTimes(t_env, t_inf, time.perf_counter() - t0)
        return chunk

    def close(self) -> None:
        for env in self.envs:
            env.close()
