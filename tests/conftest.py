"""Test-wide settings: DDS never leaves this machine, and each run gets its own domain."""
import os
import random

# Set before anything imports rclpy: discovery on loopback only, one domain per test run.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 101)))

import pytest


@pytest.fixture
def ros_context():
    """A fresh rclpy context for one node test (rclpy imported here, so core tests never load it)."""
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
