"""The paper's two performance measures and the diagnostics summaries (docs/algorithm.md
"Measures").

(a) **Timesteps to reach a threshold**: the first point of training at which the mean return of
``window`` (10) consecutive episodes reaches the task's threshold; the point is the timestep of
the last episode of that window. ``None`` ("not reached") when no window ever does.
(b) **Average return over the last 40 % of training**: the mean return of the episodes that ended
after ``(1 - fraction) * total_steps`` timesteps.

Both are computed from a run's deterministic evaluations (``evals.jsonl``: the paper's protocol)
and, beside them, from its stochastic training episodes (``episodes.jsonl``). Over seeds, (a) is
reported as the median and range (a seed that never reaches the threshold counts as later than
every seed that does), (b) as mean +- standard deviation (ddof 1).

Pure functions of plain sequences: numpy and the standard library only.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: consecutive episodes whose mean must reach the threshold
WINDOW = 10
#: share of training (by timesteps) at its end that measure (b) averages over
LAST_FRACTION = 0.4

#: the paper's thresholds by task family (its table of timesteps to hit threshold)
THRESHOLDS: dict[str, float] = {
    "Hopper": 3000.0,
    "Walker2d": 3000.0,
    "HalfCheetah": 3000.0,
    "Swimmer": 90.0,
    "Reacher": -5.0,
    "Humanoid": 5000.0,
}

#: the paper's MuJoCo results: task -> surrogate -> (timesteps to threshold in thousands or None,
#: average episode reward over the last 40 % of training). gym -v2 tasks, 1M steps (Humanoid 20M).
PAPER_RESULTS: dict[str, dict[str, tuple[float | None, float]]] = {
    "Hopper": {
        "ppo-rb": (240, 3014.0),
        "tr-ppo": (198, 2963.4),
        "truly-ppo": (166, 3263.7),
        "ppo": (267, 2848.9),
        "ppo-penalty": (188, 3018.7),
    },
    "Walker2d": {
        "ppo-rb": (337, 3849.9),
        "tr-ppo": (362, 3635.4),
        "truly-ppo": (244, 4084.7),
        "ppo": (454, 3276.2),
        "ppo-penalty": (393, 3524.0),
    },
    "HalfCheetah": {
        "ppo-rb": (152, 4617.8),
        "tr-ppo": (128, 5047.3),
        "truly-ppo": (133, 5158.7),
        "ppo": (148, 4600.2),
        "ppo-penalty": (220, 4868.3),
    },
    "Swimmer": {
        "ppo-rb": (374, 116.1),
        "tr-ppo": (276, 98.6),
        "truly-ppo": (411, 94.1),
        "ppo": (564, 100.1),
        "ppo-penalty": (507, 94.1),
    },
    "Reacher": {
        "ppo-rb": (203, -7.8),
        "tr-ppo": (157, -6.4),
        "truly-ppo": (183, -6.4),
        "ppo": (178, -6.7),
        "ppo-penalty": (301, -6.8),
    },
    "Humanoid": {
        "ppo-rb": (5059, 7344.4),
        "tr-ppo": (5373, 6511.3),
        "truly-ppo": (5920, 6856.7),
        "ppo": (7241, 6620.9),
        "ppo-penalty": (13096, 3612.3),
    },
}


def task_family(env_id: str) -> str:
    """``Hopper-v5`` -> ``Hopper``; ``ALE/Breakout-v5`` -> ``Breakout``."""
    return env_id.split("/")[-1].split("-")[0]


def threshold_of(env_id: str) -> float | None:
    """The paper's threshold for this env's task, or None when the paper has none."""
    return THRESHOLDS.get(task_family(env_id))


def timesteps_to_threshold(
    steps: Sequence[float], returns: Sequence[float], threshold: float, window: int = WINDOW
) -> float | None:
    """First timestep at which the mean of ``window`` consecutive episodes (in the order they
    ended) is ``>= threshold``: the timestep of the window's last episode. None if never.
    Fewer than ``window`` episodes in all: never."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    x = np.asarray(steps, np.float64)
    y = np.asarray(returns, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"{x.size} timesteps but {y.size} returns")
    if y.size < window:
        return None
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    c = np.cumsum(np.insert(y, 0, 0.0))
    means = (c[window:] - c[:-window]) / window
    # rounding of the running sum must not decide a tie at the threshold
    hit = np.flatnonzero(means >= threshold - 1e-9 * max(1.0, abs(threshold)))
    return None if hit.size == 0 else float(x[hit[0] + window - 1])


