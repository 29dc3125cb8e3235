# Intrinsic fear: DQN (discrete) or DDPG (continuous) with a fear model.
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
  lr: 0.001
  gamma: 0.99
  replay_size: 100000
  batch_size: 64
  learning_starts: 500
  target_update_every: 500
  tau: 0.005
  epsilon_start: 1.0
  epsilon_end: 0.05
  epsilon_decay_steps: 20000
  action_noise: 0.1
  fear_radius: 10
  fear_factor: 1.0
  fear_phase_in: 10000
  fear_lr: 0.001
  hidden:
  - 64
  - 64
