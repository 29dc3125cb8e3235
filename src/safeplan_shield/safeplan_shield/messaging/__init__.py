"""Messages <-> numpy records and the per-node session logic (pure: no rclpy)."""
