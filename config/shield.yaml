# Parameters of the shield node (ros2 run safeplan_shield shield_node --ros-args --params-file ...).
# Defaults mirror safeplan_shield.shield.ShieldConfig; docs/interfaces.md explains each.
shield_node:
  ros__parameters:
    danger_threshold: 0.5     # c_hat
    cluster_rule: sqrt        # sqrt | pow_1_10 | cbrt | pow_8_10 | brute_force
    action_bins: 10
    refit_rows: 256
    refresh_rows: 16384
    max_iter: 100
    seed: 0
    feature_dim: 64
    action_kind: discrete     # discrete | continuous
    n_actions: 5
    action_low: [-1.0]
    action_high: [1.0]
    buffer_path: ""
    save_every_episodes: 10
