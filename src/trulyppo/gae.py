"""Generalised advantage estimation that tells termination from truncation.

On termination the next state's value is 0; on truncation (time limit) the step bootstraps from
V(final observation), the value the actor recorded for the observation the env returned before
its auto-reset; in both cases the lambda-chain is cut. The chunk's last step bootstraps from
V(observation after the chunk).
"""

from __future__ import annotations

import numpy as np

#: the column walk runs for chunks of fewer envs than this; wider ones take the numpy row loop
#: (crossover ~10 envs: benchmarks/bench_collector.py)
_COLUMN_WALK_MAX = 8


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    final_values: np.ndarray,
    bootstrap_values: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Arrays [T, V] -> (advantages, returns); ``final_values`` is read only where truncated."""
    T = rewards.shape[0]
    values = np.asarray(values, np.float64)
    next_values = np.empty_like(values)
    next_values[:-1] = values[1:]
    next_values[-1] = bootstrap_values
    next_values = np.where(truncated, final_values, next_values)
    next_values = np.where(terminated, 0.0, next_values)
    done = np.logical_or(terminated, truncated)
    delta = rewards + gamma * next_values - values
    carry = gamma * lam * (1.0 - done)
    # A_t = td_t + gamma lambda (1 - done_t) A_{t+1}, A_T = 0 (docs/algorithm.md "The update", 3)
    if delta.size < _COLUMN_WALK_MAX * T:
        adv = _walk_columns(delta.reshape(T, -1), carry.reshape(T, -1)).reshape(values.shape)
    else:
        adv = np.empty_like(values)
        last = np.zeros(values.shape[1:], np.float64)
        for t in range(T - 1, -1, -1):
            last = delta[t] + carry[t] * last
            adv[t] = last
    return adv, adv + values


def _walk_columns(delta: np.ndarray, carry: np.ndarray) -> np.ndarray:
    """The recursion per env column [T, V] on Python floats: the float64 multiply and add of
    the numpy row loop (same operations, same order: bit-identical) without a numpy call per
    step, ~0.1 ms per 1024-step column against ~1 ms for the row loop at any width."""
    T = delta.shape[0]
    cols = []
    for d, c in zip(delta.T.tolist(), carry.T.tolist(), strict=True):
        last = 0.0
        col = [0.0] * T
        for t in range(T - 1, -1, -1):
            last = d[t] + c[t] * last
            col[t] = last
        cols.append(col)
    return np.ascontiguousarray(np.array(cols, np.float64).T)


def normalize_advantages(adv: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """Whole-batch normalisation (docs/algorithm.md: over the update batch, not per minibatch)."""
    return (adv - adv.mean()) / (adv.std() + eps)
