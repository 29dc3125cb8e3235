"""The rclpy nodes and their glue: parameters, subscriptions, executors."""
