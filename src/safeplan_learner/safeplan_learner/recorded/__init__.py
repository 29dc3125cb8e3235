"""Learning and acting on recorded or streamed episodes (no rclpy): episode files, the rollout learner, the policy runner."""
