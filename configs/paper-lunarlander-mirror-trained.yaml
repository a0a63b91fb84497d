# configs/paper-lunarlander.yaml's random-deletion block (80 runs) with a stronger LunarLander policy:
# the PPO lander of docs/policies.md trained 10M + 5M + 5M steps from warm starts and then 5M more on
# negative GRAVITY_X only (`train-policy --mirror negative`), acting on positive GRAVITY_X through
# the reflection; the shipped LunarLander policy since 2026-12-24 (this folder is its copy). J* mean
# 166.2 against 45.8 for the PPO 1.2M lander shipped before, with which configs/paper-lunarlander.yaml
# ran; J* beats the default context on 93.0% of the evaluation contexts (89.6%); mean gain 0.325
# (0.285); min abs J* 0.70 (0.19). Only the policy changes, so the two grids show whether deletion's
# verdicts hold with a lander that lands (docs/results.md, "A stronger lander").
# After the random block, configs/paper-lunarlander.yaml's strategy rules at alpha 0.8 (stale and
# uniform first, the two issue 16's grid names, then age-weighted) and its adaptive rule over
# {0.5, 0.8, 0.9, 1.0}, seed by seed within each, so that a sweep stopped early holds complete seeds
# of the first rules. Its `authors` block (40 recurrent runs) is not run with this lander.
#   forgetful sweep configs/paper-lunarlander-mirror-trained.yaml --estimate
#   forgetful sweep configs/paper-lunarlander-mirror-trained.yaml --out docs/results/paper-lunarlander-mirror-trained
# Run from the repository's root (the policy's folder is relative to it).
name: paper-lunarlander-mirror-trained
parallel: 2
settings:
  env: lunarlander
  features: GRAVITY_X,GRAVITY_Y
  policy: policy-attempts/lunarlander-GRAVITY_X+GRAVITY_Y-ppo-10m-ft-5m-uniform-ft-5m-val200-ft-5m-mirror-trained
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
  - &strategies
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: [stale, uniform]
    alpha: 0.8
  - {<<: *strategies, seed: 1}
  - {<<: *strategies, seed: 2}
  - {<<: *strategies, seed: 3}
  - {<<: *strategies, seed: 4}
  - &age
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: age-weighted
    alpha: 0.8
  - {<<: *age, seed: 1}
  - {<<: *age, seed: 2}
  - {<<: *age, seed: 3}
  - {<<: *age, seed: 4}
  - &adaptive
    seed: 0
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
    deletion: adaptive
    alpha_set: [0.5, 0.8, 0.9, 1.0]
  - {<<: *adaptive, seed: 1}
  - {<<: *adaptive, seed: 2}
  - {<<: *adaptive, seed: 3}
  - {<<: *adaptive, seed: 4}
