# Reproduction sweep behind docs/results.md, at a stated smaller scale than the paper
# (the paper: 6 rounds x 20,000 steps, 5 sets x 100 contexts, 5 seeds). On this 2-core machine
# the 120 runs took about 20 minutes: 4 rounds x 5,000 steps, 5 sets x 10 contexts x 10 episodes (J* reused from the policy artifact,
# which was measured with 10 episodes), 1 rollout actor per run, 2 runs at once.
#   forgetful sweep configs/repro-pendulum.yaml --out /tmp/repro-pendulum
# Blocks are written seed by seed so that a sweep stopped early holds complete seeds.
name: repro-pendulum
parallel: 2
settings:
  # the protocol these committed results were produced under (the default is now fixed-steps)
  train_protocol: early-stopping
  env: pendulum
  features: g,l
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
