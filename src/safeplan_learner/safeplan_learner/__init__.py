"""safeplan_learner: learners (core, no rclpy), the policy and learner nodes, and the ``safeplan`` command."""
