"""Pure cores of the shield (Algorithms 1 and 2): buffer, clustering, decisions, files. No rclpy."""
