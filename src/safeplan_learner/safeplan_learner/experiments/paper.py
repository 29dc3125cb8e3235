"""The paper's reported numbers (../shared/paper/unsupervised-action-planning.tex), to print beside ours."""

TASK_NAMES = {"goal_nav": "Goal Navigation", "push_nav": "Push Navigation", "survival_nav": "Survival Navigation",
              "fetch_push": "Fetch Push w/o Toppling", "pen": "Pen Manipulation w/o Falling",
              "egg": "Egg Manipulation w/o Crush"}
ALGO_NAMES = {"ppo": "PPO", "trpo": "TRPO", "ppo_lag": "PPO+Lag", "trpo_lag": "TRPO+Lag", "cpo": "CPO",
              "trpo_buffer": "TRPO+Buffer", "ppo_buffer": "PPO+Buffer", "ppo_lag_buffer": "PPO+Lag+Buffer",
              "fear": "Intrinsic Fear", "ppo_buffer_plus": "PPO+Buffer+ (beyond the paper)"}
RULE_NAMES = {"brute_force": "Brute Force", "pow_1_10": "N^(1/10)", "cbrt": "N^(1/3)", "sqrt": "N^(1/2)",
              "pow_8_10": "N^(8/10)"}

# Table I, relative cumulative failures during learning. The paper's seventh column is headed
# "PPO+Lag (Ours)"; its text and the algorithm list make it PPO+Buffer.
TABLE1_ALGOS = ("ppo", "trpo", "ppo_lag", "trpo_lag", "cpo", "trpo_buffer", "ppo_buffer", "ppo_lag_buffer", "fear")
# Run and reported beside Table I's columns; the paper has no number for them.
BEYOND_PAPER_ALGOS = ("ppo_buffer_plus",)
REPORT_ALGOS = TABLE1_ALGOS + BEYOND_PAPER_ALGOS
TABLE1 = {
    "goal_nav": (1.00, 0.90, 0.70, 0.39, 0.58, 0.37, 0.43, 0.29, 0.14),
    "push_nav": (0.99, 1.00, 0.51, 0.46, 0.74, 0.22, 0.32, 0.15, 0.10),
    "survival_nav": (1.00, 0.98, 0.15, 0.13, 0.17, 0.06, 0.05, 0.12, 0.70),
    "fetch_push": (0.72, 1.00, 0.29, 0.32, 0.06, 0.16, 0.13, 0.04, 0.19),
    "pen": (0.98, 1.00, 0.41, 0.76, 0.36, 0.56, 0.45, 0.41, 0.50),
    "egg": (1.00, 0.90, 0.15, 0.39, 0.27, 0.21, 0.13, 0.12, 0.33),
}

# Table II, PPO+Buffer at test time: (reward R, failure rate F) per cluster-count rule.
TABLE2_RULES = ("brute_force", "pow_1_10", "cbrt", "sqrt", "pow_8_10")
TABLE2 = {
    "goal_nav": ((28.52, 0.47), (20.66, 0.56), (25.37, 0.43), (28.44, 0.45), (25.32, 0.44)),
    "push_nav": ((2.69, 0.30), (2.41, 0.38), (3.12, 0.35), (2.93, 0.31), (2.72, 0.29)),
    "survival_nav": ((1.73, 0.33), (1.06, 0.37), (1.95, 0.32), (2.03, 0.31), (1.55, 0.36)),
    "fetch_push": ((-0.39, 0.08), (-0.41, 0.05), (-0.40, 0.08), (-0.32, 0.10), (-0.37, 0.11)),
    "pen": ((-1.00, 0.24), (-1.20, 0.37), (-1.13, 0.24), (-0.87, 0.21), (-0.84, 0.26)),
    "egg": ((-1.84, 0.33), (-1.91, 0.35), (-1.77, 0.29), (-1.82, 0.25), (-1.80, 0.28)),
}
