# Paper-scale reproduction on lunarlander (GRAVITY_X,GRAVITY_Y): the paper's 6 rounds x 20,000 steps and 5 evaluation
# sets x 100 contexts x 10 episodes, 4 estimators x alpha {0.5, 0.8, 0.9, 1.0} x 5 seeds under the
# fixed-steps protocol (equal gradient steps for every alpha and strategy).
# Beside it, as the paper's strategy table and the two rules it does not have: stale, uniform
# (matched to random's survivor count), age-weighted at alpha 0.8 and adaptive over {0.5, 0.8, 0.9, 1};
# and the authors' own training protocol at every alpha, for comparison with the paper's numbers,
# for the recurrent estimators only: for the MLPs the authors' protocol (200 steps of 64 windows a
# round, no validation split) is fixed-steps' default, and on Pendulum the two gave identical files
# (the same losses and gaps to the last digit), so LunarLander, the costliest grid, does not run
# those 40 runs twice.
# Blocks go seed by seed so that a sweep stopped early holds complete seeds; it resumes when started again:
# Its committed runs (docs/results/paper/lunarlander) used the PPO 1.2M lander shipped until 2026-12-24, now in
# policy-attempts/lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-shipped-before; without a `policy:` setting this file
# runs the shipped lander, so resuming into that folder is refused (another policy digest): use a new --out, or
# add `policy: policy-attempts/lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-shipped-before` to repeat those runs.
#   forgetful sweep configs/paper-lunarlander.yaml --estimate     # predicted wall time first
#   forgetful sweep configs/paper-lunarlander.yaml --out docs/results/paper/lunarlander
name: paper-lunarlander
parallel: 2
settings:
  env: lunarlander
  features: GRAVITY_X,GRAVITY_Y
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
  - &strategies
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: [stale, uniform, age-weighted]
    alpha: 0.8
  - &adaptive
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: adaptive
    alpha_set: [0.5, 0.8, 0.9, 1.0]
  - &authors
    seed: 0
    estimator: [lstm, gru]
    deletion: random
    alpha: [0.5, 0.8, 0.9, 1.0]
    train_protocol: authors
  - {<<: *random, seed: 1}
  - {<<: *strategies, seed: 1}
  - {<<: *adaptive, seed: 1}
  - {<<: *authors, seed: 1}
  - {<<: *random, seed: 2}
  - {<<: *strategies, seed: 2}
  - {<<: *adaptive, seed: 2}
  - {<<: *authors, seed: 2}
  - {<<: *random, seed: 3}
  - {<<: *strategies, seed: 3}
  - {<<: *adaptive, seed: 3}
  - {<<: *authors, seed: 3}
  - {<<: *random, seed: 4}
  - {<<: *strategies, seed: 4}
  - {<<: *adaptive, seed: 4}
  - {<<: *authors, seed: 4}
