"""The learner's Prometheus metrics. Every name below is a public contract (see docs/metrics.md).

One :class:`LearnerMetrics` per learner process. Each instance owns its own
:class:`~prometheus_client.CollectorRegistry` (so tests, or several learners in one process, never
collide) and every series carries the same three bounded labels, fixed at construction:
``run_id``, ``surrogate``, ``env_id``. Rejected chunks and env errors add a ``reason`` label whose
values come from a short known list (pre-initialised at 0) plus at most :data:`MAX_REASONS`
distinct extra values; anything beyond is counted under ``reason="other"``.

Two histograms are NOT cumulative: ``trulyppo_ratio`` and ``trulyppo_kl`` describe the
distribution of ``r_t`` and ``kl_t`` over the samples of the LAST update only (final parameters,
the whole update batch, docs/algorithm.md "Diagnostics"). They are exposed by a custom collector
as a histogram-type family whose bucket counts are recomputed from that update's arrays, so they are
replaced, not accumulated, at every update. Query them without ``rate()``, e.g.
``histogram_quantile(0.99, sum by (le) (trulyppo_ratio_bucket))``. Every other histogram is an
ordinary cumulative Prometheus histogram.
"""

from __future__ import annotations

import errno
import math
import socket
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import HistogramMetricFamily, Metric
from prometheus_client.utils import floatToGoString

from trulyppo import __version__, wire
from trulyppo.errors import ConfigError

# ---------------------------------------------------------------------------------------------
# Label names
# ---------------------------------------------------------------------------------------------
LABEL_RUN_ID = "run_id"
LABEL_SURROGATE = "surrogate"
LABEL_ENV_ID = "env_id"
LABEL_REASON = "reason"
LABEL_VERSION = "version"
BASE_LABELS: tuple[str, str, str] = (LABEL_RUN_ID, LABEL_SURROGATE, LABEL_ENV_ID)

# ---------------------------------------------------------------------------------------------
# Gauges (value at the last update / last event)
# ---------------------------------------------------------------------------------------------
RATIO_MAX = "trulyppo_ratio_max"
RATIO_MIN = "trulyppo_ratio_min"
RATIO_MEAN = "trulyppo_ratio_mean"
CLIP_FRACTION = "trulyppo_clip_fraction"
KL_MEAN = "trulyppo_kl_mean"
KL_MAX = "trulyppo_kl_max"
TRUST_REGION_FRACTION = "trulyppo_trust_region_fraction"
NOT_IMPROVED_FRACTION = "trulyppo_not_improved_fraction"
POLICY_ENTROPY = "trulyppo_policy_entropy"
EXPLAINED_VARIANCE = "trulyppo_explained_variance"
POLICY_LOSS = "trulyppo_policy_loss"
VALUE_LOSS = "trulyppo_value_loss"
PENALTY_BETA = "trulyppo_penalty_beta"
POLICY_VERSION = "trulyppo_policy_version"
EPISODE_RETURN_MEAN = "trulyppo_episode_return_mean"
ACTORS_ALIVE = "trulyppo_actors_alive"
ENV_STEPS_PER_SECOND = "trulyppo_env_steps_per_second"
LAST_UPDATE_TIMESTAMP = "trulyppo_last_update_timestamp_seconds"
ACTOR_LAST_CHUNK_TIMESTAMP = "trulyppo_actor_last_chunk_timestamp_seconds"
SECONDS_SINCE_LAST_CHUNK = "trulyppo_seconds_since_last_chunk"
SURROGATE_MASK_FRACTION = "trulyppo_surrogate_mask_fraction"
TRANSPORT_DEGRADED = "trulyppo_transport_degraded"
EVAL_RETURN = "trulyppo_eval_return"
INFO = "trulyppo_info"

