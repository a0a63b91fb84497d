# Paper-scale reproduction on mountaincar (gravity,force): the paper's 6 rounds x 20,000 steps and 5 evaluation
# sets x 100 contexts x 10 episodes, 4 estimators x alpha {0.5, 0.8, 0.9, 1.0} x 5 seeds under the
# fixed-steps protocol (equal gradient steps for every alpha and strategy).
# Blocks go seed by seed so that a sweep stopped early holds complete seeds; it resumes when started again:
#   forgetful sweep configs/paper-mountaincar.yaml --estimate     # predicted wall time first
#   forgetful sweep configs/paper-mountaincar.yaml --out docs/results/paper/mountaincar
name: paper-mountaincar
parallel: 2
settings:
  env: mountaincar
  features: gravity,force
  rounds: 6
  samples_per_round: 20000
  eval_contexts_per_set: 0
  eval_episodes: 10
  train_protocol: fixed-steps
  actors: 1
grid:
  - &random
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: random
    alpha: [0.5, 0.8, 0.9, 1.0]
  - {<<: *random, seed: 1}
  - {<<: *random, seed: 2}
  - {<<: *random, seed: 3}
  - {<<: *random, seed: 4}
