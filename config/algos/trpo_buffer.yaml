# TRPO-Buffer: TRPO with the safety shield.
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
shield:
  danger_threshold: 0.5
  cluster_rule: sqrt
  action_bins: 10
  refit_rows: 256
  refresh_rows: 16384
  max_iter: 100
  seed: 0
