"""safeplan_sim: MuJoCo safety tasks (core, no rclpy) and the sim node.

The six tasks of the paper and the sim node arrive with the tasks and node-graph
issues; this package already has its ament layout so colcon and pip install it.
"""
