"""Custom Prometheus collectors of :class:`trulyppo_learner.metrics.LearnerMetrics`: the
last-update snapshot histograms, a bulk (numpy) cumulative histogram, a bounded-reason counter."""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from prometheus_client import Counter
from prometheus_client.core import HistogramMetricFamily, Metric
from prometheus_client.utils import floatToGoString

from trulyppo_learner.metric_names import (
    BASE_LABELS,
    KL_BUCKETS,
    KL_HIST,
    MAX_REASONS,
    OTHER_REASON,
    RATIO_BUCKETS,
    RATIO_HIST,
)


def _cumulative_buckets(
    values: np.ndarray, bounds: Sequence[float]
) -> tuple[list[tuple[str, float]], float]:
    """Cumulative ``le`` counts of ``values`` (NaN ignored; +inf only in +Inf) and their sum."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[~np.isnan(v)]
    v.sort()
    le = np.searchsorted(v, np.asarray(bounds, dtype=np.float64), side="right")
    buckets = [(floatToGoString(b), float(c)) for b, c in zip(bounds, le, strict=True)]
    buckets.append(("+Inf", float(v.size)))
    total = float(v.sum()) if v.size else 0.0
    return buckets, total


class _LastUpdateHistograms:
    """Custom collector: ``trulyppo_ratio`` and ``trulyppo_kl`` over the LAST update's samples.

    Each :meth:`update` replaces the distributions (a snapshot, not a cumulative histogram). The
    snapshot is swapped in with one attribute assignment, so a concurrent scrape sees either the
    old or the new distribution, never a mix.
    """

    _SPECS: tuple[tuple[str, str, tuple[float, ...]], ...] = (
        (
            RATIO_HIST,
            "Likelihood ratio r_t = pi_new/pi_old over the samples of the last update "
            "(final parameters, whole batch). Replaced every update, not cumulative.",
            RATIO_BUCKETS,
        ),
        (
            KL_HIST,
            "Per-state KL(pi_old || pi_new) over the samples of the last update "
            "(final parameters, whole batch). Replaced every update, not cumulative.",
            KL_BUCKETS,
        ),
    )

    def __init__(self, label_values: Sequence[str]) -> None:
        self._label_values = list(label_values)
        empty = np.zeros(0)
        self._snapshot: dict[str, tuple[list[tuple[str, float]], float]] = {
            name: _cumulative_buckets(empty, bounds) for name, _, bounds in self._SPECS
        }

    def update(self, ratio: np.ndarray, kl: np.ndarray) -> None:
        self._snapshot = {
            RATIO_HIST: _cumulative_buckets(ratio, RATIO_BUCKETS),
            KL_HIST: _cumulative_buckets(kl, KL_BUCKETS),
        }

    def describe(self) -> Iterable[Metric]:
        for name, doc, _ in self._SPECS:
            yield HistogramMetricFamily(name, doc, labels=BASE_LABELS)

    def collect(self) -> Iterable[Metric]:
        snapshot = self._snapshot
        for name, doc, _ in self._SPECS:
            buckets, total = snapshot[name]
            family = HistogramMetricFamily(name, doc, labels=BASE_LABELS)
            family.add_metric(self._label_values, buckets, total)
            yield family


class _BulkHistogram:
    """Custom collector: a cumulative histogram that takes a whole array per call (numpy).

    ``Histogram.observe`` is one Python call per value; the policy lags arrive as an array every
    update, so they are counted with one ``searchsorted`` instead.
    """

    def __init__(self, name: str, doc: str, bounds: Sequence[float], label_values: Sequence[str]):
        if any(b < 0 for b in bounds):
            raise ValueError("bulk histogram bounds must be >= 0 (it exposes _sum)")
        self._name = name
        self._doc = doc
        self._bounds = np.asarray(bounds, dtype=np.float64)
        self._label_values = list(label_values)
        self._counts = np.zeros(len(bounds) + 1, dtype=np.int64)  # per bucket, not cumulative
        self._sum = 0.0
        self._lock = threading.Lock()

    def observe_many(self, values: np.ndarray) -> None:
        v = np.asarray(values, dtype=np.float64).ravel()
        v = v[~np.isnan(v)]
        if v.size == 0:
            return
        idx = np.searchsorted(self._bounds, v, side="left")  # first bound >= v ("le")
        add = np.bincount(idx, minlength=self._counts.size)
        with self._lock:
            self._counts += add
            self._sum += float(v.sum())

    def describe(self) -> Iterable[Metric]:
        yield HistogramMetricFamily(self._name, self._doc, labels=BASE_LABELS)

    def collect(self) -> Iterable[Metric]:
        with self._lock:
            cum = np.cumsum(self._counts)
            total = self._sum
        buckets = [
            (floatToGoString(b), float(c)) for b, c in zip(self._bounds, cum[:-1], strict=True)
        ]
        buckets.append(("+Inf", float(cum[-1])))
        family = HistogramMetricFamily(self._name, self._doc, labels=BASE_LABELS)
        family.add_metric(self._label_values, buckets, total)
        yield family


class _ReasonCounter:
    """A counter with a bounded ``reason`` label on top of the base labels."""

    def __init__(self, counter: Counter, base: Sequence[str], known: Sequence[str]) -> None:
        self._counter = counter
        self._base = tuple(base)
        self._children: dict[str, Any] = {}
        self._lock = threading.Lock()
        for reason in (*known, OTHER_REASON):
            self._child(reason)

    def _child(self, reason: str) -> Any:
        child = self._children.get(reason)
        if child is not None:
            return child
        with self._lock:
            child = self._children.get(reason)
            if child is None:
                if len(self._children) >= MAX_REASONS:
                    return self._children[OTHER_REASON]
                child = self._counter.labels(*self._base, reason)
                self._children[reason] = child
            return child

    def inc(self, reason: str, n: float = 1) -> None:
        self._child(str(reason) or OTHER_REASON).inc(n)
