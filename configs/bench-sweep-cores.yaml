# A short sweep at the paper's scale for measuring how busy `forgetful sweep` keeps the cores
# (sweep.json "utilisation") and how its wall time compares with `--estimate`'s prediction:
#   forgetful sweep configs/bench-sweep-cores.yaml --estimate
#   forgetful sweep configs/bench-sweep-cores.yaml --out /tmp/bench-sweep-cores --no-report
# docs/benchmarks.md has the figures.
name: bench-sweep-cores
parallel: 2
settings:
  env: pendulum
  features: g,l
  rounds: 6
  samples_per_round: 20000
  eval_contexts_per_set: 0
  eval_episodes: 10
  train_protocol: fixed-steps
  actors: 1
grid:
  seed: 0
  estimator: [mlp-wide, mlp-narrow, lstm, gru]
  deletion: random
  alpha: [0.5, 1.0]