def last_fraction_mean(
    steps: Sequence[float],
    returns: Sequence[float],
    total_steps: float,
    fraction: float = LAST_FRACTION,
) -> float:
    """Mean return of the episodes that ended after ``(1 - fraction) * total_steps``; NaN when
    none did."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    x = np.asarray(steps, np.float64)
    y = np.asarray(returns, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"{x.size} timesteps but {y.size} returns")
    keep = x > (1.0 - fraction) * float(total_steps)
    return float(y[keep].mean()) if keep.any() else math.nan


def window_mean(steps: Sequence[float], values: Sequence[float], lo: float, hi: float) -> float:
    """Mean of the finite values whose timestep is in ``[lo, hi)``; NaN if none."""
    x = np.asarray(steps, np.float64)
    y = np.asarray(values, np.float64)
    keep = (x >= lo) & (x < hi) & np.isfinite(y)
    return float(y[keep].mean()) if keep.any() else math.nan


def permutation_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided exact permutation test of a difference in means: the share of the ways of
    splitting the pooled values into groups of ``len(a)`` and ``len(b)`` whose difference in means
    is at least as large in magnitude as the observed one. With 5 seeds a side there are 252
    splits, so the smallest possible p is 2/252 ~ 0.008; no distributional assumption (returns
    over seeds are far from normal)."""
    x = np.asarray([*a, *b], np.float64)
    n, m = len(a), len(b)
    if n == 0 or m == 0:
        raise ValueError("both groups need at least one value")
    if math.comb(n + m, n) > 1_000_000:
        raise ValueError(f"{n}+{m} values: too many splits for an exact test")
    observed = abs(float(np.mean(a)) - float(np.mean(b)))
    total = float(x.sum())
    hits = 0
    for idx in itertools.combinations(range(n + m), n):
        sa = float(x[list(idx)].sum())
        diff = abs(sa / n - (total - sa) / m)
        # rounding must not decide a tie with the observed split itself
        hits += diff >= observed - 1e-9 * max(1.0, observed)
    return hits / math.comb(n + m, n)


@dataclass(frozen=True)
class SeedSummary:
    """Measure (a) over seeds: per-seed values (None = not reached), median and range."""

    per_seed: tuple[float | None, ...]

    @property
    def reached(self) -> int:
        return sum(v is not None for v in self.per_seed)

    @property
    def median(self) -> float | None:
        """Median with "not reached" ranked after every reached value (None if it falls there)."""
        if not self.per_seed:
            return None
        ranked = sorted(self.per_seed, key=lambda v: (v is None, v if v is not None else 0.0))
        n = len(ranked)
        mid = ranked[(n - 1) // 2 : n // 2 + 1]
        if any(v is None for v in mid):
            return None
        return float(np.mean([v for v in mid if v is not None]))

    @property
    def range(self) -> tuple[float, float] | None:
        """(min, max) over the seeds that reached the threshold; None if none did."""
        vals = [v for v in self.per_seed if v is not None]
        return (min(vals), max(vals)) if vals else None


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard deviation (ddof 1; 0 for one value) of the finite values."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], np.float64)
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def diagnostics_summary(
    updates: Sequence[Mapping[str, object]],
    total_steps: float,
    keys: Sequence[str] = ("clip_fraction", "ratio_max", "kl_max"),
    fraction: float = LAST_FRACTION,
) -> dict[str, tuple[float, float]]:
    """key -> (mean over all updates, mean over the updates in the last ``fraction`` of
    training), from updates.jsonl records."""

    def col(key: str) -> tuple[np.ndarray, np.ndarray]:
        xs, ys = [], []
        for rec in updates:
            x, y = rec.get("env_steps"), rec.get(key)
            if isinstance(x, int | float) and isinstance(y, int | float):
                xs.append(float(x))
                ys.append(float(y))
        return np.asarray(xs), np.asarray(ys)

    out = {}
    for key in keys:
        x, y = col(key)
        ok = np.isfinite(y)
        x, y = x[ok], y[ok]
        late = x > (1.0 - fraction) * float(total_steps)
        out[key] = (
            float(y.mean()) if y.size else math.nan,
            float(y[late].mean()) if late.any() else math.nan,
        )
    return out
