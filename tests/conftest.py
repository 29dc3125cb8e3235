"""Test-wide settings: DDS never leaves this machine, and each run gets its own domain."""
import os
import random

# Set before anything imports rclpy: discovery on loopback only, one domain per test run and,
# under pytest-xdist, one per worker (gw0, gw1, ... take consecutive domains after the run's own).


def worker_domain(run_domain: int, worker: str) -> int:
    """The ROS_DOMAIN_ID (1..101) of xdist worker ``worker`` ('gw0', 'gw1', ...; '' = no xdist)."""
    if worker.startswith("gw") and worker[2:].isdigit():
        return (run_domain + int(worker[2:])) % 101 + 1
    return run_domain


os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 101)))
os.environ["ROS_DOMAIN_ID"] = str(worker_domain(int(os.environ["ROS_DOMAIN_ID"]),
                                                os.environ.get("PYTEST_XDIST_WORKER", "")))

import pytest


@pytest.fixture
def ros_context():
    """A fresh rclpy context for one node test (rclpy imported here, so core tests never load it)."""
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
