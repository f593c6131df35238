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
from trulyppo.normalize import normalize_obs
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
        self.norm_state: Mapping[str, np.ndarray] | None = None
        self.policy_version = -1
        self.times = CollectTimes()

    def set_weights(
        self, version: int, state: Mapping[str, np.ndarray], obs_norm: Mapping[str, np.ndarray]
    ) -> None:
        """Swap in new weights; called between chunks only."""
        self.policy = NumpyPolicy(self.spec, state)
        self.norm_state = {k: np.asarray(v, np.float64) for k, v in obs_norm.items()}
        self.policy_version = int(version)

    def _norm(self, obs: np.ndarray) -> np.ndarray:
        if self.normalize and self.norm_state is not None:
            return normalize_obs(obs, self.norm_state)
        return obs

    def collect(self) -> Chunk:
        """Step every env ``steps_per_env`` times and return the chunk."""
        if self.policy is None:
            raise RuntimeError("collect() before set_weights()")
        policy = self.policy
        T, V, D = self.steps, len(self.envs), self.spec.obs_dim
        P = self.spec.dist_param_dim
        obs_buf = np.empty((T, V, D), np.float64)
        act_buf = (
            np.empty((T, V, self.spec.act_dim), policy.dtype)
            if self.spec.is_box
            else np.empty((T, V), np.int64)
        )
        logp_buf = np.empty((T, V), policy.dtype)
        dist_buf = np.empty((T, V, P), policy.dtype)
        val_buf = np.empty((T, V), policy.dtype)
        rew_buf = np.empty((T, V), np.float64)
        term_buf = np.zeros((T, V), bool)
        trunc_buf = np.zeros((T, V), bool)
        final_index: list[int] = []
        final_obs: list[np.ndarray] = []
        ep_ret: list[float] = []
        ep_len: list[int] = []
        ep_t: list[int] = []
        t_inf = t_env = 0.0
        t0 = time.perf_counter()
        obs = self.obs
        for t in range(T):
            ta = time.perf_counter()
            actions, logp, params, values = policy.sample(self._norm(obs), self.rngs)
            tb = time.perf_counter()
            obs_buf[t] = obs
            act_buf[t] = actions
            logp_buf[t] = logp
            dist_buf[t] = params
            val_buf[t] = values
            env_actions = np.clip(actions, self.low, self.high) if self.spec.is_box else actions
            next_obs = np.empty_like(obs)
            for i, env in enumerate(self.envs):
                o, r, term, trunc, _ = env.step(env_actions[i])
                o = np.asarray(o, np.float64).reshape(-1)
                rew_buf[t, i] = r
                self.ep_return[i] += r
                self.ep_length[i] += 1
                if term or trunc:
                    term_buf[t, i] = bool(term)
                    trunc_buf[t, i] = bool(trunc) and not term
                    if trunc_buf[t, i]:
                        final_index.append(t * V + i)
                        final_obs.append(o)
                    ep_ret.append(float(self.ep_return[i]))
                    ep_len.append(int(self.ep_length[i]))
                    ep_t.append(t)
                    self.ep_return[i] = 0.0
                    self.ep_length[i] = 0
                    o = np.asarray(env.reset()[0], np.float64).reshape(-1)
                next_obs[i] = o
            obs = next_obs
            t_inf += tb - ta
            t_env += time.perf_counter() - tb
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
