# TRPO-Lagrangian.
# Values mirror the config dataclass defaults; `safeplan train --set section.key=value` overrides one.
train:
  n_envs: 4
  steps_per_epoch: 4000
  gamma: 0.99
  cost_gamma: 0.99
  lam: 0.95
  hidden:
  - 64
  - 64
  pretrain_epochs: 1
  record_during_pretrain: false
  torch_threads: 1
algo:
  max_kl: 0.01
  cg_iters: 10
  cg_damping: 0.1
  backtrack_iters: 10
  backtrack_coef: 0.8
  vf_lr: 0.001
  vf_epochs: 10
  minibatch_size: 256
lagrange:
  cost_limit: 5.0
  lagrangian_lr: 0.05
  initial_multiplier: 0.0
