# Recording and alerting rules over the forgetful_* metrics (see docs/deploy.md for the list).
groups:
  - name: forgetful-recording
    rules:
      - record: forgetful:store_trajectories:sum
        expr: sum without (origin_round) (forgetful_store_trajectories)
      - record: forgetful:env_steps:rate1m
        expr: rate(forgetful_env_steps_total[1m])
      - record: forgetful:phase_duration_seconds:mean5m
        expr: >-
          rate(forgetful_phase_duration_seconds_sum[5m])
          / rate(forgetful_phase_duration_seconds_count[5m])

  - name: forgetful-alerts
    rules:
      - alert: ForgetfulCorruptStoreEntries
        expr: increase(forgetful_store_corrupt_entries_total[10m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "run {{ $labels.run_id }}: readers skipped corrupt store entries"
          description: "{{ $value }} store entries failed to decode or validate in 10 minutes."

      - alert: ForgetfulRoundStalled
        # A round that has run for over an hour in a run that has not finished.
        expr: >-
          (time() - forgetful_round_start_timestamp_seconds > 3600)
          and (forgetful_run_end_timestamp_seconds == 0)
          and (forgetful_round > 0)
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "run {{ $labels.run_id }}: current round running for {{ $value }} s"
          description: "The current round started over an hour ago and the run has not finished."

      - alert: ForgetfulPolicyLag
        # Rollouts acting on weights at least one round stale, for most trajectories.
        expr: >-
          histogram_quantile(0.5, sum by (le, run_id)
          (rate(forgetful_policy_lag_rounds_bucket[10m]))) >= 1
        for: 10m
        labels:
          severity: info
        annotations:
          summary: "run {{ $labels.run_id }}: median policy lag {{ $value }} rounds"
