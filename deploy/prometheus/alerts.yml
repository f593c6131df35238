# Alert rules for the trulyppo learner. Every expression uses only names the learner exports
# (src/trulyppo/metrics.py); the rationale for each threshold is in docs/metrics.md.
groups:
  - name: trulyppo
    rules:
      - alert: TrulyppoStuck
        # the timestamp starts at the learner's start time, so a learner that never finishes its
        # first update also fires
        expr: time() - trulyppo_last_update_timestamp_seconds > 600
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "trulyppo learner {{ $labels.run_id }} has not finished an update for 10 minutes"
          description: >-
            Last update of run {{ $labels.run_id }} ({{ $labels.surrogate }} on
            {{ $labels.env_id }}) was {{ $value | humanizeDuration }} ago. Check actors
            (trulyppo_actors_alive), the transport (trulyppo_transport_degraded) and the
            learner's logs.

      - alert: TrulyppoNoActors
        expr: trulyppo_actors_alive == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "trulyppo run {{ $labels.run_id }} has no live actors"
          description: >-
            No actor has been alive for 2 minutes; the learner cannot collect experience.
            Restarts so far: see trulyppo_actor_restarts_total.

      - alert: TrulyppoRejectedChunks
        expr: sum by (run_id, surrogate, env_id, reason) (rate(trulyppo_trajectory_chunks_rejected_total[5m])) > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }} rejects trajectory chunks ({{ $labels.reason }})"
          description: >-
            {{ $value | humanize }} chunks/s rejected with reason {{ $labels.reason }} for 5
            minutes. A version or schema mismatch between actors and learner, or actors of
            another run publishing on the same key.

      - alert: TrulyppoRatioExplosion
        # the paper's symptom of ppo: the max ratio exceeds 4 although the clip bound is 1.2
        expr: trulyppo_ratio_max > 4
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }}: max likelihood ratio above 4 for 10 minutes"
          description: >-
            max r_t = {{ $value | humanize }} under {{ $labels.surrogate }} on
            {{ $labels.env_id }}: the policy leaves the proximal region (expected for ppo,
            ppo eps=0.6 and a2c per the paper; a bug for ppo-rb / truly-ppo).

      - alert: TrulyppoTransportDegraded
        expr: trulyppo_transport_degraded == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }}: transport degraded"
          description: >-
            The trajectory/weights transport has been degraded for a minute (the learner fell
            back or lost its session); throughput and policy lag will suffer.
