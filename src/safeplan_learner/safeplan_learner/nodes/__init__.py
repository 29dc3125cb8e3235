"""The rclpy nodes: policy_node (acts) and learner_node (learns from recorded episodes); thin glue over recorded/."""