# ---------------------------------------------------------------------------------------------
# Counters: the exposed sample names end in ``_total``; prometheus_client is given the name
# without the suffix (it appends it).
# ---------------------------------------------------------------------------------------------
ENV_STEPS_TOTAL = "trulyppo_env_steps_total"
UPDATES_TOTAL = "trulyppo_updates_total"
EPISODES_TOTAL = "trulyppo_episodes_total"
CHUNKS_TOTAL = "trulyppo_trajectory_chunks_total"
CHUNKS_REJECTED_TOTAL = "trulyppo_trajectory_chunks_rejected_total"
CHUNKS_STALE_TOTAL = "trulyppo_trajectory_chunks_stale_total"
CHUNKS_DROPPED_TOTAL = "trulyppo_trajectory_chunks_dropped_total"
WEIGHTS_PUBLISHED_TOTAL = "trulyppo_weights_published_total"
ACTOR_RESTARTS_TOTAL = "trulyppo_actor_restarts_total"
ENV_ERRORS_TOTAL = "trulyppo_env_errors_total"
ACTORS_LEFT_OUT_TOTAL = "trulyppo_actors_left_out_total"
ACTOR_TIMEOUTS_TOTAL = "trulyppo_actor_timeouts_total"
EVAL_EPISODES_TOTAL = "trulyppo_eval_episodes_total"

# ---------------------------------------------------------------------------------------------
# Histograms
# ---------------------------------------------------------------------------------------------
#: distribution over the last update's samples (replaced every update)
RATIO_HIST = "trulyppo_ratio"
KL_HIST = "trulyppo_kl"
#: cumulative
EPISODE_RETURN_HIST = "trulyppo_episode_return"
UPDATE_DURATION = "trulyppo_update_duration_seconds"
COLLECT_DURATION = "trulyppo_collect_duration_seconds"
POLICY_LAG = "trulyppo_policy_lag"

GAUGES: tuple[str, ...] = (
    RATIO_MAX,
    RATIO_MIN,
    RATIO_MEAN,
    CLIP_FRACTION,
    KL_MEAN,
    KL_MAX,
    TRUST_REGION_FRACTION,
    NOT_IMPROVED_FRACTION,
    POLICY_ENTROPY,
    EXPLAINED_VARIANCE,
    POLICY_LOSS,
    VALUE_LOSS,
    PENALTY_BETA,
    POLICY_VERSION,
    EPISODE_RETURN_MEAN,
    ACTORS_ALIVE,
    ENV_STEPS_PER_SECOND,
    LAST_UPDATE_TIMESTAMP,
    ACTOR_LAST_CHUNK_TIMESTAMP,
    SECONDS_SINCE_LAST_CHUNK,
    SURROGATE_MASK_FRACTION,
    TRANSPORT_DEGRADED,
    EVAL_RETURN,
    INFO,
)
COUNTERS: tuple[str, ...] = (
    ENV_STEPS_TOTAL,
    UPDATES_TOTAL,
    EPISODES_TOTAL,
    CHUNKS_TOTAL,
    CHUNKS_REJECTED_TOTAL,
    CHUNKS_STALE_TOTAL,
    CHUNKS_DROPPED_TOTAL,
    WEIGHTS_PUBLISHED_TOTAL,
    ACTOR_RESTARTS_TOTAL,
    ENV_ERRORS_TOTAL,
    ACTORS_LEFT_OUT_TOTAL,
    ACTOR_TIMEOUTS_TOTAL,
    EVAL_EPISODES_TOTAL,
)
HISTOGRAMS: tuple[str, ...] = (
    RATIO_HIST,
    KL_HIST,
    EPISODE_RETURN_HIST,
    UPDATE_DURATION,
    COLLECT_DURATION,
    POLICY_LAG,
)
#: name -> Prometheus type, for every contract name (counters by their exposed ``_total`` name)
METRIC_TYPES: dict[str, str] = {
    **dict.fromkeys(GAUGES, "gauge"),
    **dict.fromkeys(COUNTERS, "counter"),
    **dict.fromkeys(HISTOGRAMS, "histogram"),
}

