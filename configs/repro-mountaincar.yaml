# The MountainCar part of the reproduction, same scale as configs/repro-pendulum.yaml (see
# docs/results.md for what was run). Blocks are written seed by seed, so a sweep stopped early
# holds complete seeds; running the same command again resumes it.
#   forgetful sweep configs/repro-mountaincar.yaml --out /tmp/repro-mountaincar
name: repro-mountaincar
parallel: 2
settings:
  # the protocol these committed results were produced under (the default is now fixed-steps)
  train_protocol: early-stopping
  env: mountaincar
  features: gravity,force
  rounds: 4
  samples_per_round: 5000
  eval_contexts_per_set: 10
  eval_episodes: 10
  actors: 1
grid:  # random deletion only: the paper's strategy comparison covers Pendulum and LunarLander
  - &random
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: random
    alpha: [0.5, 0.8, 0.9, 1.0]
  - {<<: *random, seed: 1}
  - {<<: *random, seed: 2}
  - {<<: *random, seed: 3}
  - {<<: *random, seed: 4}
