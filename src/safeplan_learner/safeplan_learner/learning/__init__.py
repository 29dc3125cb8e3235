"""In-process learning cores (no rclpy): the vectorised trainer, the rollout buffer, the networks, danger statistics."""
