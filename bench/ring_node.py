"""One node of an rclpy message ring (graph_bench's hop-limit measurement).

    python bench/ring_node.py NAME IN_TOPIC OUT_TOPIC [--start SECONDS --size FLOATS]

Forwards every Float64MultiArray from IN_TOPIC to OUT_TOPIC. The starter (``--start``)
injects one message once the ring is connected, counts laps for SECONDS and prints
``laps_per_s=<x>``.
"""
import argparse
import time

import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from safeplan_shield.ros_env import keep_dds_local


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("name")
    parser.add_argument("inbound")
    parser.add_argument("outbound")
    parser.add_argument("--start", type=float, default=0.0)
    parser.add_argument("--size", type=int, default=100)
    parser.add_argument("--hops", type=int, default=2)
    args = parser.parse_args()
    keep_dds_local()
    rclpy.init()
    node = Node(args.name)
    publisher = node.create_publisher(Float64MultiArray, args.outbound, 10)
    laps = [0]
    node.create_subscription(Float64MultiArray, args.inbound, lambda m: (laps.__setitem__(0, laps[0] + 1), publisher.publish(m)), 10)
    from safeplan_shield.node_main import make_executor
    executor = make_executor()
    executor.add_node(node)
    if not args.start:
        try:
            while rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
            pass
        return
    deadline = time.monotonic() + 30
    while publisher.get_subscription_count() < 1 or node.count_publishers(args.inbound) < 1:
        executor.spin_once(timeout_sec=0.05)
        assert time.monotonic() < deadline, "ring did not connect"
    time.sleep(1.0)  # let the rest of the ring match
    publisher.publish(Float64MultiArray(data=[0.0] * args.size))
    executor.spin_once(timeout_sec=5)
    laps[0], started = 0, time.monotonic()
    while time.monotonic() - started < args.start:
        executor.spin_once(timeout_sec=1)
    print(f"laps_per_s={laps[0] / (time.monotonic() - started):.1f}", flush=True)


if __name__ == "__main__":
    main()
