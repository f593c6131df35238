"""The learner's Prometheus metrics. Every name is a public contract (see docs/metrics.md).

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

The names, buckets and reasons live in :mod:`trulyppo_learner.metric_names` and are re-exported
here (``trulyppo_learner.metrics.RATIO_MAX`` etc.); the custom collectors in
:mod:`trulyppo_learner.metric_collectors`.
"""

from __future__ import annotations

import errno
import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from trulyppo import __version__
from trulyppo.errors import ConfigError
from trulyppo.ports import free_port as free_port  # re-exported: tests import it from here
from trulyppo_learner.metric_collectors import (
    _BulkHistogram,
    _LastUpdateHistograms,
    _ReasonCounter,
)
from trulyppo_learner.metric_names import *  # noqa: F403  (this module re-exports the contract)
from trulyppo_learner.metric_names import (
    ACTOR_LAST_CHUNK_TIMESTAMP,
    ACTOR_RESTARTS_TOTAL,
    ACTOR_TIMEOUTS_TOTAL,
    ACTORS_ALIVE,
    ACTORS_LEFT_OUT_TOTAL,
    BASE_LABELS,
    CHUNKS_DROPPED_TOTAL,
    CHUNKS_REJECTED_TOTAL,
    CHUNKS_STALE_TOTAL,
    CHUNKS_TOTAL,
    CLIP_FRACTION,
    COLLECT_DURATION,
    DEFAULT_PORT,
    DURATION_BUCKETS,
    ENV_ERROR_REASONS,
    ENV_ERRORS_TOTAL,
    ENV_STEPS_PER_SECOND,
    ENV_STEPS_TOTAL,
    EPISODE_RETURN_BUCKETS,
    EPISODE_RETURN_HIST,
    EPISODE_RETURN_MEAN,
    EPISODES_TOTAL,
    EVAL_EPISODES_TOTAL,
    EVAL_RETURN,
    EXPLAINED_VARIANCE,
    INFO,
    KL_MAX,
    KL_MEAN,
    LABEL_REASON,
    LABEL_VERSION,
    LAST_UPDATE_TIMESTAMP,
    NOT_IMPROVED_FRACTION,
    PENALTY_BETA,
    POLICY_ENTROPY,
    POLICY_LAG,
    POLICY_LAG_BUCKETS,
    POLICY_LOSS,
    POLICY_VERSION,
    RATIO_MAX,
    RATIO_MEAN,
    RATIO_MIN,
    REJECTION_REASONS,
    SECONDS_SINCE_LAST_CHUNK,
    SURROGATE_MASK_FRACTION,
    TRANSPORT_DEGRADED,
    TRUST_REGION_FRACTION,
    UPDATE_DURATION,
    UPDATES_TOTAL,
    VALUE_LOSS,
    WEIGHTS_PUBLISHED_TOTAL,
)
from trulyppo_learner.records import UpdateGauges, UpdateRecord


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
        self._base = (run_id, surrogate, env_id)
        self._make_gauges()
        self._make_counters(rejection_reasons, env_error_reasons)
        self._make_histograms()

    def _gauge(self, name: str, doc: str, initial: float = math.nan) -> Any:
        child = Gauge(name, doc, BASE_LABELS, registry=self.registry).labels(*self._base)
        child.set(initial)
        return child

    def _counter(self, name: str, doc: str) -> Any:
        assert name.endswith("_total")
        family = Counter(name[: -len("_total")], doc, BASE_LABELS, registry=self.registry)
        return family.labels(*self._base)

    def _histogram(self, name: str, doc: str, buckets: Sequence[float]) -> Any:
        family = Histogram(name, doc, BASE_LABELS, buckets=buckets, registry=self.registry)
        return family.labels(*self._base)

    # one declaration per metric: long but flat, the contract read top to bottom
    def _make_gauges(self) -> None:
        # --- per-update diagnostics (docs/algorithm.md "Diagnostics"): NaN until the first update
        self._g_ratio_max = self._gauge(
            RATIO_MAX, "Max of r_t over the last update's batch (final params)."
        )
        self._g_ratio_min = self._gauge(
            RATIO_MIN, "Min of r_t over the last update's batch (final params)."
        )
        self._g_ratio_mean = self._gauge(
            RATIO_MEAN, "Mean of r_t over the last update's batch (final params)."
        )
        self._g_clip = self._gauge(
            CLIP_FRACTION,
            "Share of the last update's samples with |r_t - 1| >= 0.2 (any surrogate).",
        )
        self._g_kl_mean = self._gauge(
            KL_MEAN, "Mean per-state KL(pi_old||pi_new) of the last update."
        )
        self._g_kl_max = self._gauge(KL_MAX, "Max per-state KL(pi_old||pi_new) of the last update.")
        self._g_tr = self._gauge(
            TRUST_REGION_FRACTION, "Share of the last update's samples with kl_t >= delta."
        )
        self._g_not_improved = self._gauge(
            NOT_IMPROVED_FRACTION,
            "Share of the last update's samples with r_t*A_t < A_t and the constraint violated.",
        )
        self._g_entropy = self._gauge(
            POLICY_ENTROPY, "Mean entropy of pi_new over the last update (nats)."
        )
        self._g_ev = self._gauge(EXPLAINED_VARIANCE, "Explained variance of the value function.")
        self._g_policy_loss = self._gauge(POLICY_LOSS, "Policy loss -mean(L_t) of the last update.")
        self._g_value_loss = self._gauge(VALUE_LOSS, "Clipped value loss of the last update.")
        self._g_beta = self._gauge(
            PENALTY_BETA, "ppo-penalty's adaptive KL coefficient (NaN otherwise)."
        )
        self._g_version = self._gauge(POLICY_VERSION, "Policy version after the last update.")
        self._g_mask = self._gauge(
            SURROGATE_MASK_FRACTION,
            "Share of the last update's samples in the surrogate's clipped/triggered branch.",
        )
        self._g_sps = self._gauge(
            ENV_STEPS_PER_SECOND, "Environment steps per second at the last update."
        )
        self._g_return_mean = self._gauge(
            EPISODE_RETURN_MEAN,
            "Mean return of the recently finished episodes (undiscounted, raw).",
        )
        # --- liveness: initialised to the creation time so a learner that never finishes an
        # update still trips the "stuck" alert
        self._g_last_update = self._gauge(
            LAST_UPDATE_TIMESTAMP, "Unix time of the last finished update.", time.time()
        )
        self._g_oldest_chunk = self._gauge(
            ACTOR_LAST_CHUNK_TIMESTAMP,
            "Oldest last-chunk Unix time over the live actors (the most silent actor).",
        )
        self._g_since_chunk = self._gauge(
            SECONDS_SINCE_LAST_CHUNK,
            "Seconds since the most silent live actor last delivered a chunk.",
        )
        self._g_actors_alive = self._gauge(ACTORS_ALIVE, "Actors currently alive.", 0.0)
        self._g_degraded = self._gauge(
            TRANSPORT_DEGRADED, "1 while the trajectory/weights transport is degraded, else 0.", 0.0
        )
        self._g_eval_return = self._gauge(
            EVAL_RETURN,
            "Mean return of the last deterministic evaluation (--eval-every; raw reward).",
        )
        info = Gauge(
            INFO,
            "Constant 1; identifies the run.",
            (*BASE_LABELS, LABEL_VERSION),
            registry=self.registry,
        )
        info.labels(*self._base, __version__).set(1)

    def _make_counters(
        self, rejection_reasons: Sequence[str], env_error_reasons: Sequence[str]
    ) -> None:
        # --- counters
        self._c_env_steps = self._counter(
            ENV_STEPS_TOTAL, "Environment steps consumed by the learner."
        )
        self._c_updates = self._counter(UPDATES_TOTAL, "Policy updates finished.")
        self._c_episodes = self._counter(EPISODES_TOTAL, "Episodes finished.")
        self._c_chunks = self._counter(CHUNKS_TOTAL, "Trajectory chunks accepted by the learner.")
        self._c_rejected = _ReasonCounter(
            Counter(
                CHUNKS_REJECTED_TOTAL[: -len("_total")],
                "Trajectory chunks rejected, by reason.",
                (*BASE_LABELS, LABEL_REASON),
                registry=self.registry,
            ),
            self._base,
            rejection_reasons,
        )
        self._c_stale = self._counter(
            CHUNKS_STALE_TOTAL,
            "Valid chunks not trained on: older than the batch's policy version (sync) or "
            "beyond --max-policy-lag (async), a second chunk of one version from one actor "
            "slot, or sent by an incarnation declared hung or dead.",
        )
        self._c_dropped = self._counter(
            CHUNKS_DROPPED_TOTAL, "Chunks dropped from a full queue (drop-oldest)."
        )
        self._c_weights = self._counter(
            WEIGHTS_PUBLISHED_TOTAL, "Weight snapshots published to actors."
        )
        self._c_restarts = self._counter(ACTOR_RESTARTS_TOTAL, "Actors restarted after a failure.")
        self._c_env_errors = _ReasonCounter(
            Counter(
                ENV_ERRORS_TOTAL[: -len("_total")],
                "Environment errors reported by actors, by reason.",
                (*BASE_LABELS, LABEL_REASON),
                registry=self.registry,
            ),
            self._base,
            env_error_reasons,
        )
        self._c_left_out = self._counter(
            ACTORS_LEFT_OUT_TOTAL, "Actors left out of a sync update (did not deliver in time)."
        )
        self._c_timeouts = self._counter(
            ACTOR_TIMEOUTS_TOTAL,
            "Silent periods: --actor-timeout seconds in which the learner waited and no "
            "trajectory chunk arrived from any actor.",
        )
        self._c_eval_episodes = self._counter(
            EVAL_EPISODES_TOTAL, "Deterministic evaluation episodes finished."
        )

    def _make_histograms(self) -> None:
        # --- histograms
        self._h_return = self._histogram(
            EPISODE_RETURN_HIST,
            "Returns of finished episodes (raw reward).",
            EPISODE_RETURN_BUCKETS,
        )
        self._h_update = self._histogram(
            UPDATE_DURATION, "Wall time of one update's optimisation phase.", DURATION_BUCKETS
        )
        self._h_collect = self._histogram(
            COLLECT_DURATION, "Wall time spent gathering one update's batch.", DURATION_BUCKETS
        )
        self._h_lag = _BulkHistogram(
            POLICY_LAG,
            "Policy lag (learner version - behaviour version) of the chunks of each update.",
            POLICY_LAG_BUCKETS,
            self._base,
        )
        self.registry.register(self._h_lag)
        self._last_update_hists = _LastUpdateHistograms(self._base)
        self.registry.register(self._last_update_hists)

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
        record: UpdateRecord | Mapping[str, Any],
        ratio: np.ndarray,
        kl: np.ndarray,
        update_seconds: float,
        collect_seconds: float,
        policy_lags: np.ndarray,
    ) -> None:
        """Record one finished update.

        ``record`` is the update's :class:`UpdateRecord` (or its updates.jsonl line as a
        mapping, missing keys leaving their gauge unchanged); ``ratio`` / ``kl`` are the
        per-sample ``r_t`` / ``kl_t`` of the whole batch under the final parameters (they
        replace the ``trulyppo_ratio`` / ``trulyppo_kl`` distributions); ``policy_lags`` has one
        entry per chunk (or sample) of the batch and is added to the cumulative policy-lag
        histogram.
        """
        g = UpdateGauges.of(record)
        for child, value in (
            (self._g_ratio_max, g.ratio_max),
            (self._g_ratio_min, g.ratio_min),
            (self._g_ratio_mean, g.ratio_mean),
            (self._g_clip, g.clip_fraction),
            (self._g_kl_max, g.kl_max),
            (self._g_kl_mean, g.kl_mean),
            (self._g_tr, g.trust_region_fraction),
            (self._g_not_improved, g.not_improved_fraction),
            (self._g_entropy, g.entropy),
            (self._g_ev, g.explained_variance),
            (self._g_policy_loss, g.policy_loss),
            (self._g_value_loss, g.value_loss),
            (self._g_beta, g.beta),
            (self._g_version, g.policy_version),
            (self._g_mask, g.mask_fraction),
            (self._g_sps, g.sps),
        ):
            if value is not None:
                child.set(value)
        # no finished episode: the record holds NaN and the gauge keeps the last mean
        if g.episode_return_mean is not None and not math.isnan(g.episode_return_mean):
            self._g_return_mean.set(g.episode_return_mean)
        self._last_update_hists.update(ratio, kl)
        self._h_update.observe(float(update_seconds))
        self._h_collect.observe(float(collect_seconds))
        self._h_lag.observe_many(policy_lags)
        self._c_updates.inc()
        self._g_last_update.set(time.time())

    def observe_record(self, record: UpdateRecord) -> None:
        """Everything one update tells the metrics: env errors, env steps, the finished
        episodes are the caller's (:class:`~trulyppo_learner.runlog.PrometheusLogger`)."""
        self.observe_update(
            record,
            record.stats.ratio,
            record.stats.kl,
            record.update_seconds,
            record.collect_seconds,
            record.policy_lags,
        )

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
