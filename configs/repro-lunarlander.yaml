# The LunarLander part of the reproduction, same scale as configs/repro-pendulum.yaml (see
# docs/results.md for what was run). Blocks are written seed by seed, so a sweep stopped early
# holds complete seeds; running the same command again resumes it.
#   forgetful sweep configs/repro-lunarlander.yaml --out /tmp/repro-lunarlander
name: repro-lunarlander
parallel: 2
settings:
  # the protocol these committed results were produced under (the default is now fixed-steps)
  train_protocol: early-stopping
  env: lunarlander
  features: GRAVITY_X,GRAVITY_Y
  rounds: 4
  samples_per_round: 5000
  eval_contexts_per_set: 10
  eval_episodes: 10
  actors: 1
grid:
  - &random
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: random
    alpha: [0.5, 0.8, 0.9, 1.0]
  - &strategies
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: [stale, uniform]
    alpha: 0.8
  - {<<: *random, seed: 1}
  - {<<: *strategies, seed: 1}
  - {<<: *random, seed: 2}
  - {<<: *strategies, seed: 2}
  - {<<: *random, seed: 3}
  - {<<: *strategies, seed: 3}
  - {<<: *random, seed: 4}
  - {<<: *strategies, seed: 4}
