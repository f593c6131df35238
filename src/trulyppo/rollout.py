"""Experience collection: V environments stepped in lock-step with one batched policy forward.

Used unchanged by the actor service (inside a Ray actor) and by the in-process runtime, so a
distributed run and an in-process run of the same config produce the same chunks.

Determinism: env ``i`` (global index) is reset once with ``seed + i``, and its action noise comes
from its own generator seeded ``(seed, i)``; batching several envs into one forward never changes
a draw. Envs keep running across chunks (an episode may span chunks); the chunk carries what the
learner needs to bootstrap at its end.

Unstable simulations never kill the collector nor reach a batch. When ``env.step`` raises,
returns a NaN/Inf (or beyond ``wire.DEFAULT_MAX_ABS``) observation or reward, or MuJoCo flags the
simulation unstable (bad qpos/qvel/qacc/ctrl: MuJoCo then silently resets the state), the env is
reset, every sample of the broken episode inside the current chunk is marked invalid
(``Chunk.valid``; the learner drops them and cuts GAE there), the broken episode gets no episode
record, and the error is counted by reason in ``Chunk.env_errors``. An env whose ``reset`` fails
is rebuilt (``reason="reset"``); one that cannot be reset even then raises (the actor restarts).
The checks cost one vectorised bound check of the observations per step and two scalar compares
per env step (plus a counter read for MuJoCo envs); Python 3.11 ``try`` blocks are free.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from trulyppo.atari import GAME_EPISODE
from trulyppo.chunk import Chunk
from trulyppo.envs import make_env, probe_env
from trulyppo.normalize import CLIP, EPS
from trulyppo.policy import NumpyPolicy, PolicySpec, TorchPolicy, inference_policy
from trulyppo.wire import DEFAULT_MAX_ABS

log = logging.getLogger("trulyppo.rollout")

#: seed offset of a rebuilt env (after a failed reset): seed + env index + this * rebuild number
REBUILD_SEED_STRIDE = 1_000_003
#: at most one warning line per env per this many seconds
_LOG_PERIOD = 10.0


def _mujoco_warning(message: str) -> None:
    """MuJoCo's warnings go to logging (the collector reports instabilities itself, with the
    env and the step), not to stdout and a MUJOCO_LOG.TXT in the working directory."""
    log.debug("MuJoCo: %s", message)


def _route_mujoco_warnings() -> None:
    """Install :func:`_mujoco_warning` unless the process already has its own handler."""
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


def _mujoco_bad_warning_slots(env: Any) -> tuple[np.ndarray, tuple[int, ...]] | None:
    """The live ``data.warning.number`` view of a MuJoCo env and the indices of the warnings
    that mean an unstable simulation; None for other envs."""
    data = getattr(getattr(env, "unwrapped", env), "data", None)
    warning = getattr(data, "warning", None)
    if warning is None:
        return None
    try:
        import mujoco

        w = mujoco.mjtWarning
        idx = tuple(
            int(getattr(w, name))
            for name in ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC", "mjWARN_BADCTRL")
            if hasattr(w, name)
        )
        number = warning.number
    except (ImportError, AttributeError):
        return None
    if not isinstance(number, np.ndarray) or len(idx) != 4:
        return None
    return number, idx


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
        clip_actions: bool = True,
    ):
        info = probe_env(env_id)
        self.spec = spec
        self.env_name = env_id
        self.seed = int(seed)
        self.env_ids = np.asarray(env_ids, np.int64)
        self.steps = int(steps_per_env)
        self.run_id, self.actor_id = run_id, actor_id
        self.normalize = normalize
        self.envs = [make_env(env_id) for _ in env_ids]
        self.rngs = [np.random.default_rng([seed, int(i)]) for i in env_ids]
        # no clipping = bounds of +-inf (the same code path, the raw sample reaches env.step)
        self.low = np.asarray(info.action_low) if spec.is_box and clip_actions else None
        self.high = np.asarray(info.action_high) if spec.is_box and clip_actions else None
        first = [
            env.reset(seed=seed + int(i))[0] for env, i in zip(self.envs, env_ids, strict=True)
        ]
        #: image frames stay uint8 [C, H, W] (a quarter of a float32 and a CNN input as they
        #: are); vector observations are float64 and flattened
        self.image = info.is_image
        self.obs_dtype = np.dtype(np.uint8 if self.image else np.float64)
        self.obs_shape = info.obs_shape
        #: the observations are not 1-D vectors (each is then flattened before it is stored)
        self._ravel = not self.image and any(np.ndim(o) != 1 for o in first)
        #: episodes are whole games reported by the env (Atari: episodic life ends an episode
        #: for the value at each life lost; the record is the game's raw score at game over)
        self.game_episodes = self.image
        self.obs = np.stack([self._as_obs(o) for o in first])
        #: the running episodes' return and length per env (Python numbers: updated per step)
        self.ep_return = [0.0] * len(env_ids)
        self.ep_length = [0] * len(env_ids)
        self.seq = 0
        self.policy: NumpyPolicy | TorchPolicy | None = None
        self.norm_mean: np.ndarray | None = None
        self.norm_denom: np.ndarray | None = None
        self.policy_version = -1
        self.times = CollectTimes()
        #: MuJoCo warning counters per env (None: not a MuJoCo env)
        self._warn = [_mujoco_bad_warning_slots(env) for env in self.envs]
        if any(w is not None for w in self._warn):
            _route_mujoco_warnings()
        self._rebuilds = [0] * len(env_ids)
        self._last_log = [-math.inf] * len(env_ids)
        #: env errors by reason over the collector's life (each chunk carries its own)
        self.errors_total: dict[str, int] = {}
        #: ``time.perf_counter()`` of the last step begun (a watchdog reads it: a stuck env.step
        #: stops it from advancing)
        self.progress = time.perf_counter()

    def set_weights(
        self, version: int, state: Mapping[str, np.ndarray], obs_norm: Mapping[str, np.ndarray]
    ) -> None:
        """Swap in new weights; called between chunks only."""
        self.policy = inference_policy(self.spec, state, previous=self.policy)
        if obs_norm:
            # own aligned copies: the decoded arrays are read-only views into the message,
            # possibly unaligned, and the step loop reads the mean at every step
            mean = np.array(obs_norm["mean"], np.float64)
            var = np.array(obs_norm["var"], np.float64)
            # the same arithmetic as trulyppo.normalize.normalize_obs, with the sqrt hoisted
            self.norm_mean, self.norm_denom = mean, np.sqrt(var + EPS)
        else:  # the learner does not normalise observations
            self.norm_mean = self.norm_denom = None
        self.policy_version = int(version)

    def _as_obs(self, o: Any) -> np.ndarray:
        """An env's observation as the chunk stores it (uint8 frames / flat float64)."""
        if self.image:
            return np.asarray(o, np.uint8)
        return np.asarray(o, np.float64).reshape(-1)

    def _norm(self, obs: np.ndarray) -> np.ndarray:
        if not self.normalize or self.norm_mean is None or self.norm_denom is None:
            return obs
        out = obs - self.norm_mean
        out /= self.norm_denom
        np.minimum(out, CLIP, out=out)
        np.maximum(out, -CLIP, out=out)
        return out

    def collect(self) -> Chunk:  # one body: the step loop is the hot path, a call per env costs
        """Step every env ``steps_per_env`` times and return the chunk."""
        if self.policy is None:
            raise RuntimeError("collect() before set_weights()")
        policy = self.policy
        box = self.spec.is_box
        mlp = cast(NumpyPolicy, policy)  # Box actions: always the numpy MLP (no CNN for Box)
        T, V = self.steps, len(self.envs)
        P = self.spec.dist_param_dim
        A = self.spec.act_dim
        O = self.obs_shape
        image, games = self.image, self.game_episodes
        # row t + 1 receives the observations step t returns; row T is the chunk-end bootstrap
        obs_buf = np.empty((T + 1, V, *O), self.obs_dtype)
        obs_buf[0] = self.obs
        act_buf = np.empty((T, V, A), policy.dtype) if box else np.empty((T, V), np.int64)
        logp_buf = np.empty((T, V), policy.dtype)
        dist_buf = np.empty((T, V, P), policy.dtype)
        if box:
            dist_buf[:, :, A:] = mlp.log_std  # state-independent: written once per chunk
        val_buf = np.empty((T, V), policy.dtype)
        rew_buf = np.empty((T, V), np.float64)
        term_buf = np.zeros((T, V), bool)
        trunc_buf = np.zeros((T, V), bool)
        valid = np.ones((T, V), bool)
        errors: dict[str, int] = {}
        #: step at which each env's running episode started inside this chunk
        ep_start = [0] * V
        final_index: list[int] = []
        final_obs: list[np.ndarray] = []
        ep_ret: list[float] = []
        ep_len: list[int] = []
        ep_t: list[int] = []
        ep_return, ep_length = self.ep_return, self.ep_length
        rngs = self.rngs
        envs = self.envs
        warn = self._warn
        ravel = self._ravel
        lim = DEFAULT_MAX_ABS
        low = self.low if self.low is not None else np.full(A, -np.inf)
        high = self.high if self.high is not None else np.full(A, np.inf)
        # normalize_obs's arithmetic (the sqrt hoisted in set_weights) into one reused buffer
        mean_o = self.norm_mean if self.normalize and self.norm_denom is not None else None
        denom_o = self.norm_denom
        x_buf = np.empty((V, *O), np.float64)
        t_inf = t_env = 0.0
        clock = time.perf_counter
        t0 = clock()
        for t in range(T):
            ta = self.progress = clock()
            obs = obs_buf[t]
            x = obs
            if mean_o is not None:
                x = np.subtract(obs, mean_o, out=x_buf)
                x /= denom_o
                np.minimum(x, CLIP, out=x)
                np.maximum(x, -CLIP, out=x)
            if box:
                actions, logp, mean, values = mlp.act_box(x, rngs)
                dist_buf[t, :, :A] = mean
                env_actions = np.minimum(np.maximum(actions, low), high)
            else:
                actions, logp, params, values = policy.sample(x, rngs)
                dist_buf[t] = params
                env_actions = actions
            act_buf[t] = actions
            logp_buf[t] = logp
            val_buf[t] = values
            tb = clock()
            next_obs = obs_buf[t + 1]
            rew = rew_buf[t]
            for i in range(V):
                env = envs[i]
                try:
                    o, r, term, trunc, info = env.step(env_actions[i])
                except Exception as e:  # a crashing simulator must not kill the actor
                    why = f"{type(e).__name__}: {str(e)[:200]}"
                    next_obs[i] = self._broken(i, t, "step", why, valid, ep_start, errors)
                    rew[i] = 0.0
                    continue
                w = warn[i]
                if w is not None:
                    num, (k0, k1, k2, k3) = w
                    if num[k0] or num[k1] or num[k2] or num[k3]:
                        num[:] = 0
                        why = "MuJoCo reported an unstable simulation (bad qpos/qvel/qacc/ctrl)"
                        next_obs[i] = self._broken(i, t, "unstable", why, valid, ep_start, errors)
                        rew[i] = 0.0
                        continue
                r = float(r)  # the float64 the buffer stores; float += is ~10x a numpy scalar's
                if not -lim <= r <= lim:  # NaN fails both comparisons
                    reason = "nonfinite" if not math.isfinite(r) else "magnitude"
                    why = f"reward {r!r}"
                    next_obs[i] = self._broken(i, t, reason, why, valid, ep_start, errors)
                    rew[i] = 0.0
                    continue
                rew[i] = r
                ep_return[i] += r
                ep_length[i] += 1
                if term or trunc:
                    fo = self._as_obs(o)
                    if not image and not np.abs(fo).max() <= lim:
                        reason = "magnitude" if np.isfinite(fo).all() else "nonfinite"
                        why = "final observation out of bounds"
                        next_obs[i] = self._broken(i, t, reason, why, valid, ep_start, errors)
                        rew[i] = 0.0
                        continue
                    term_buf[t, i] = bool(term)
                    trunc_buf[t, i] = bool(trunc) and not term
                    if trunc_buf[t, i]:
                        final_index.append(t * V + i)
                        final_obs.append(fo)
                    if not games:
                        ep_ret.append(ep_return[i])
                        ep_len.append(ep_length[i])
                        ep_t.append(t)
                    elif GAME_EPISODE in info:  # a whole game ended (not just a life)
                        game = info[GAME_EPISODE]
                        ep_ret.append(float(game["r"]))
                        ep_len.append(int(game["l"]))
                        ep_t.append(t)
                    ep_return[i] = 0.0
                    ep_length[i] = 0
                    ep_start[i] = t + 1
                    next_obs[i] = self._reset(i, errors)
                    continue
                next_obs[i] = np.ravel(o) if ravel else o
            # one check per step for all V envs (uint8 frames are bounded by their type)
            if not image and not np.abs(next_obs).max() <= lim:
                ok = (np.abs(next_obs) <= lim).all(axis=1)
                for j in np.flatnonzero(~ok).tolist():
                    reason = "magnitude" if np.isfinite(next_obs[j]).all() else "nonfinite"
                    why = "observation out of bounds"
                    next_obs[j] = self._broken(j, t, reason, why, valid, ep_start, errors)
                    rew[j] = 0.0
            t_inf += tb - ta
            t_env += clock() - tb
        obs = obs_buf[T]
        self.obs = obs.copy()
        fobs = np.stack(final_obs) if final_obs else np.zeros((0, *O), self.obs_dtype)
        fval = policy.value(self._norm(fobs)) if final_obs else np.zeros(0, policy.dtype)
        chunk = Chunk(
            run_id=self.run_id,
            actor_id=self.actor_id,
            seq=self.seq,
            policy_version=self.policy_version,
            env_ids=self.env_ids.copy(),
            obs=obs_buf[:T],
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
            bootstrap_obs=obs,
            bootstrap_values=policy.value(self._norm(obs)),
            episode_returns=np.asarray(ep_ret, np.float64),
            episode_lengths=np.asarray(ep_len, np.int64),
            episode_end_t=np.asarray(ep_t, np.int64),
            valid=valid,
            env_errors=errors,
        )
        self.seq += 1
        self.times = CollectTimes(t_env, t_inf, time.perf_counter() - t0)
        return chunk

    # --- broken envs -------------------------------------------------------------------------
    def _broken(
        self,
        i: int,
        t: int,
        reason: str,
        why: str,
        valid: np.ndarray,
        ep_start: list[int],
        errors: dict[str, int],
    ) -> np.ndarray:
        """Env ``i`` broke at step ``t``: discard its episode's samples in this chunk, drop the
        episode (no record), reset the env; returns the new episode's first observation."""
        errors[reason] = errors.get(reason, 0) + 1
        self.errors_total[reason] = self.errors_total.get(reason, 0) + 1
        start = ep_start[i]
        valid[start : t + 1, i] = False
        now = time.monotonic()
        if now - self._last_log[i] >= _LOG_PERIOD:
            self._last_log[i] = now
            log.warning(
                "%s: env %d broke at step %d of chunk %d (%s: %s); discarded %d samples of its "
                "episode and reset it (errors so far: %s)",
                self.actor_id,
                int(self.env_ids[i]),
                t,
                self.seq,
                reason,
                why,
                t + 1 - start,
                self.errors_total,
            )
        self.ep_return[i] = 0.0
        self.ep_length[i] = 0
        ep_start[i] = t + 1
        return self._reset(i, errors)

    def _reset(self, i: int, errors: dict[str, int]) -> np.ndarray:
        """Reset env ``i``; rebuild it if reset fails or returns garbage (counted as ``reset``)."""
        lim = DEFAULT_MAX_ABS
        try:
            o = self._as_obs(self.envs[i].reset()[0])
            if self.image or np.abs(o).max() <= lim:
                return o
            why = "reset returned an out-of-bounds observation"
        except Exception as e:
            why = f"{type(e).__name__}: {str(e)[:200]}"
        errors["reset"] = errors.get("reset", 0) + 1
        self.errors_total["reset"] = self.errors_total.get("reset", 0) + 1
        self._rebuilds[i] += 1
        gid = int(self.env_ids[i])
        now = time.monotonic()
        if now - self._last_log[i] >= _LOG_PERIOD:
            self._last_log[i] = now
            log.warning(
                "%s: env %d could not be reset (%s); rebuilding it (rebuild %d)",
                self.actor_id,
                gid,
                why,
                self._rebuilds[i],
            )
        with contextlib.suppress(Exception):  # a broken env may not even close
            self.envs[i].close()
        env = make_env(self.env_name)
        self.envs[i] = env
        self._warn[i] = _mujoco_bad_warning_slots(env)
        seed = self.seed + gid + REBUILD_SEED_STRIDE * self._rebuilds[i]
        o = self._as_obs(env.reset(seed=seed)[0])
        if not self.image and not np.abs(o).max() <= lim:
            raise RuntimeError(
                f"env {gid} returns an out-of-bounds observation even after a rebuild"
            )
        return o

    def close(self) -> None:
        for env in self.envs:
            env.close()
