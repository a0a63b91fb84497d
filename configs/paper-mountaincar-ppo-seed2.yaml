# configs/paper-mountaincar.yaml's grid (80 runs) with a third MountainCar policy: the same training
# command as the shipped policy's (PPO 5M, observations and rewards normalised) with --seed 2
# (docs/policies.md). Only the policy changes, so the verdicts of the two grids show how much the
# policy's own seed moves them (docs/results.md, "The MountainCar grid with more policies").
#   forgetful sweep configs/paper-mountaincar-ppo-seed2.yaml --estimate
#   forgetful sweep configs/paper-mountaincar-ppo-seed2.yaml --out docs/results/paper-mountaincar-ppo-seed2
# Run from the repository's root (the policy's folder is relative to it).
name: paper-mountaincar-ppo-seed2
parallel: 2
settings:
  env: mountaincar
  features: gravity,force
  policy: policy-attempts/mountaincar-gravity+force-ppo-5m-norm-seed2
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
