# Issue 16's paper-scale grid, 400 runs: random deletion at alpha {0.5, 0.8, 0.9, 1.0} for the four
# estimators and five seeds on the four classic environments, plus stale and uniform at alpha 0.8
# on Pendulum and LunarLander; the shipped policies, the fixed-steps protocol. Each environment's
# runs are its paper config's (configs/paper-*.yaml; LunarLander's: the lander shipped since
# 2026-12-24, configs/paper-lunarlander-mirror-trained.yaml); this file prices them as one grid:
#   forgetful sweep configs/issue16-grid.yaml --estimate
# Run from the repository's root.
name: issue16-grid
parallel: 2
settings:
  rounds: 6
  samples_per_round: 20000
  eval_contexts_per_set: 0
  eval_episodes: 10
  train_protocol: fixed-steps
  actors: 1
grid:
  - &pendulum
    env: pendulum
    features: g,l
    seed: [0, 1, 2, 3, 4]
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: random
    alpha: [0.5, 0.8, 0.9, 1.0]
  - {<<: *pendulum, deletion: [stale, uniform], alpha: 0.8}
  - {<<: *pendulum, env: acrobot, features: "LINK_MASS_1,LINK_LENGTH_1"}
  - {<<: *pendulum, env: mountaincar, features: "gravity,force"}
  - &lunarlander {<<: *pendulum, env: lunarlander, features: "GRAVITY_X,GRAVITY_Y"}
  - {<<: *lunarlander, deletion: [stale, uniform], alpha: 0.8}
