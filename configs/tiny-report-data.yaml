# The tiny runs committed under tests/data/report-tiny/ (rebuilt with
#   forgetful sweep configs/tiny-report-data.yaml --out /tmp/tiny-report
# then forgetful.experiments.report.export_results). Far too small to mean anything: they only
# exercise every table and plot of `forgetful report`.
name: tiny-report-data
parallel: 2
settings:
  env: pendulum
  features: g,l
  rounds: 3
  samples_per_round: 1000
  eval_contexts_per_set: 2
  train_protocol: early-stopping
  max_epochs: 1
  envs_per_actor: 4
grid:
  - estimator: [mlp-narrow, lstm]
    deletion: random
    alpha: [0.5, 1.0]
    seed: [0, 1]
  - estimator: [mlp-narrow, lstm]
    deletion: [stale, uniform]
    alpha: 0.5
    seed: 0
