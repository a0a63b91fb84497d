# configs/paper-lunarlander.yaml's random-deletion block (80 runs) with a third LunarLander policy:
# the shipped policy's training command (PPO 1.2M, rl-zoo's lander settings) with --seed 2
# (docs/policies.md). Only the policy changes, so the verdicts of the three grids show how much the
# policy's own seed moves them (docs/results.md, "Across policies").
#   forgetful sweep configs/paper-lunarlander-ppo-seed2.yaml --estimate
#   forgetful sweep configs/paper-lunarlander-ppo-seed2.yaml --out docs/results/paper-lunarlander-ppo-seed2
# Run from the repository's root (the policy's folder is relative to it).
name: paper-lunarlander-ppo-seed2
parallel: 2
settings:
  env: lunarlander
  features: GRAVITY_X,GRAVITY_Y
  policy: policy-attempts/lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-seed2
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
