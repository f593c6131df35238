"""``Learner.make_batch`` against a reference written out with scalar loops: observation
normalisation with the behaviour version's normaliser, the reward scaler (a running return per
env stream, reset at episode ends and at broken episodes, its variance folded in before
scaling), GAE with termination, truncation (also at the chunk's last step), chunk-end
bootstrapping and masked samples, and whole-batch advantage normalisation. Synthetic chunks of
two policy versions (a lagged one) from two actors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trulyppo.chunk import Chunk
from trulyppo.config import build_config
from trulyppo_learner.core import Learner

T, V, OBS = 7, 2, 3
GAMMA, LAM = 0.99, 0.95


def _chunk(rng: np.random.Generator, actor: int, seq: int, version: int) -> Chunk:
    term = np.zeros((T, V), bool)
    trunc = np.zeros((T, V), bool)
    valid = np.ones((T, V), bool)
    term[2, 0] = True  # env 0 terminates at t=2
    trunc[T - 1, 0] = True  # ... and is truncated at the chunk's last step
    trunc[4, 1] = True  # env 1 is truncated at t=4
    if actor == 1:
        valid[:2, 1] = False  # env 1 of actor 1 broke in its first episode (t=0..1)
    done = term | trunc
    ends = np.argwhere(done)
    final_index = np.flatnonzero(trunc).astype(np.int64)
    return Chunk(
        run_id="ref",
        actor_id=f"inproc-{actor}",
        seq=seq,
        policy_version=version,
        env_ids=np.arange(V, dtype=np.int64) + actor * V,
        obs=rng.normal(size=(T, V, OBS)) * 3 + 1,
        actions=rng.normal(size=(T, V, 1)),
        logp=-rng.random((T, V)),
        dist_params=rng.normal(size=(T, V, 2)),
        values=rng.normal(size=(T, V)),
        rewards=np.where(valid, rng.normal(size=(T, V)) * 5, 0.0),
        terminated=term,
        truncated=trunc,
        final_index=final_index,
        final_obs=rng.normal(size=(final_index.size, OBS)),
        final_values=rng.normal(size=final_index.size),
        bootstrap_obs=rng.normal(size=(V, OBS)),
        bootstrap_values=rng.normal(size=V),
        episode_returns=rng.normal(size=len(ends)),
        episode_lengths=np.full(len(ends), 5, np.int64),
        episode_end_t=ends[:, 0].astype(np.int64),
        valid=valid,
    )


class HandScaler:
    def __init__(self) -> None:
        self.ret: dict[int, float] = {}
        self.n, self.mean, self.m2 = 1e-4, 0.0, 1e-4  # RunningMeanStd's start: var 1, count 1e-4

    def fold(self, xs: list[float]) -> None:
        # batch update = Chan's parallel formula; written out as sequential Welford steps
        for x in xs:
            self.n += 1
            d = x - self.mean
            self.mean += d / self.n
            self.m2 += d * (x - self.mean)

    @property
    def var(self) -> float:
        return self.m2 / self.n


def reference(chunks: list[Chunk], norms: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict:
    scaler = HandScaler()
    out: dict[str, list] = {"obs": [], "ret": [], "adv": []}
    for c in sorted(chunks, key=lambda c: int(c.env_ids.min())):
        mean, var = norms[c.policy_version]
        # rewards: the chunk's returns first, then every reward scaled by the new variance
        seen: list[float] = []
        for i in range(V):
            e = int(c.env_ids[i])
            r = scaler.ret.get(e, 0.0)
            if not c.valid[0, i]:
                r = 0.0
            for t in range(T):
                if c.valid[t, i]:
                    r = r * GAMMA + float(c.rewards[t, i])
                    seen.append(r)
                else:
                    r = r * GAMMA
                if c.terminated[t, i] or c.truncated[t, i] or not c.valid[t, i]:
                    r = 0.0
            scaler.ret[e] = r
        scaler.fold(seen)
        scale = math.sqrt(scaler.var + 1e-8)
        finals = {int(k): float(v) for k, v in zip(c.final_index, c.final_values, strict=True)}
        adv = [[0.0] * V for _ in range(T)]
        for i in range(V):
            last = 0.0
            for t in reversed(range(T)):
                reward = min(max(float(c.rewards[t, i]) / scale, -10.0), 10.0)
                term = bool(c.terminated[t, i]) or not c.valid[t, i]
                trunc = bool(c.truncated[t, i])
                if term:
                    nxt = 0.0
                elif trunc:
                    nxt = finals[t * V + i]
                elif t == T - 1:
                    nxt = float(c.bootstrap_values[i])
                else:
                    nxt = float(c.values[t + 1, i])
                delta = reward + GAMMA * nxt - float(c.values[t, i])
                cut = term or trunc
                last = delta + (0.0 if cut else GAMMA * LAM * last)
                adv[t][i] = last
        for t in range(T):  # the batch's order: time-major within a chunk
            for i in range(V):
                if not c.valid[t, i]:
                    continue
                o = (c.obs[t, i] - mean) / np.sqrt(var + 1e-8)
                out["obs"].append((t, i, int(c.env_ids[i]), np.clip(o, -10, 10)))
                out["adv"].append((t, i, int(c.env_ids[i]), adv[t][i]))
                out["ret"].append((t, i, int(c.env_ids[i]), adv[t][i] + float(c.values[t, i])))
    a = np.array([x[3] for x in out["adv"]])
    a = (a - a.mean()) / (a.std() + 1e-8)
    return {"obs": out["obs"], "ret": out["ret"], "adv": a, "var": scaler.var, "carry": scaler.ret}


def test_make_batch_equals_the_scalar_reference() -> None:
    rng = np.random.default_rng(0)
    cfg = build_config(
        {"env_id": "Pendulum-v1", "runtime": "inprocess", "steps_per_env": T, "minibatches": 2,
         "max_policy_lag": 3},
        discrete=False,
    )  # fmt: skip
    learner = Learner(cfg, "ref")
    # two normaliser states: version 0 (identity-ish) and version 1 (after some data)
    learner.obs_rms.update(rng.normal(size=(50, OBS)) * 2 + 0.5)
    learner.version = 1
    learner.norm_history[1] = learner.obs_rms.state()
    # a lagged chunk (version 0) of actor 1 and a current one of actor 0, given out of order
    chunks = [_chunk(rng, 1, 3, 0), _chunk(rng, 0, 3, 1)]
    norms = {
        v: (np.asarray(st["mean"]), np.asarray(st["var"])) for v, st in learner.norm_history.items()
    }
    batch, _ = learner.make_batch(chunks)
    ref = reference(chunks, norms)
    n_valid = sum(int(c.valid.sum()) for c in chunks)
    assert len(batch) == n_valid == len(ref["adv"])
    np.testing.assert_allclose(batch.obs, np.stack([x[3] for x in ref["obs"]]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch.returns, [x[3] for x in ref["ret"]], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(batch.adv, ref["adv"], rtol=1e-10, atol=1e-10)
    # the scaler's variance and the running returns carried into the next chunk
    assert learner.reward_scaler.rms.var == pytest.approx(ref["var"], rel=1e-12)
    assert dict(learner.reward_scaler.returns) == pytest.approx(ref["carry"], rel=1e-12)


def test_a_bug_in_the_glue_is_caught() -> None:
    """A mutation the reference must catch: truncation treated as termination."""
    rng = np.random.default_rng(0)
    cfg = build_config(
        {"env_id": "Pendulum-v1", "runtime": "inprocess", "steps_per_env": T, "minibatches": 2,
         "bootstrap_truncation": False},
        discrete=False,
    )  # fmt: skip
    learner = Learner(cfg, "ref")
    chunks = [_chunk(rng, 0, 3, 0), _chunk(rng, 1, 3, 0)]
    norms = {0: (np.zeros(OBS), np.ones(OBS))}
    batch, _ = learner.make_batch(chunks)
    ref = reference(chunks, norms)
    assert not np.allclose(batch.returns, [x[3] for x in ref["ret"]], atol=1e-6)