# ---------------------------------------------------------------------------------------------
# Buckets (upper bounds; +Inf is implicit)
# ---------------------------------------------------------------------------------------------
#: shows the clip range 1 +- 0.2 (0.8, 1.2), PPO-0.6's 1 +- 0.6 (0.4, 1.6), and the blow-ups
#: (the paper: ppo's max ratio exceeds 4 on every task)
RATIO_BUCKETS: tuple[float, ...] = (
    0.1, 0.25, 0.4, 0.5, 0.6, 0.8, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2, 1.4, 1.5, 1.6, 2.0, 4.0, 8.0,
    16.0,
)  # fmt: skip
#: shows every delta of docs/algorithm.md (0.025, 0.03, 0.035, 0.05) and ppo-penalty's target band
#: (0.01 / 1.5 ~ 0.0067, 0.01 * 1.5 = 0.015)
KL_BUCKETS: tuple[float, ...] = (
    0.0001, 0.001, 0.005, 0.0067, 0.01, 0.015, 0.02, 0.025, 0.03, 0.035, 0.05, 0.1, 0.2, 0.5,
    1.0, 5.0,
)  # fmt: skip
#: MuJoCo / classic-control returns: Pendulum (-1600..-100), Reacher (-5 threshold), Swimmer
#: (90), Hopper / Walker2d / HalfCheetah (3000), Humanoid (5000)
EPISODE_RETURN_BUCKETS: tuple[float, ...] = (
    -2000.0, -1000.0, -500.0, -200.0, -100.0, -50.0, -20.0, -10.0, -5.0, -2.0, 0.0, 10.0, 50.0,
    90.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 3000.0, 4000.0, 5000.0, 6000.0, 8000.0, 10000.0,
)  # fmt: skip
DURATION_BUCKETS: tuple[float, ...] = (
    0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0,
)  # fmt: skip
#: learner version minus the behaviour policy's version, in versions
POLICY_LAG_BUCKETS: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0, 4.0, 8.0, 16.0)

#: reasons pre-initialised at 0 so every series exists from the first scrape
#: the wire decoder's bounded set of rejection reasons (trulyppo.wire.REASONS)
REJECTION_REASONS: tuple[str, ...] = tuple(sorted(wire.REASONS))
#: the actors' bounded set of env-error reasons (the keys of a chunk's ``env_errors``,
#: trulyppo.wire.ENV_ERROR_REASONS)
ENV_ERROR_REASONS: tuple[str, ...] = tuple(wire.ENV_ERROR_REASONS)
#: at most this many distinct reasons per metric; further ones are counted as ``other``
MAX_REASONS = 32
OTHER_REASON = "other"

