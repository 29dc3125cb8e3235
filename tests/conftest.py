"""Test-wide settings: DDS never leaves this machine, and each run gets its own domain."""
import os
import random

# Set before anything imports rclpy: discovery on loopback only, one domain per test run.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 101)))
