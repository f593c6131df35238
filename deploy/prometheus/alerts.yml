# Alert rules for the trulyppo learner. Every expression uses only names the learner exports
# (services/learner/trulyppo_learner/metric_names.py); the rationale for each threshold is in docs/metrics.md.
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

  # Liveness (docs/reliability.md): tell a stuck run from a slow one. Stuck = no update at all
  # (TrulyppoStuck) or no chunk from a live actor (TrulyppoActorsSilent); slow = updates keep
  # coming but throughput fell (TrulyppoSlow); gone = the learner is not even scraped.
  - name: trulyppo-liveness
    rules:
      - alert: TrulyppoLearnerDown
        # when the learner dies its series vanish, so the timestamp rules above cannot fire
        expr: up{job="trulyppo-learner"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "trulyppo learner {{ $labels.instance }} is not answering scrapes"
          description: >-
            Prometheus has not scraped the learner for 2 minutes: the process died or hangs.
            A killed run continues with `trulyppo train --resume RUN_DIR` from its last
            checkpoint.

      - alert: TrulyppoActorsSilent
        # stuck actors: the most silent live actor has delivered nothing for 5 minutes
        # (trulyppo_actor_last_chunk_timestamp_seconds is the oldest last-chunk time of the
        # live actors); a merely slow actor still delivers a chunk per policy version
        expr: >-
          (time() - trulyppo_actor_last_chunk_timestamp_seconds > 300)
          and on (run_id, surrogate, env_id) (trulyppo_actors_alive > 0)
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "trulyppo run {{ $labels.run_id }}: a live actor has sent no chunk for 5 minutes"
          description: >-
            Its last chunk arrived {{ $value | humanizeDuration }} ago although Ray reports it
            alive: a wedged simulator or a broken link. The learner restarts actors whose
            heartbeats stop (--heartbeat-timeout); check trulyppo_transport_degraded and the
            actor logs.

      - alert: TrulyppoSlow
        # slow, not stuck: updates keep coming (one within 10 minutes) but env steps/s in the
        # last 15 minutes are below half of the hour before
        expr: >-
          (time() - trulyppo_last_update_timestamp_seconds < 600)
          and on (run_id, surrogate, env_id)
          (rate(trulyppo_env_steps_total[15m]) < 0.5 * rate(trulyppo_env_steps_total[1h] offset 15m))
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }} is training at less than half its usual speed"
          description: >-
            Updates still complete, so the run is not stuck, but throughput fell: actors left
            out or restarting (trulyppo_actors_left_out_total, trulyppo_actor_restarts_total),
            a degraded transport, or a shared machine under load.

      - alert: TrulyppoActorCrashLoop
        expr: increase(trulyppo_actor_restarts_total[15m]) > 3
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }}: actors restarted {{ $value | humanize }} times in 15 minutes"
          description: >-
            Actors keep crashing or hanging; each slot is given up after --actor-max-restarts
            restarts (with a doubling back-off between them). Check the actor logs.

      - alert: TrulyppoActorsLeftOut
        # sync mode: batches are being completed without some actor, for 10 minutes on end
        expr: increase(trulyppo_actors_left_out_total[5m]) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }}: sync batches keep leaving actors out"
          description: >-
            For 10 minutes, updates trained without every actor's chunk (an actor down for
            longer than --sync-wait). Batches are smaller than configured.

      - alert: TrulyppoEnvErrors
        expr: >-
          sum by (run_id, surrogate, env_id, reason) (rate(trulyppo_env_errors_total[10m])) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "trulyppo run {{ $labels.run_id }}: the simulator keeps failing ({{ $labels.reason }})"
          description: >-
            {{ $value | humanize }} env errors/s with reason {{ $labels.reason }}: the broken
            episodes are discarded (never trained on), but this many means lost data and a
            simulation problem worth a look.
