# PPO-Buffer+ (beyond the paper): the best single configuration measured for each task (issue 22).
# The shield is the paper's (Algorithm 2, the defaults of ppo_buffer.yaml); what changes is what the
# learner is told about a replaced step:
# - train.learn_action proposed: the policy trains on its own proposal, the shield counted as part of
#   the environment (every sample on-policy);
# - train.replaced_as_failure true ("virtual failures"): a proposal the shield replaced is stored as a
#   terminated step with the reward the failure would have earned (the task's failure_reward()), so
#   the policy learns what PPO alone learns from failing, while the episode goes on shielded.
# Measured (docs/benchmarks.md, "Issue 22, third session"): the faithful shield cuts the failures
# per danger visit 4-50x, but the policy enters danger 5-19x as often (it lives in the rings);
# virtual failures bring the visits back to PPO's level.
# Earlier PPO-Buffer+ options (release_prob 0.2, intervention_penalty 0.1, failure_memory 3) stay
# opt-in; `tasks:` below names a task whose best measured configuration differs.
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
  learn_action: proposed
  replaced_as_failure: true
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