#: the learner's default metrics port (the CLI's ``--metrics-port``; 0 there means disabled)
DEFAULT_PORT = 9464


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (for tests; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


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


class LearnerMetrics:
    """The learner's Prometheus metrics; see the module docstring and docs/metrics.md."""

    def __init__(
        self,
        run_id: str,
        surrogate: str,
        env_id: str,
        *,
        rejection_reasons: Sequence[str] = REJECTION_REASONS,
        env_error_reasons: Sequence[str] = ENV_ERROR_REASONS,
    ) -> None:
        self.run_id = run_id
        self.surrogate = surrogate
        self.env_id = env_id
        self.registry = CollectorRegistry(auto_describe=True)
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._port: int | None = None
        base = (run_id, surrogate, env_id)
        reg = self.registry

        def gauge(name: str, doc: str, initial: float = math.nan) -> Any:
            child = Gauge(name, doc, BASE_LABELS, registry=reg).labels(*base)
            child.set(initial)
            return child

        def counter(name: str, doc: str) -> Any:
            assert name.endswith("_total")
            return Counter(name[: -len("_total")], doc, BASE_LABELS, registry=reg).labels(*base)

        def histogram(name: str, doc: str, buckets: Sequence[float]) -> Any:
            return Histogram(name, doc, BASE_LABELS, buckets=buckets, registry=reg).labels(*base)

        # --- per-update diagnostics (docs/algorithm.md "Diagnostics"): NaN until the first update
        self._g_ratio_max = gauge(
            RATIO_MAX, "Max of r_t over the last update's batch (final params)."
        )
        self._g_ratio_min = gauge(
            RATIO_MIN, "Min of r_t over the last update's batch (final params)."
        )
        self._g_ratio_mean = gauge(
            RATIO_MEAN, "Mean of r_t over the last update's batch (final params)."
        )
        self._g_clip = gauge(
            CLIP_FRACTION,
            "Share of the last update's samples with |r_t - 1| >= 0.2 (any surrogate).",
        )
        self._g_kl_mean = gauge(KL_MEAN, "Mean per-state KL(pi_old||pi_new) of the last update.")
        self._g_kl_max = gauge(KL_MAX, "Max per-state KL(pi_old||pi_new) of the last update.")
        self._g_tr = gauge(
            TRUST_REGION_FRACTION, "Share of the last update's samples with kl_t >= delta."
        )
        self._g_not_improved = gauge(
            NOT_IMPROVED_FRACTION,
            "Share of the last update's samples with r_t*A_t < A_t and the constraint violated.",
        )
        self._g_entropy = gauge(
            POLICY_ENTROPY, "Mean entropy of pi_new over the last update (nats)."
        )
        self._g_ev = gauge(EXPLAINED_VARIANCE, "Explained variance of the value function.")
        self._g_policy_loss = gauge(POLICY_LOSS, "Policy loss -mean(L_t) of the last update.")
        self._g_value_loss = gauge(VALUE_LOSS, "Clipped value loss of the last update.")
        self._g_beta = gauge(PENALTY_BETA, "ppo-penalty's adaptive KL coefficient (NaN otherwise).")
        self._g_version = gauge(POLICY_VERSION, "Policy version after the last update.")
        self._g_mask = gauge(
            SURROGATE_MASK_FRACTION,
            "Share of the last update's samples in the surrogate's clipped/triggered branch.",
        )
        self._g_sps = gauge(
            ENV_STEPS_PER_SECOND, "Environment steps per second at the last update."
        )
        self._g_return_mean = gauge(
            EPISODE_RETURN_MEAN,
            "Mean return of the recently finished episodes (undiscounted, raw).",
        )
        # --- liveness: initialised to the creation time so a learner that never finishes an
        # update still trips the "stuck" alert
        self._g_last_update = gauge(
            LAST_UPDATE_TIMESTAMP, "Unix time of the last finished update.", time.time()
        )
        self._g_oldest_chunk = gauge(
            ACTOR_LAST_CHUNK_TIMESTAMP,
            "Oldest last-chunk Unix time over the live actors (the most silent actor).",
        )
        self._g_since_chunk = gauge(
            SECONDS_SINCE_LAST_CHUNK,
            "Seconds since the most silent live actor last delivered a chunk.",
        )
        self._g_actors_alive = gauge(ACTORS_ALIVE, "Actors currently alive.", 0.0)
        self._g_degraded = gauge(
            TRANSPORT_DEGRADED, "1 while the trajectory/weights transport is degraded, else 0.", 0.0
        )
        self._g_eval_return = gauge(
            EVAL_RETURN,
            "Mean return of the last deterministic evaluation (--eval-every; raw reward).",
        )
        info = Gauge(
            INFO, "Constant 1; identifies the run.", (*BASE_LABELS, LABEL_VERSION), registry=reg
        )
        info.labels(*base, __version__).set(1)

        # --- counters
        self._c_env_steps = counter(ENV_STEPS_TOTAL, "Environment steps consumed by the learner.")
        self._c_updates = counter(UPDATES_TOTAL, "Policy updates finished.")
        self._c_episodes = counter(EPISODES_TOTAL, "Episodes finished.")
        self._c_chunks = counter(CHUNKS_TOTAL, "Trajectory chunks accepted by the learner.")
        self._c_rejected = _ReasonCounter(
            Counter(
                CHUNKS_REJECTED_TOTAL[: -len("_total")],
                "Trajectory chunks rejected, by reason.",
                (*BASE_LABELS, LABEL_REASON),
                registry=reg,
            ),
            base,
            rejection_reasons,
        )
        self._c_stale = counter(CHUNKS_STALE_TOTAL, "Chunks discarded as too old (policy lag).")
        self._c_dropped = counter(
            CHUNKS_DROPPED_TOTAL, "Chunks dropped from a full queue (drop-oldest)."
        )
        self._c_weights = counter(WEIGHTS_PUBLISHED_TOTAL, "Weight snapshots published to actors.")
        self._c_restarts = counter(ACTOR_RESTARTS_TOTAL, "Actors restarted after a failure.")
        self._c_env_errors = _ReasonCounter(
            Counter(
                ENV_ERRORS_TOTAL[: -len("_total")],
                "Environment errors reported by actors, by reason.",
                (*BASE_LABELS, LABEL_REASON),
                registry=reg,
            ),
            base,
            env_error_reasons,
        )
        self._c_left_out = counter(
            ACTORS_LEFT_OUT_TOTAL, "Actors left out of a sync update (did not deliver in time)."
        )
        self._c_timeouts = counter(ACTOR_TIMEOUTS_TOTAL, "Actor calls that timed out.")
        self._c_eval_episodes = counter(
            EVAL_EPISODES_TOTAL, "Deterministic evaluation episodes finished."
        )

        # --- histograms
        self._h_return = histogram(
            EPISODE_RETURN_HIST,
            "Returns of finished episodes (raw reward).",
            EPISODE_RETURN_BUCKETS,
        )
        self._h_update = histogram(
            UPDATE_DURATION, "Wall time of one update's optimisation phase.", DURATION_BUCKETS
        )
        self._h_collect = histogram(
            COLLECT_DURATION, "Wall time spent gathering one update's batch.", DURATION_BUCKETS
        )
        self._h_lag = _BulkHistogram(
            POLICY_LAG,
            "Policy lag (learner version - behaviour version) of the chunks of each update.",
            POLICY_LAG_BUCKETS,
            base,
        )
        reg.register(self._h_lag)
        self._last_update_hists = _LastUpdateHistograms(base)
        reg.register(self._last_update_hists)

        # updates.jsonl key -> gauge; NaN in episode_return_mean leaves the gauge unchanged
        self._record_gauges: tuple[tuple[str, Any], ...] = (
            ("ratio_max", self._g_ratio_max),
            ("ratio_min", self._g_ratio_min),
            ("ratio_mean", self._g_ratio_mean),
            ("clip_fraction", self._g_clip),
            ("kl_max", self._g_kl_max),
            ("kl_mean", self._g_kl_mean),
            ("trust_region_fraction", self._g_tr),
            ("not_improved_fraction", self._g_not_improved),
            ("entropy", self._g_entropy),
            ("explained_variance", self._g_ev),
            ("policy_loss", self._g_policy_loss),
            ("value_loss", self._g_value_loss),
            ("beta", self._g_beta),
            ("policy_version", self._g_version),
            ("mask_fraction", self._g_mask),
            ("sps", self._g_sps),
        )

    # ----------------------------------------------------------------------------- HTTP server
    @property
    def port(self) -> int | None:
        """The port being served, or None."""
        return self._port

    def serve(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> int:
        """Serve ``/metrics`` on ``host:port`` from a daemon thread; returns the bound port.

        ``port`` must be > 0 (the CLI maps its "0 = disabled" before calling this). Raises
        ``OSError`` naming the address when it cannot be bound (e.g. already in use).
        """
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ConfigError(f"metrics port must be an integer in 1..65535, got {port!r}")
        if self._server is not None:
            raise RuntimeError(f"metrics already served on port {self._port}")
        try:
            server, thread = start_http_server(port, addr=host, registry=self.registry)
        except OSError as e:
            hint = (
                " (already in use: another learner or exporter?)"
                if e.errno == errno.EADDRINUSE
                else ""
            )
            raise OSError(
                e.errno, f"cannot serve Prometheus metrics on {host}:{port}: {e.strerror}{hint}"
            ) from e
        self._server, self._thread = server, thread
        self._port = int(server.server_address[1])
        return self._port

    def close(self) -> None:
        """Stop the HTTP server and free its port (idempotent)."""
        server, thread = self._server, self._thread
        self._server = self._thread = self._port = None
        if server is not None:
            server.shutdown()
            server.server_close()
        if thread is not None:
            thread.join(timeout=5.0)

    def __enter__(self) -> LearnerMetrics:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------- per update
    def observe_update(
        self,
        record: Mapping[str, float],
        ratio: np.ndarray,
        kl: np.ndarray,
        update_seconds: float,
        collect_seconds: float,
        policy_lags: np.ndarray,
    ) -> None:
        """Record one finished update.

        ``record`` is the update's ``updates.jsonl`` line; ``ratio`` / ``kl`` are the per-sample
        ``r_t`` / ``kl_t`` of the whole batch under the final parameters (they replace the
        ``trulyppo_ratio`` / ``trulyppo_kl`` distributions); ``policy_lags`` has one entry per
        chunk (or sample) of the batch and is added to the cumulative policy-lag histogram.
        """
        for key, child in self._record_gauges:
            value = record.get(key)
            if value is not None:
                child.set(float(value))
        ret = record.get("episode_return_mean")
        if ret is not None and not math.isnan(float(ret)):
            self._g_return_mean.set(float(ret))
        self._last_update_hists.update(ratio, kl)
        self._h_update.observe(float(update_seconds))
        self._h_collect.observe(float(collect_seconds))
        self._h_lag.observe_many(policy_lags)
        self._c_updates.inc()
        self._g_last_update.set(time.time())

    def observe_episodes(self, returns: Sequence[float]) -> None:
        """Finished episodes' returns (cumulative histogram + episode counter)."""
        n = 0
        for r in returns:
            self._h_return.observe(float(r))
            n += 1
        if n:
            self._c_episodes.inc(n)

    def observe_eval(self, returns: Sequence[float]) -> None:
        """One deterministic evaluation's episode returns (``--eval-every``)."""
        if len(returns):
            self._g_eval_return.set(float(np.mean(returns)))
            self._c_eval_episodes.inc(len(returns))

    def add_env_steps(self, n: int) -> None:
        if n > 0:
            self._c_env_steps.inc(n)

    # ----------------------------------------------------------------------------- chunks
    def chunk_accepted(self) -> None:
        self._c_chunks.inc()

    def chunk_rejected(self, reason: str) -> None:
        self._c_rejected.inc(reason)

    def chunk_stale(self) -> None:
        self._c_stale.inc()

    def chunk_dropped(self, n: int = 1) -> None:
        if n > 0:
            self._c_dropped.inc(n)

    # ----------------------------------------------------------------------------- actors
    def weights_published(self) -> None:
        self._c_weights.inc()

    def actor_restarted(self) -> None:
        self._c_restarts.inc()

    def env_errors(self, reason: str, n: int) -> None:
        if n > 0:
            self._c_env_errors.inc(reason, n)

    def set_actors_alive(self, n: int) -> None:
        self._g_actors_alive.set(n)

    def actors_left_out(self, n: int) -> None:
        if n > 0:
            self._c_left_out.inc(n)

    def actor_timeout(self) -> None:
        self._c_timeouts.inc()

    def set_last_chunk_times(self, oldest_unix: float, now: float) -> None:
        """``oldest_unix``: min over live actors of their last chunk's arrival time (NaN: none)."""
        oldest = float(oldest_unix)
        self._g_oldest_chunk.set(oldest)
        self._g_since_chunk.set(math.nan if math.isnan(oldest) else max(0.0, float(now) - oldest))

    def set_transport_degraded(self, degraded: bool) -> None:
        self._g_degraded.set(1.0 if degraded else 0.0)
