"""The learner's metric names, buckets and reason sets: the public contract of docs/metrics.md.

Kept apart from :mod:`trulyppo_learner.metrics` (which re-exports every name) so that the
dashboard and alert checks and the collectors read them without the registry code.
"""

from __future__ import annotations

from trulyppo import wire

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
