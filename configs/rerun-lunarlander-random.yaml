# configs/paper-lunarlander.yaml's random-deletion block alone (80 fixed-steps runs, the PPO 1.2M lander shipped until
# 2026-12-24, named below since another lander is shipped): the same
# settings, so the same run ids as the committed grid in docs/results/paper/lunarlander. Run again on 2026-12-23 with
# the lean LunarLander copies, seeds 0-2 first and seeds 3-4 from that exported part (a sweep skips the runs its
# folder already holds); exported to docs/results/reruns-2026-12-23/lunarlander-random (docs/results.md, "Reruns").
name: rerun-lunarlander-random
parallel: 2
settings:
  env: lunarlander
  features: GRAVITY_X,GRAVITY_Y
  policy: policy-attempts/lunarlander-GRAVITY_X+GRAVITY_Y-ppo-1.2m-shipped-before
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
