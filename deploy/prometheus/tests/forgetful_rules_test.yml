# promtool test rules deploy/prometheus/tests/forgetful_rules_test.yml
rule_files:
  - ../rules/forgetful.yml
evaluation_interval: 1m

tests:
  - interval: 1m
    input_series:
      - series: 'forgetful_store_corrupt_entries_total{run_id="r1",env="pendulum",estimator="mlp-narrow",strategy="random"}'
        values: "0 0 0 2 2 2 2 2 2 2 2 2 2 2 2 2 2 2 2 2"
      - series: 'forgetful_store_corrupt_entries_total{run_id="r2",env="pendulum",estimator="mlp-narrow",strategy="random"}'
        values: "0x20"
      - series: 'forgetful_store_trajectories{run_id="r1",env="pendulum",estimator="mlp-narrow",strategy="random",origin_round="1"}'
        values: "8x20"
      - series: 'forgetful_store_trajectories{run_id="r1",env="pendulum",estimator="mlp-narrow",strategy="random",origin_round="2"}'
        values: "10x20"
    alert_rule_test:
      - eval_time: 5m
        alertname: ForgetfulCorruptStoreEntries
        exp_alerts:
          - exp_labels:
              severity: warning
              run_id: r1
              env: pendulum
              estimator: mlp-narrow
              strategy: random
            exp_annotations:
              summary: "run r1: readers skipped corrupt store entries"
              description: "2 store entries failed to decode or validate in 10 minutes."
      - eval_time: 19m
        alertname: ForgetfulCorruptStoreEntries
        exp_alerts: []
    promql_expr_test:
      - expr: forgetful:store_trajectories:sum
        eval_time: 2m
        exp_samples:
          - labels: 'forgetful:store_trajectories:sum{run_id="r1",env="pendulum",estimator="mlp-narrow",strategy="random"}'
            value: 18

  - interval: 1m
    # The round started at t=0 (unix time 0 in promtool) and never ends; the run never finishes.
    input_series:
      - series: 'forgetful_round_start_timestamp_seconds{run_id="r3",env="pendulum",estimator="mlp-narrow",strategy="random"}'
        values: "0x90"
      - series: 'forgetful_run_end_timestamp_seconds{run_id="r3",env="pendulum",estimator="mlp-narrow",strategy="random"}'
        values: "0x90"
      - series: 'forgetful_round{run_id="r3",env="pendulum",estimator="mlp-narrow",strategy="random"}'
        values: "2x90"
    alert_rule_test:
      - eval_time: 30m
        alertname: ForgetfulRoundStalled
        exp_alerts: []
      - eval_time: 70m
        alertname: ForgetfulRoundStalled
        exp_alerts:
          - exp_labels:
              severity: warning
              run_id: r3
              env: pendulum
              estimator: mlp-narrow
              strategy: random
            exp_annotations:
              summary: "run r3: current round running for 4200 s"
              description: "The current round started over an hour ago and the run has not finished."
