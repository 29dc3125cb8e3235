"""safeplan_learner: learners (core, no rclpy), the policy and learner nodes, and the ``safeplan`` command.

Layout, one folder per role:

- ``algos/``: one file per algorithm; ``algos/registry.py`` holds TrainConfig, the algorithm table,
  ``resolve`` and the config/algos/*.yaml loading.
- ``learning/``: in-process learning cores (no rclpy): trainer, rollout_buffer, networks, danger_stats.
- ``recorded/``: learning and acting on recorded or streamed episodes (no rclpy): episodes,
  rollout_learner, policy_runner.
- ``nodes/``: the rclpy nodes, policy_node and learner_node.
- ``commands/``: the ``safeplan`` command: cli (the dispatcher), train, graph, replay, experiment.
- ``experiments/``: the paper's grids, runner, report, evaluation.
"""
