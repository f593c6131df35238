"""Running observation normaliser and reward scaler (docs/algorithm.md "The update").

State is plain numpy arrays so the learner can ship it to actors with the weights and write it
into checkpoints. Statistics use the parallel (Chan et al.) update, as OpenAI baselines'
``RunningMeanStd`` does, so a batch update equals feeding the samples one by one.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping

import numpy as np

CLIP = 10.0
EPS = 1e-8


class RunningMeanStd:
    """Running mean and (population) variance over the leading axis."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        # baselines starts the count at a small epsilon so the first batch dominates
        self.count = float(epsilon)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, *self.mean.shape)
        if x.shape[0] == 0:
            return
        b_mean = x.mean(axis=0)
        b_var = x.var(axis=0)
        b_count = x.shape[0]
        delta = b_mean - self.mean
        tot = self.count + b_count
        self.mean = self.mean + delta * b_count / tot
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / tot
        self.var = m2 / tot
        self.count = tot

    def state(self) -> dict[str, np.ndarray]:
        return {
            "mean": self.mean.copy(),
            "var": self.var.copy(),
            "count": np.array(self.count, np.float64),
        }

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        mean = np.asarray(state["mean"], np.float64)
        var = np.asarray(state["var"], np.float64)
        if mean.shape != self.mean.shape or var.shape != self.var.shape:
            raise ValueError(f"normaliser state has shape {mean.shape}, expected {self.mean.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
            raise ValueError("normaliser state must be finite with non-negative variance")
        self.mean, self.var = mean.copy(), var.copy()
        self.count = float(np.asarray(state["count"]))


def normalize_obs(
    obs: np.ndarray, state: Mapping[str, np.ndarray], clip: float = CLIP
) -> np.ndarray:
    """(obs - mean) / sqrt(var + eps), clipped to +-clip; elementwise, so batching never matters."""
    out = (np.asarray(obs, np.float64) - state["mean"]) / np.sqrt(state["var"] + EPS)
    return np.clip(out, -clip, clip, out=out)


class RewardScaler:
    """Scales rewards by the running std of the discounted return, per env stream.

    By default the discounted return is reset at episode end (terminated or truncated);
    ``reset=False`` never resets it, as the authors' baselines code (a known baselines bug,
    kept selectable for the ablation in docs/results/).
    """

    #: env streams remembered at most (least recently seen ones are forgotten beyond it)
    MAX_STREAMS = 4096

    def __init__(
        self, gamma: float, clip: float = CLIP, reset: bool = True, max_streams: int = MAX_STREAMS
    ):
        self.gamma = gamma
        self.clip = clip
        self.reset = reset
        self.max_streams = max_streams
        self.rms = RunningMeanStd(())
        #: discounted return so far of the running episode of each env stream (by global env
        #: id), least recently seen first; bounded by ``max_streams``
        self.returns: OrderedDict[int, float] = OrderedDict()

    def _store(self, env_ids: np.ndarray, ret: np.ndarray) -> None:
        for i, e in enumerate(env_ids):
            self.returns[int(e)] = float(ret[i])
            self.returns.move_to_end(int(e))
        while len(self.returns) > self.max_streams:
            self.returns.popitem(last=False)

    def scale(
        self,
        rewards: np.ndarray,
        dones: np.ndarray,
        env_ids: np.ndarray,
        update: bool = True,
        valid: np.ndarray | None = None,
    ) -> np.ndarray:
        """rewards/dones [T, V] of envs ``env_ids`` [V] -> scaled rewards. ``update``: fold the
        returns into the statistics (False for an untrusted sender: it is scaled like the
        others but moves nothing). ``valid`` [T, V] (``Chunk.valid``): invalid steps add no
        reward to the running return, are left out of the statistics and end their stream's
        return (a broken episode ends where it broke); their own scaled rewards are returned
        but meaningless (the learner drops those samples)."""
        rewards = np.asarray(rewards, np.float64)
        T = rewards.shape[0]
        ret = np.array([self.returns.get(int(e), 0.0) for e in env_ids], np.float64)
        seen = np.empty_like(rewards)
        if valid is None or valid.all():
            for t in range(T):
                ret = ret * self.gamma + rewards[t]
                seen[t] = ret
                if self.reset:
                    ret = np.where(dones[t], 0.0, ret)
            seen_valid = seen.reshape(-1)
        else:
            ret[~valid[0]] = 0.0  # the episode carried over from the previous chunk broke
            # a broken episode always ends where it broke; a finished one only with the reset
            ends = (dones | ~valid) if self.reset else ~valid
            for t in range(T):
                ret = ret * self.gamma + np.where(valid[t], rewards[t], 0.0)
                seen[t] = ret
                ret = np.where(ends[t], 0.0, ret)
            seen_valid = seen[valid]
        self._store(env_ids, ret)
        if update:
            self.rms.update(seen_valid)
        return np.clip(rewards / np.sqrt(self.rms.var + EPS), -self.clip, self.clip)

    def forget(self, env_id: int) -> None:
        """Drop an env stream's running return (its episode was cut, e.g. an actor restarted)."""
        self.returns.pop(int(env_id), None)

    def state(self) -> dict[str, np.ndarray]:
        ids = np.array(sorted(self.returns), np.int64)
        return {
            **{f"rms_{k}": v for k, v in self.rms.state().items()},
            "env_ids": ids,
            "returns": np.array([self.returns[int(i)] for i in ids], np.float64),
        }

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        self.rms.load_state({k[4:]: v for k, v in state.items() if k.startswith("rms_")})
        ids = np.asarray(state["env_ids"], np.int64)
        rets = np.asarray(state["returns"], np.float64)
        self.returns = OrderedDict((int(i), float(r)) for i, r in zip(ids, rets, strict=True))
