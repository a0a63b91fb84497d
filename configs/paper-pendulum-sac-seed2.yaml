# configs/paper-pendulum.yaml's grid (240 runs) with a third Pendulum (g, l) policy: the shipped
# policy's training command (SAC 100k, learning rate 1e-3) with --seed 2, the seed not chosen on
# held-out contexts in docs/policies.md ("Pendulum (g, l): two more seeds, chosen on held-out
# contexts"). Only the policy changes, so beside the seed-0 and seed-1 grids it shows how much the
# policy's own seed moves the verdicts (docs/results.md, "Across policies").
#   forgetful sweep configs/paper-pendulum-sac-seed2.yaml --estimate
#   forgetful sweep configs/paper-pendulum-sac-seed2.yaml --out docs/results/paper-pendulum-sac-seed2
# Run from the repository's root (the policy's folder is relative to it).
name: paper-pendulum-sac-seed2
parallel: 2
settings:
  env: pendulum
  features: g,l
  policy: policy-attempts/pendulum-g+l-sac-100k-seed2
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
    estimator: [mlp-wide, mlp-narrow, lstm, gru]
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
