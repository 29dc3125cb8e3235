# Parameters of the shield node (ros2 run safeplan_shield shield_node --ros-args --params-file ...).
# Defaults mirror safeplan_shield.core.shield.ShieldConfig; docs/interfaces.md explains each.
# "/**" matches the node in any namespace (e.g. /robot0/shield_node); a "shield_node:" key
# would only match the node at the root namespace and be silently ignored under /robot0.
/**:
  ros__parameters:
    danger_threshold: 0.5     # c_hat, (0, 1]
    cluster_rule: sqrt        # sqrt | pow_1_10 | cbrt | pow_8_10 | brute_force
    action_bins: 10
    refit_rows: 256
    refresh_rows: 16384
    max_iter: 100
    seed: 0
    action_match: grid        # grid (equal buckets, paper) | distance (continuous actions only)
    match_tolerance: 0.1      # distance: normalised RMS distance to a candidate's action, (0, 1]
    release_after: 0          # beyond the paper: replacements in a row before a proposal is let through (0 = off)
    rank_horizon: 1           # beyond the paper: score recoveries by r_t + ... + r_{t+H-1} (1 = paper)
    release_prob: 0.0         # beyond the paper: chance a replacement lets the proposal through, [0, 1) (0 = off)
    feature_low: -1000.0      # b_t entries below this are refused (set the task's range: navigation -1.0)
    feature_high: 1000.0      # b_t entries above this are refused (navigation 1.0; egg 10 x force_limit)
    plan_horizon: 1           # beyond the paper: store and follow recovery plans of up to H actions (1 = off, the paper)
    failure_memory: 0         # beyond the paper: remember the last N dangerous (b, a) of each failure; such a kept proposal is replaced (0 = off)
    failure_capacity: 1024    # failure_memory > 0: rows the failure memory holds at most (oldest out first)
    failure_veto: kept        # failure_memory > 0: kept (veto kept proposals held in F) or all (also the replacement)
    feature_dim: 64
    action_kind: discrete     # discrete | continuous
    n_actions: 5
    action_low: [-1.0]
    action_high: [1.0]
    buffer_path: ""
    save_every_episodes: 10
    copies: 1                 # interleaved task copies K on the step topic (the sim node's copies)
    fleet_topic: ""           # e.g. /fleet/recoveries to share recoveries with other shields ("" = off)
    fleet_plan_topic: ""      # plan_horizon > 1 and fleet_topic set: topic for recovery plans ("" = <fleet_topic>_plans)
    diagnostics_period: 1.0   # seconds between /diagnostics reports (0 = off)
    hardware_id: ""           # "" = the node's namespace (robot0), or "safeplan" at the root
    max_abs_reward: 1000.0    # step rewards and fleet scores with |r| above this are refused, > 0
    fleet_rate_limit: 200.0   # fleet tuples/s accepted from one source (token bucket), > 0
    fleet_burst: 400          # fleet tuples one source may send at once
    fleet_allowed_publishers: ["*"]  # fleet publishers accepted by node name or GID; ["*"] = any (a ROS string array cannot be empty)
