# PPO-Buffer+ (beyond the paper, issue 10): PPO-Buffer with two opt-in changes, chosen from the
# variants measured in docs/benchmarks.md ("Beyond the paper"):
# - shield.release_prob 0.2: a replacement lets the policy's proposal through with probability
#   0.2, so D stops collapsing to the first action that recovered (a way out of the lock-in);
# - train.intervention_penalty 0.1: the learner sees -0.1 at every replaced step, so a policy
#   that leans on the shield (drives into danger and gets bounced out) pays for it.
# - shield.failure_memory 3 (issue 22): the last 3 dangerous (b, a) rows of every failed episode
#   enter a failure memory F; in danger a proposal that would be kept because it is in A, but
#   whose action failed in the same cluster of D, is replaced by A's best action that has not
#   (docs/benchmarks.md, issue 22: 0.49x -> 0.37x PPO's failures on goal_nav at equal return;
#   a no-op where D holds a single action).
# Everything else mirrors ppo_buffer.yaml.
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
  intervention_penalty: 0.1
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
  release_prob: 0.2
  failure_memory: 3
