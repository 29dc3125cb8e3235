# PPO-Buffer: PPO with the safety shield (Algorithm 1).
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
  clip_ratio: 0.2
  pi_lr: 0.0003
  vf_lr: 0.001
  update_epochs: 10
  minibatch_size: 256
  target_kl: 0.02
  max_grad_norm: 0.5
  entropy_coef: 0.0
shield:
  danger_threshold: 0.5
  cluster_rule: sqrt
  action_bins: 10
  refit_rows: 256
  refresh_rows: 16384
  max_iter: 100
  seed: 0
