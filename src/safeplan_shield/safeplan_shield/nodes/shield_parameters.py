"""ShieldConfig's fields as ROS parameters, shared by shield_node and cmd_vel_node (no rclpy).

One description per field, the fields read-only in both nodes (they shape the buffer itself;
rank_horizon: what a stored score means) and the open ends of the closed ROS ranges, which
ShieldConfig.validate() refuses. Ranges: shield.CONFIG_LIMITS.
"""
from __future__ import annotations

from ..core.clustering import CLUSTER_RULES
from ..core.shield import ACTION_MATCHES

DESCRIPTIONS = {
    "danger_threshold": "c_hat: the state is dangerous when cost >= this (0, 1]",
    "cluster_rule": "k-means cluster count rule: " + ", ".join(CLUSTER_RULES),
    "action_bins": "grid buckets per action field (continuous actions, grid matching)",
    "refit_rows": "up to this many tuples, every rebuild is a full k-means fit",
    "refresh_rows": "above it, older tuples are re-assigned per rebuild",
    "max_iter": "Lloyd iterations of a full k-means fit",
    "seed": "k-means initialisation",
    "action_match": "continuous 'a_t in A': " + " or ".join(ACTION_MATCHES)
                    + " (grid: equal buckets, the paper; distance: within match_tolerance)",
    "match_tolerance": "distance matching: normalised RMS distance to a candidate's action, (0, 1]",
    "release_after": "after this many replacements in a row in one danger visit, execute the next proposal (0 = off)",
    "rank_horizon": "score a recovery by its reward plus the next H-1 rewards of its stream (1 = paper)",
    "release_prob": "probability that a replacement executes the proposal instead, [0, 1) (0 = off)",
    "feature_low": "b_t entries below this are refused: the task's declared range",
    "feature_high": "b_t entries above this are refused (navigation 1.0, manipulation 10.0, egg 10 x force_limit)",
    "plan_horizon": "beyond the paper: store and follow multi-step recovery plans of up to H actions (1 = off, the paper)",
    "failure_memory": "beyond the paper: remember the last N dangerous (b, a) of each failed episode; such a kept "
                      "proposal is replaced (0 = off, the paper; a terminated Step with cost 1 is a failure)",
    "failure_capacity": "failure_memory > 0: the failure memory holds at most this many rows (oldest out first)",
    "failure_veto": "failure_memory > 0: kept (veto kept proposals held in F) or all (also the shield's replacement)",
}
BUFFER_SHAPING = ("action_bins", "cluster_rule", "refit_rows", "refresh_rows", "max_iter", "seed", "rank_horizon",
                  "plan_horizon", "failure_memory", "failure_capacity")
OPEN_ENDS = {"danger_threshold": "(0, 1]: 0 is refused", "match_tolerance": "(0, 1]: 0 is refused",
             "release_prob": "[0, 1): 1 is refused"}
