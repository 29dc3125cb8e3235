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


# Under `--dist worksteal` each worker starts with a contiguous share of the items, in order. The three
# longest (the smoke experiment report, about 100 s; the colcon build, about 50 s, with the tests that
# share its module fixture; the two-robot graph, about 25 s) go to the fronts of different shares, so none
# starts last and sets the suite's wall time. Serial runs keep pytest's order.
LONGEST_FIRST = ("tests/test_experiments.py::test_the_smoke_budget_builds_a_complete_report", "tests/test_colcon.py::",
                 "tests/test_graph.py::test_two_robots_feed_one_learner_and_share_recoveries")


def pytest_collection_modifyitems(config, items):
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if workers < 2:
        return
    groups = [[item for item in items if item.nodeid.startswith(prefix)] for prefix in LONGEST_FIRST]
    moved = {id(item) for group in groups for item in group}
    rest = [item for item in items if id(item) not in moved]
    shares, remaining = [], len(items)  # worksteal's first split: len(pending) // nodes_remaining each
    for index in range(workers):
        shares.append(remaining // (workers - index))
        remaining -= shares[-1]
    ordered, start = [], 0
    for index, size in enumerate(shares):
        front = groups[index] if index < len(groups) else []
        take = max(0, size - len(front))
        ordered += front + rest[start:start + take]
        start += take
    ordered += rest[start:] + [item for group in groups[len(shares):] for item in group]
    items[:] = ordered
